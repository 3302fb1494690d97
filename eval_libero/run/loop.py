"""The episode loop: N ≥ 1 environments per worker in lockstep, one policy call per step for the rows that ask.

Every backend (this process, a process pool, Ray actors) runs episodes through an :class:`EpisodeLoop` of N *slots*;
N = 1 is the lockstep loop with one row. Each slot runs one episode at a time in its own environment (rebuilt when
its next episode is of another task) with its own :class:`~sgac_vla.execution.driver.ChunkDriver` (batch 1: every
row follows its own method's rule, so OL, CL, EMA, AC and BID rows can share a worker). Per control step:

1. every running slot's observation is recorded (:meth:`_Rows.observe`; a DiffusionPolicy's rows are stacked into
   an N-row :class:`~sgac_vla.history.ObservationHistory`, and a live guidance handle records the N-row batch);
2. each slot's driver says whether its row wants a chunk (:meth:`~sgac_vla.execution.driver.ChunkDriver.wants`);
3. **one** model call for the chunks of all asking rows (a DiffusionPolicy's call always has all N rows — rows that
   did not ask are computed and dropped — and each row's prior noise comes from its own episode's generator, so a
   record depends on its episode and N only; a BID row's ``n`` samples are one call of ``n`` rows of its own; other
   π0 / π0.5 / SmolVLA rows likewise stack into one ``predict_action_chunk``; other sources get one call per asking
   row), delivered to the asking slots' drivers with the call's wall time;
4. every running slot's driver acts and its environment steps.

A slot whose episode ended takes the next episode at once. :class:`ExternalRow` is one slot whose environment lives
elsewhere (a vla-eval benchmark client): by the same steps 1–4, each observation handed in gives the action back
instead of stepping an environment. Guided methods run in *waves*: the guidance of one guided arm is installed
on the model (and handed explicitly to the rows that record observations for it) while only episodes
of that arm run; episodes of another arm wait until the wave drains. A handle that forgets single rows
(``reset(rows=...)``) lets a refilled row restart its own past while the others stay guided; with one that cannot,
rows of a wave start together (synchronous waves). Several guided rows need a LeRobot DiffusionPolicy or π0-family
checkpoint.

Records (:mod:`eval_libero.run.records`): :func:`~eval_libero.run.records.base_record` fields, completed by
:func:`~eval_libero.run.records.close_record` from the slot's driver (steps, model calls, replans, AC's trace, the
real-time fields), its video and its call times. An episode never raises: an exception — a policy crash, a diverged
simulation — becomes the record's ``error`` and ``traceback``. Determinism: the environment is rebuilt from the
init state, the plate's heading and torch's RNG are seeded from the episode seed.
"""

from __future__ import annotations

import inspect
import math
import time
import traceback
import weakref
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from eval_libero.benchmarks.base import BenchmarkEnv, get_benchmark
from eval_libero.benchmarks.noise import ExecutionNoise
from eval_libero.methods import Method
from eval_libero.policies import EpisodePolicy, PolicySource
from eval_libero.run.arms import arm_driver, load_weak_model
from eval_libero.run.planning import EnvSettings, Episode
from eval_libero.run.records import base_record, close_record
from sgac_vla.execution import ChunkDriver, drive_many

__all__ = [
    "EpisodeLoop",
    "ExternalRow",
    "SharedEpisodeLoop",
    "batch_order",
    "run_loop",
]

_UNLOADED = object()


def batch_order(episodes: Iterable[Episode]) -> list[Episode]:
    """The order a worker takes episodes in: unguided arms first, task-major (they share calls), then each guided
    arm as one wave, task-major."""
    return sorted(
        episodes,
        key=lambda e: (e.method.guided, e.method.label if e.method.guided else "", e.task, e.init, e.seed, e.P),
    )


# ---------------------------------------------------------------------------------------------- models
class _Rows:
    """How the slots' observations become model inputs and chunks: one call per asking row, through the slot's
    bound policy (the scripted expert, plugins, the π0 family)."""

    batched = False

    def __init__(self) -> None:
        self.guidance: Any = None
        self.last_evals: float | None = None
        """Denoiser evaluations of the last call per row it served (``None``: not counted for this policy)."""

    def attach(self, handle: Any, slots: Sequence[_Slot]) -> None:
        """The wave's live guidance handle (``None``: no wave), handed to every bound policy."""
        self.guidance = handle
        for slot in slots:
            if slot.policy is not None:
                slot.policy.attach(handle)

    def bound(self, slot: _Slot) -> None:
        """``slot`` has a newly bound policy (a new environment)."""
        assert slot.policy is not None
        slot.policy.attach(self.guidance)

    def start(self, slot: _Slot) -> None:
        """A new episode in ``slot`` (its row's past is forgotten)."""
        assert slot.policy is not None
        slot.policy.reset()
        if self.guidance is not None:
            self.guidance.reset()

    def observe(self, slot: _Slot) -> None:
        """Record the step's observation of a running slot (``slot.obs``)."""
        assert slot.policy is not None
        slot.policy.observe(slot.obs)

    def commit(self, slots: Sequence[_Slot]) -> None:
        """All running slots observed: complete the step's record (the N-row batch, for batched rows)."""

    def batches(self, copies: int) -> bool:
        """Whether requests of ``copies`` (0: one chunk) are served by one call for all asking rows."""
        return False

    def chunks(self, slots: Sequence[_Slot], copies: int, request: dict[str, Any]) -> list[Tensor]:
        """Per slot, a chunk ``(1, H, D)`` (``copies == 0``) or ``copies`` samples ``(1, copies, H, D)``;
        ``request``: the rule's keyword arguments (RTC's delay and leftover, one slot)."""
        out = []
        for slot in slots:
            assert slot.policy is not None
            if request:
                out.append(slot.policy.chunk_rtc(slot.obs, options=slot.rtc_options, **request))
            else:
                out.append(slot.policy(slot.obs) if copies == 0 else slot.policy.sample(slot.obs, copies))
        return out

    def weak(self, slot: _Slot, model: Any, copies: int) -> Tensor:
        """BID's weak samples for one slot, ``(1, copies, H, D)``."""
        assert slot.policy is not None
        return slot.policy.sample_with(model, slot.obs, copies)


def resets_rows(handle: Any) -> bool:
    """Whether a guidance handle can forget the past of some rows only (``reset(rows=...)``)."""
    return "rows" in inspect.signature(handle.reset).parameters


_UNET_ROWS: weakref.WeakKeyDictionary[Any, list[int]] = weakref.WeakKeyDictionary()


def unet_rows(model: Any) -> int:
    """Rows ``model.diffusion.unet`` has evaluated so far in this process (denoiser evaluations: one per row and
    denoising step; a guided call's stacked current/past rows count twice). The harness's own instrumentation: a
    forward pre-hook on the UNet's timestep encoder, installed on the first call for a model and left on it for the
    process's life. It sits inside the UNet because a guided call runs its stacked 2B pass through the UNet's
    ``forward`` directly, past any hook on the UNet module itself (which would count that pass as B rows)."""
    unet = model.diffusion.unet
    counter = _UNET_ROWS.get(unet)
    if counter is None:
        counter = _UNET_ROWS[unet] = [0]

        def count(module: Any, args: tuple[Any, ...]) -> None:
            counter[0] += int(args[0].shape[0]) if args else 0

        getattr(unet, "diffusion_step_encoder", unet).register_forward_pre_hook(count)
    return counter[0]


def _guided_rows(model: Any, handle: Any) -> int:
    """:func:`unet_rows` of ``model``, plus those of the guidance's weak model when its negative is one
    (AutoGuidance evaluates both UNets at every denoising step)."""
    rows = unet_rows(model)
    weak = getattr(getattr(handle, "negative", None), "model", None)
    if weak is not None and weak is not model:
        rows += unet_rows(weak)
    return rows


class _StackedRows(_Rows, ABC):
    """A LeRobot checkpoint over N rows: every running row's preprocessed observation is stacked into one N-row
    batch per step, which a live guidance handle records (a refilled row forgets only its own past when the handle
    can, :func:`resets_rows`), and one call serves the asking rows. Subclasses keep what their sampler reads
    (:meth:`_push`) and make the call."""

    batched = True

    def __init__(self, shared: Any, n: int) -> None:
        super().__init__()
        self.model, self._pre, self._post = shared
        self.n = n
        self._rows: list[dict[str, Any] | None] = [None] * n
        self._fresh: set[int] = set()

    def attach(self, handle: Any, slots: Sequence[_Slot]) -> None:
        self.guidance = handle  # the slots' policies only preprocess: the handle records the N-row batch here

    def bound(self, slot: _Slot) -> None:
        pass

    def start(self, slot: _Slot) -> None:
        self._fresh.add(slot.index)

    def observe(self, slot: _Slot) -> None:
        assert slot.policy is not None
        self._rows[slot.index] = slot.policy.preprocess(slot.obs)  # type: ignore[attr-defined]

    def _stack(self, rows: list[dict[str, Any]]) -> dict[str, Any]:
        stacked: dict[str, Any] = {}
        for key, value in rows[0].items():
            if isinstance(value, Tensor):
                stacked[key] = torch.cat([r[key] for r in rows], dim=0)
            else:
                stacked[key] = [item for r in rows for item in r[key]]
        return stacked

    def _records(self, handle: Any) -> bool:
        """Whether ``handle`` records the observation batch (activation steering hooks the model instead)."""
        return handle is not None

    def _push(self, stacked: dict[str, Any], fresh: list[int]) -> None:
        """Keep the step's N-row batch for the sampler (``fresh``: rows whose episode starts now)."""

    @abstractmethod
    def _call(self, model: Any, slots: Sequence[_Slot], copies: int) -> Tensor:
        """``(copies · rows, H, D)``, sample-major: a chunk call over all N rows (the asking rows' chunks kept) or
        ``copies`` samples of the one asking row."""

    @staticmethod
    def _asking(chunk: Tensor, slots: Sequence[_Slot]) -> Tensor:
        """The rows of an N-row chunk call that asked."""
        keep = torch.as_tensor([s.index for s in slots])
        return chunk.index_select(0, keep.to(chunk.device))

    def batches(self, copies: int) -> bool:
        return copies == 0

    def _split(self, slots: Sequence[_Slot], copies: int) -> list[Tensor]:
        if copies > 0:  # (copies, H, D) of one row -> (1, copies, H, D)
            return [self._call(self.model, [slot], copies).unsqueeze(0) for slot in slots]
        chunk = self._call(self.model, slots, copies)
        return [chunk[i : i + 1] for i in range(len(slots))]

    def weak(self, slot: _Slot, model: Any, copies: int) -> Tensor:
        return self._call(model, [slot], copies).unsqueeze(0)

    def commit(self, slots: Sequence[_Slot]) -> None:
        filler = next(r for r in self._rows if r is not None)
        stacked = self._stack([r if r is not None else filler for r in self._rows])  # an unused slot repeats a row
        handle = self.guidance
        fresh = sorted(self._fresh)
        if fresh and handle is not None:
            if resets_rows(handle):
                handle.reset(rows=fresh)  # the other rows keep their past
            else:
                handle.reset()  # a new synchronous wave: every row starts now (see EpisodeLoop.accepts)
        self._fresh.clear()
        if self._records(handle):
            handle.observe(stacked)
        self._push(stacked, fresh)


class _DiffusionRows(_StackedRows):
    """A LeRobot DiffusionPolicy over N rows: the window from an N-row history, one call for the asking rows."""

    def __init__(self, shared: Any, n: int) -> None:
        from sgac_vla.diffusion.observation_batches import stack_cameras
        from sgac_vla.history import ObservationHistory

        super().__init__(shared, n)
        self._stack_cameras = stack_cameras
        self._cameras = list(self.model.config.image_features)
        self._history = ObservationHistory(n_obs_steps=int(self.model.config.n_obs_steps))

    def _push(self, stacked: dict[str, Any], fresh: list[int]) -> None:
        if fresh:
            self._history.reset(rows=fresh)
        window = {k: v for k, v in stacked.items() if isinstance(v, Tensor)}
        self._history.push(self._stack_cameras(window, self._cameras))

    def _call(self, model: Any, slots: Sequence[_Slot], copies: int, probe: Any = None) -> Tensor:
        """``(copies · rows, H, D)``, sample-major, for the rows of ``slots``.

        A chunk call (``copies == 0``) always runs all N rows (rows that did not ask get zero noise and are
        dropped): a fixed shape keeps each row's numbers independent of how many rows asked, so a record depends on
        its episode and N only; and a guided call needs every row its handle records. A sampling call (BID's
        ``copies`` samples) runs the one asking row (``slots`` holds one slot): its shape is fixed by ``copies``,
        so it needs no padding — which would cost N times the samples. A probed call (AC's ``probe``) runs its one
        row alone too: the early stop is that row's. :attr:`last_evals` is then each row's denoiser evaluations.
        """
        from sgac_vla.diffusion.observation_batches import repeat_rows

        window = self._history.window()
        alone = copies > 0 or probe is not None
        rows = [s.index for s in slots] if alone else list(range(self.n))
        if alone and len(rows) != 1:
            raise ValueError(f"a sampling or probed call runs one row at a time, got {len(rows)}")
        index = torch.as_tensor(rows)
        inputs = {k: v.index_select(0, index.to(v.device)) for k, v in window.items()}
        if copies > 1:
            inputs = {k: repeat_rows(v, copies) for k, v in inputs.items()}
        config = model.config
        shape = (max(copies, 1), int(config.horizon), int(config.action_feature.shape[0]))
        by_row = {s.index: s.generator for s in slots}
        parts = [torch.randn(shape, generator=by_row[r]) if r in by_row else torch.zeros(shape) for r in rows]
        noise = torch.stack(parts, dim=1).reshape(-1, *shape[1:])  # sample-major: sample k of row b at k·B + b
        noise = noise.to(device=next(model.parameters()).device, dtype=next(model.parameters()).dtype)
        handle = self.guidance if model is self.model else None
        before = _guided_rows(model, handle)
        with torch.no_grad():
            if probe is not None:
                if handle is not None:
                    raise ValueError("ac's probe is not available with guidance (sg+ac): the guided sampler has no "
                                     "early stop")
                from sgac_vla.diffusion.probe import probed_generate_actions

                chunk, _ = probed_generate_actions(
                    model.diffusion, inputs, noise, probe, lambda x: self._post(x).to(torch.float32)
                )
            elif handle is not None:
                with handle.querying():
                    chunk = model.diffusion.generate_actions(inputs, noise=noise)
            else:
                chunk = model.diffusion.generate_actions(inputs, noise=noise)
        self.last_evals = (_guided_rows(model, handle) - before) / len(rows)  # each row's share of the call
        chunk = self._post(chunk).to(torch.float32)
        return chunk if alone else self._asking(chunk, slots)

    def chunks(self, slots: Sequence[_Slot], copies: int, request: dict[str, Any]) -> list[Tensor]:
        if request and set(request) != {"probe"}:
            raise ValueError("a DiffusionPolicy's sampler takes no keyword arguments but AC's probe (method 'rtc')")
        if request:
            return [self._call(self.model, slots, copies, probe=request["probe"])]
        return self._split(slots, copies)


class _FlowRows(_StackedRows):
    """A LeRobot π0 / π0.5 / SmolVLA checkpoint over N rows: one ``predict_action_chunk`` call on the N-row batch.

    Like :class:`_DiffusionRows`, a chunk call always runs all N rows with each row's prior noise
    ``(chunk_size, max_action_dim)`` from its own episode's generator (rows that did not ask get zeros and are
    dropped), and BID's samples are a call of ``copies`` rows of the asking row alone. The language tokens of every
    row are right-padded to the checkpoint's ``tokenizer_max_length`` with a zero attention mask, so rows of
    different tasks stack and the recorded batch keeps one shape: the models never attend to a masked token and
    their position ids count valid tokens only, so a row's chunk is the one it gets alone, up to float rounding
    (tested). A velocity guidance handle records the N-row batch; activation steering hooks the model and records
    nothing. Both forget single rows (``reset(rows=...)``), so a refilled row restarts while the others stay guided.
    """

    def __init__(self, shared: Any, n: int) -> None:
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

        super().__init__(shared, n)
        self._tokens_key, self._mask_key = OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK
        config = self.model.config
        self._length = getattr(config, "tokenizer_max_length", None)
        self._noise_shape = (int(config.chunk_size), int(config.max_action_dim))
        self._batch: dict[str, Any] | None = None

    def _pad(self, row: dict[str, Any]) -> dict[str, Any]:
        if self._tokens_key not in row or self._length is None:
            return row
        tokens, mask = row[self._tokens_key], row[self._mask_key]
        missing = int(self._length) - int(tokens.shape[1])
        if missing < 0:
            raise ValueError(f"{self._tokens_key} holds {tokens.shape[1]} tokens, more than the checkpoint's "
                             f"tokenizer_max_length={self._length}")
        if missing == 0:
            return row
        out = dict(row)
        out[self._tokens_key] = torch.nn.functional.pad(tokens, (0, missing), value=0)
        out[self._mask_key] = torch.nn.functional.pad(mask, (0, missing), value=0)
        return out

    def _stack(self, rows: list[dict[str, Any]]) -> dict[str, Any]:
        return super()._stack([self._pad(r) for r in rows])

    def _records(self, handle: Any) -> bool:
        from sgac_vla.diffusion.base import LeRobotGuidanceHandle

        return isinstance(handle, LeRobotGuidanceHandle)

    def _push(self, stacked: dict[str, Any], fresh: list[int]) -> None:
        self._batch = stacked

    def _noise(self, rows: Sequence[int], by_row: dict[int, torch.Generator | None], copies: int) -> Tensor:
        shape = (max(copies, 1), *self._noise_shape)
        parts = [torch.randn(shape, generator=by_row[r]) if r in by_row else torch.zeros(shape) for r in rows]
        noise = torch.stack(parts, dim=1).reshape(-1, *self._noise_shape)  # sample-major: sample k of row b at k·B + b
        parameter = next(self.model.parameters())
        return noise.to(device=parameter.device, dtype=parameter.dtype)

    def _call(self, model: Any, slots: Sequence[_Slot], copies: int) -> Tensor:
        """``(copies · rows, H, D)``, sample-major: all N rows for a chunk call, the one asking row for samples."""
        from sgac_vla.diffusion.observation_batches import repeat_rows

        if self._batch is None:
            raise RuntimeError("commit() the control step's observations before asking for chunks")
        rows = [s.index for s in slots] if copies > 0 else list(range(self.n))
        if copies > 0 and len(rows) != 1:
            raise ValueError(f"a sampling call runs one row at a time, got {len(rows)}")
        index = torch.as_tensor(rows)
        inputs: dict[str, Any] = {}
        for key, value in self._batch.items():
            if isinstance(value, Tensor):
                value = value.index_select(0, index.to(value.device))
                inputs[key] = repeat_rows(value, copies) if copies > 1 else value
            else:
                picked = [value[r] for r in rows]
                inputs[key] = picked * max(copies, 1)
        noise = self._noise(rows, {s.index: s.generator for s in slots}, copies)
        handle = self.guidance if model is self.model else None
        with torch.no_grad():
            if self._records(handle):
                with handle.querying():
                    chunk = model.predict_action_chunk(inputs, noise=noise)
            else:
                chunk = model.predict_action_chunk(inputs, noise=noise)
        chunk = self._post(chunk).to(torch.float32)
        return chunk if copies > 0 else self._asking(chunk, slots)

    def chunks(self, slots: Sequence[_Slot], copies: int, request: dict[str, Any]) -> list[Tensor]:
        if request:
            raise ValueError(f"batched π0-family rows take no sampler arguments, got {sorted(request)} (RTC and AC's "
                             "probe run one environment per worker)")
        return self._split(slots, copies)


_ROW_BATCHERS: dict[str | None, type[_Rows]] = {"epsilon": _DiffusionRows, "velocity": _FlowRows}
"""A source's :attr:`~eval_libero.policies.PolicySource.row_family` → the rows that batch it."""


def _count_evals(slot: _Slot, evals: float | None) -> None:
    """Add a call's denoiser evaluations (per row) to the slot's record (``denoiser_evals``). A batched call's
    evaluations are shared equally by the N rows it ran: exact per row for an unguided call; for a guided call
    whose fresh rows (no past yet) run unguided, the split is an average (the total is exact)."""
    if evals is not None:
        slot.record["denoiser_evals"] = slot.record.get("denoiser_evals", 0) + int(round(evals))


# ---------------------------------------------------------------------------------------------- slots
@dataclass
class _Slot:
    index: int
    env: BenchmarkEnv | None = None
    policy: EpisodePolicy | None = None
    episode: Episode | None = None
    driver: ChunkDriver | None = None
    weak_model: Any = None  # BID's weak model (forward contrast), or None
    rtc_options: dict[str, Any] = field(default_factory=dict)
    generator: torch.Generator | None = None
    obs: dict[str, Any] = field(default_factory=dict)
    record: dict[str, Any] = field(default_factory=dict)
    done: bool = False
    latencies: list[float] = field(default_factory=list)
    frames: list[np.ndarray] | None = None
    world: list[dict[str, Any]] = field(default_factory=list)
    noise: ExecutionNoise | None = None
    chunk: np.ndarray | None = None  # the last chunk(s) delivered to this row, (n, H, D): what noise is drawn on
    started: float = 0.0


class _SlotSource:
    """The running slots as a :class:`~sgac_vla.execution.RowSource` (row ``i``: ``live[i]``)."""

    def __init__(self, rows: _Rows, live: Sequence[_Slot]) -> None:
        self.rows, self.live = rows, live

    def batches(self, copies: int) -> bool:
        return self.rows.batches(copies)

    def chunks(self, rows: Sequence[int], copies: int, request: Mapping[str, Any]) -> list[Tensor]:
        return self.rows.chunks([self.live[i] for i in rows], copies, dict(request))

    def weak(self, row: int, copies: int) -> Tensor | None:
        slot = self.live[row]
        return None if slot.weak_model is None else self.rows.weak(slot, slot.weak_model, copies)


class EpisodeLoop:
    """N environment slots of one worker, stepped in lockstep (see the module docstring).

    Args:
        source: the resolved ``--policy``.
        settings: the run's environment settings.
        n: slots (environments) per worker, >= 1.
        shared: ``source.load_shared()`` when already loaded (else loaded on the first episode).

    Use :meth:`run` (an iterable of episodes in, records out in completion order), :meth:`run_one`, or
    :meth:`admit` / :meth:`step` to drive it.

    Attributes:
        loads: how often this loop loaded the policy's model (1 for a whole run, whatever the tasks).
        call_seconds: wall time spent in policy calls (batched calls, per-row calls and BID's weak samples).
        calls: policy calls made (a batched call counts once).
    """

    def __init__(self, source: PolicySource, settings: EnvSettings, n: int = 1, shared: Any = _UNLOADED) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"envs per worker must be an int >= 1, got {n!r}")
        self.source = source
        self.settings = settings
        self.benchmark = get_benchmark(settings.benchmark, "benchmark")
        self.n = n
        self.loads = 0
        self._shared = shared
        self._rows: _Rows | None = None
        self._slots = [_Slot(index=i) for i in range(n)]
        self._wave: Method | None = None  # the guided arm installed on the model
        self._wave_steps = 0  # control steps since the running rows of the wave started
        self._handle: Any = None
        self._weak: dict[str, Any] = {}
        self.call_seconds = 0.0
        self.calls = 0

    # ------------------------------------------------------------------ setup
    def _ensure_loaded(self) -> None:
        if self._shared is _UNLOADED:
            self._shared = self.source.load_shared()
            self.loads += 1
        if self._rows is None:
            shared = self._shared
            batcher = _ROW_BATCHERS.get(self.source.row_family)  # the source says how its rows share a call
            if batcher is _FlowRows and self.n == 1:
                batcher = None  # one π0-family row: its own call (RTC's per-row arguments need it)
            self._rows = _Rows() if batcher is None else batcher(shared, self.n)

    @property
    def free(self) -> int:
        """Slots without an episode."""
        return sum(slot.episode is None for slot in self._slots)

    @property
    def running(self) -> int:
        """Slots running an episode."""
        return self.n - self.free

    def environment(self, slot: int = 0) -> Any:
        """The benchmark's own environment slot ``slot`` holds (kept between episodes of one task), or ``None``."""
        env = self._slots[slot].env
        return None if env is None else env.native

    def accepts(self, episode: Episode) -> bool:
        """Whether ``episode`` may start now: a free slot, and it belongs to the current wave (guided arms run
        alone, one arm at a time)."""
        if not self.free:
            return False
        guided = episode.method.guided
        if self._wave is not None:
            if not (guided and episode.method.label == self._wave.label):
                return False
            # a handle that forgets all rows at once runs synchronous waves: rows join only before the first step
            return self._handle is None or resets_rows(self._handle) or self._wave_steps == 0
        return not guided or self.running == 0

    def _weak_model(self, path: str) -> Any:
        if path not in self._weak:
            self._weak[path] = load_weak_model(path)
        return self._weak[path]

    def _set_wave(self, spec: Method | None) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle, self._wave = None, None
            assert self._rows is not None
            self._rows.attach(None, self._slots)
        if spec is not None:
            self._ensure_loaded()
            assert self._rows is not None
            model = self._shared[0] if isinstance(self._shared, tuple) else getattr(self._shared, "model", None)
            path = spec.weak_path(self.source.weak_checkpoint()) if spec.uses_weak_model else None
            weak = None if path is None else self._weak_model(path)
            config = spec.config(weak_model=weak)
            assert config.guidance is not None
            if not self._rows.batched and self.n > 1:
                raise ValueError(
                    f"method {spec.name!r} with several envs per worker needs a LeRobot DiffusionPolicy or π0-family "
                    "checkpoint"
                )
            if model is None:
                raise ValueError(f"method {spec.name!r} needs a model to guide; this policy has none")
            self._handle = config.guidance.apply(model)
            self._rows.attach(self._handle, self._slots)
            self._wave = spec
            self._wave_steps = 0

    # ------------------------------------------------------------------ episodes
    def admit(self, episode: Episode) -> None:
        """Start ``episode`` in a free slot (check :meth:`accepts` first)."""
        if not self.accepts(episode):
            raise RuntimeError(f"episode {episode.key} cannot start now")
        slot = next(s for s in self._slots if s.episode is None)
        slot.episode = episode
        slot.started = time.perf_counter()
        slot.latencies = []
        slot.world = []
        slot.driver = None
        slot.done = False
        slot.record = base_record(episode)
        slot.frames = [] if self.settings.video_dir is not None else None
        try:
            self._ensure_loaded()
            if episode.method.guided and self._wave is None:
                self._set_wave(episode.method)
            s = self.settings
            rows = self._rows
            assert rows is not None
            if slot.env is None or slot.env.task != episode.task:
                if slot.env is not None:
                    slot.env.close()
                    slot.env, slot.policy = None, None
                mode = "camera" if s.video_dir is not None else self.source.obs_mode
                slot.env = self.benchmark.make_env(episode.task, mode, s)
                slot.policy = self.source.bind_shared(slot.env.native, self._shared)
                rows.bound(slot)
            assert slot.env is not None and slot.policy is not None
            torch.manual_seed(episode.seed)
            slot.generator = torch.Generator().manual_seed(episode.seed)
            self._prepare(episode.method, slot)
            slot.noise, slot.chunk = None, None
            if episode.noise > 0:
                slot.noise = ExecutionNoise(episode.noise, s.noise_correlation, episode.seed)
            slot.obs = slot.env.reset(episode.init, episode.seed, episode.P)
            rows.start(slot)
        except Exception as exc:  # noqa: BLE001 - the episode's failure is data
            self._fail(slot, exc)

    def _prepare(self, spec: Method, slot: _Slot) -> None:
        """The slot's driver for ``spec`` (its rule, the run's latency) and BID's weak model."""
        if spec.rtc and self.n > 1:
            raise ValueError("method 'rtc' passes each row's own RTC arguments to its call: run it with "
                             "--envs-per-worker 1")
        assert slot.policy is not None
        env = slot.env
        hold = None
        if env is not None and env.holds:
            hold = lambda: torch.as_tensor(env.hold_action(), dtype=torch.float32)  # noqa: E731
        slot.driver = arm_driver(spec, slot.policy, self.settings.realtime, 1000.0 / self.benchmark.control_hz, hold)
        slot.rtc_options = spec.rtc_options() if spec.rtc else {}
        path = spec.weak_path(self.source.weak_checkpoint()) if spec.samples_weak_model else None
        slot.weak_model = None if path is None else self._weak_model(path)

    def _fail(self, slot: _Slot, exc: BaseException) -> None:
        slot.record["error"] = f"{type(exc).__name__}: {exc}"
        slot.record["traceback"] = traceback.format_exc(limit=5)
        slot.done = True

    def _finish(self, slot: _Slot) -> dict[str, Any]:
        record = slot.record
        episode = slot.episode
        assert episode is not None
        outcome = None
        if slot.env is not None and slot.driver is not None and record.get("error") is None:
            outcome = slot.env.outcome()
        close_record(record, episode, slot.driver, self.settings, slot.frames, slot.latencies, slot.started, slot.world,
                     outcome)
        if self.n > 1:
            record["envs_per_worker"] = self.n  # batched numbers differ from N = 1 in floating-point rounding
        slot.episode, slot.driver, slot.record, slot.done = None, None, {}, False
        return record

    def _ended(self, slots: Sequence[_Slot]) -> list[dict[str, Any]]:
        return [self._finish(s) for s in slots if s.episode is not None and s.done]

    # ------------------------------------------------------------------ one control step
    def step(self) -> list[dict[str, Any]]:
        """Advance every running slot by one control step; returns the records of the episodes that ended."""
        done = self._ended(self._slots)
        live = [s for s in self._slots if s.episode is not None]
        rows = self._rows
        if live:
            assert rows is not None
            done += self._observe(rows, live)
            live = [s for s in live if s.episode is not None]
        if live:
            assert rows is not None
            for slot, action in zip(live, self._call(rows, live), strict=True):
                if action is not None and not slot.done:
                    self._act(slot, action)
            done += self._ended(live)
            self._wave_steps += 1
        if self.running == 0:
            self._wave_steps = 0
            if self._wave is not None:
                self._set_wave(None)  # the wave drained: the model is plain again
        return done

    def _observe(self, rows: _Rows, live: list[_Slot]) -> list[dict[str, Any]]:
        for slot in live:
            try:
                rows.observe(slot)
            except Exception as exc:  # noqa: BLE001 - an observation the model refuses ends that episode
                self._fail(slot, exc)
        done = self._ended(live)
        live = [s for s in live if s.episode is not None]
        if not live:
            return done
        try:
            rows.commit(live)
        except Exception as exc:  # noqa: BLE001 - the batch the model records failed: every running episode ends
            for slot in live:
                self._fail(slot, exc)
            return done + self._ended(live)
        for slot in live:
            if slot.frames is not None and slot.env is not None:
                frame = slot.env.video_frame()
                if frame is not None:
                    slot.frames.append(frame)
        return done

    def _call(self, rows: _Rows, live: list[_Slot]) -> list[np.ndarray | None]:
        """The step's calls and actions for the running slots (:func:`sgac_vla.execution.drive_many`: one call for
        the rows that ask alike when the rows batch, else one per row): per slot its action ``(D,)``, or ``None``
        for a slot whose step failed (the slot is failed)."""

        def on_call(indices: Sequence[int], seconds: float, weak: bool) -> None:
            self.call_seconds += seconds
            self.calls += 1
            for i in indices:
                slot = live[i]
                if weak:
                    slot.latencies[-1] += seconds  # BID's weak samples belong to the same query as the strong ones
                else:
                    slot.latencies.append(seconds)
                _count_evals(slot, rows.last_evals)

        drivers = []
        for slot in live:
            assert slot.driver is not None
            drivers.append(slot.driver)
        actions: list[np.ndarray | None] = []
        for slot, outcome in zip(live, drive_many(drivers, _SlotSource(rows, live), on_call), strict=True):
            if outcome.error is not None or outcome.action is None:
                self._fail(slot, outcome.error or RuntimeError("no action"))
                actions.append(None)
                continue
            if outcome.chunk is not None and slot.noise is not None:
                arr = outcome.chunk.detach().cpu().numpy()
                slot.chunk = arr.reshape(-1, arr.shape[-2], arr.shape[-1])
            actions.append(outcome.action[0].detach().cpu().numpy())
        return actions

    def _act(self, slot: _Slot, action: np.ndarray) -> None:
        assert slot.env is not None
        try:
            if slot.noise is not None:  # BID's correlated noise on what the robot executes, not on what it plans
                action = self._noisy(slot, action)
            slot.world.append(slot.env.world(action))
            result = slot.env.step(action)
            slot.obs = result.obs
            if result.done:
                slot.record["success"] = bool(result.success)
                slot.done = True
        except Exception as exc:  # noqa: BLE001
            self._fail(slot, exc)

    @staticmethod
    def _noisy(slot: _Slot, action: np.ndarray) -> np.ndarray:
        """``action`` plus the episode's execution noise: at every step that merged a fresh chunk (a query, as BID
        draws per query) a fresh draw on that chunk from the action it executes now — the executed action's own
        position when the rule replanned onto it (of several samples, the one nearest the executed action), else
        the chunk's first action that is not stale (its delay); otherwise the current draw's next entry."""
        assert slot.noise is not None and slot.driver is not None
        last = slot.driver.trace[-1]
        queried = bool(last.queried[0])
        base = None
        if queried and slot.chunk is not None:
            horizon = slot.chunk.shape[1]
            if bool(last.replanned[0]):
                age = 0 if math.isnan(float(last.age[0])) else int(last.age[0])
                start = min(age, horizon - 1)
                nearest = int(np.argmin(np.linalg.norm(slot.chunk[:, start] - action[None], axis=-1)))
            else:  # merged but kept or blended (AC's keep, EMA): the draw follows the new chunk from now on
                start = min(slot.driver.calls[-1].delay_steps if slot.driver.calls else 0, horizon - 1)
                nearest = 0
            base = slot.chunk[nearest, start:]
        return slot.noise(action, queried, base)

    # ------------------------------------------------------------------ drivers
    def fill(self, pending: deque[Episode], more: Callable[[], Episode | None] | None = None) -> None:
        """The one wave scheduler of every feeder: admit episodes from the front of ``pending``, in order, while
        they may start (:meth:`accepts`); when nothing runs and the front one may not (it belongs to another
        wave), the installed guidance is removed and it starts a new wave. ``more`` tops ``pending`` up after each
        admission (``None`` when it has no more)."""

        def take() -> Episode:
            episode = pending.popleft()
            if not pending and more is not None:
                following = more()
                if following is not None:
                    pending.append(following)
            return episode

        while pending and self.accepts(pending[0]):
            self.admit(take())
        if pending and not self.running:
            self._set_wave(None)
            self.admit(take())

    def run(self, episodes: Iterable[Episode]) -> Iterator[dict[str, Any]]:
        """Run ``episodes``, taken in order and only when a slot is free (an episode of another wave waits
        until the running wave drains); yields records in completion order."""
        source = iter(episodes)
        pending: deque[Episode] = deque()
        first = next(source, None)
        if first is not None:
            pending.append(first)
        while pending or self.running:
            self.fill(pending, lambda: next(source, None))
            yield from self.step()

    def run_one(self, episode: Episode) -> dict[str, Any]:
        """Run one episode to its end (no other episode running); returns its record."""
        if self.running:
            raise RuntimeError("run_one needs an idle loop")
        (record,) = list(self.run([episode]))
        return record

    def close(self) -> None:
        """Remove guidance, close every environment and drop the model."""
        if self._rows is not None:
            self._set_wave(None)
        for slot in self._slots:
            if slot.env is not None:
                slot.env.close()
            slot.env, slot.policy, slot.episode = None, None, None
        self._rows = None
        self._shared = _UNLOADED


class SharedEpisodeLoop:
    """An :class:`EpisodeLoop` that several threads feed: :meth:`run_episode` (thread-safe) blocks until its
    episode's record is ready, while one engine thread steps all slots (a Ray actor with ``max_concurrency = n``
    holds one)."""

    def __init__(self, source: PolicySource, settings: EnvSettings, n: int) -> None:
        import threading

        self.loop = EpisodeLoop(source, settings, n)
        self._cond = threading.Condition()
        self._pending: deque[Episode] = deque()
        self._results: dict[str, dict[str, Any]] = {}
        self._failure: BaseException | None = None
        self._thread = threading.Thread(target=self._engine, daemon=True, name="episode-loop")
        self._thread.start()

    def run_episode(self, episode: Episode) -> dict[str, Any]:
        """Run ``episode`` in the next free slot of its wave; returns its record."""
        with self._cond:
            self._pending.append(episode)
            self._cond.notify_all()
            while episode.key not in self._results:
                if self._failure is not None:
                    raise RuntimeError(f"the episode loop stopped: {self._failure}") from self._failure
                self._cond.wait()
            return self._results.pop(episode.key)

    def _engine(self) -> None:
        loop = self.loop
        try:
            while True:
                with self._cond:
                    while not self._pending and not loop.running:
                        self._cond.wait()
                    loop.fill(self._pending)
                done = loop.step()
                if done:
                    with self._cond:
                        self._results.update((r["key"], r) for r in done)
                        self._cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - waiting callers must learn why
            with self._cond:
                self._failure = exc
                self._cond.notify_all()


class ExternalRow:
    """One slot of an :class:`EpisodeLoop` (N = 1) whose environment lives elsewhere: the caller hands in each
    control step's observation and gets the action back (a model server answering a remote benchmark).

    Per step it runs exactly the loop's per-row path — observe and commit the observation (the row's history and a
    live guidance handle record it), one call when the slot's driver wants a chunk (its rule, BID's weak samples,
    RTC's arguments, AC's probe), delivery, ``driver.act()`` — with the episode seeded as :meth:`EpisodeLoop.admit`
    seeds it (``torch.manual_seed(seed)`` and the row's noise generator), so an episode whose environment is reset
    to the same (task, init, seed, P) gets the same actions as ``sgac-eval`` gives it (the world pauses for each
    call: latency 0, no ``--realtime``). A guided method's guidance is installed on the model for the episode and
    removed by :meth:`end`; one model serves one guided row at a time.

    Args:
        source: the policy source (not the scripted expert, which reads the simulator itself).
        settings: the environment settings the remote benchmark runs with (its name: the control period).
        shared: ``source.load_shared()`` when already loaded (e.g. once per server).
    """

    def __init__(self, source: PolicySource, settings: EnvSettings, shared: Any = _UNLOADED) -> None:
        self._loop = EpisodeLoop(source, settings, 1, shared)
        self._slot = self._loop._slots[0]

    @property
    def shared(self) -> Any:
        """What the row's policy runs on (``source.load_shared()``), loaded on the first :meth:`start`."""
        return self._loop._shared

    @property
    def driver(self) -> ChunkDriver | None:
        """The running episode's driver (``None`` between episodes)."""
        return self._slot.driver

    @property
    def running(self) -> bool:
        """An episode is running (started and not ended)."""
        return self._slot.episode is not None

    def start(self, episode: Episode, obs: dict[str, Any]) -> None:
        """Start ``episode`` (its method, seed and identity) at its first observation ``obs``.

        Raises:
            ValueError: the method cannot run on this policy (e.g. a guided method without a model).
            RuntimeError: an episode is still running (call :meth:`end` first).
        """
        loop, slot = self._loop, self._slot
        if slot.episode is not None:
            raise RuntimeError("ExternalRow.start: an episode is running; end() it first")
        loop._ensure_loaded()
        rows = loop._rows
        assert rows is not None
        if episode.method.guided:
            loop._set_wave(episode.method)
        if slot.policy is None:
            slot.policy = loop.source.bind_shared(None, loop._shared)  # type: ignore[arg-type] - no local env
            rows.bound(slot)
        slot.episode, slot.started, slot.latencies, slot.world = episode, time.perf_counter(), [], []
        slot.record, slot.done, slot.frames = base_record(episode), False, None
        torch.manual_seed(episode.seed)
        slot.generator = torch.Generator().manual_seed(episode.seed)
        loop._prepare(episode.method, slot)
        slot.noise, slot.chunk = None, None
        slot.obs = obs
        rows.start(slot)

    def act(self, obs: dict[str, Any] | None = None) -> np.ndarray:
        """The action ``(D,)`` (float32, the benchmark's units) for this step's observation ``obs`` (``None``: the
        one :meth:`start` was given, on the first step).

        Raises:
            RuntimeError: no episode is running, or the policy call failed (the message says why).
        """
        loop, slot, rows = self._loop, self._slot, self._loop._rows
        if slot.episode is None or slot.driver is None or rows is None:
            raise RuntimeError("ExternalRow.act: no episode is running; start() one first")
        if obs is not None:
            slot.obs = obs
        rows.observe(slot)
        rows.commit([slot])
        (action,) = loop._call(rows, [slot])
        if slot.done or action is None:
            raise RuntimeError(str(slot.record.get("error")))
        return action

    def summary(self) -> dict[str, Any]:
        """The running episode's counts so far: control ``steps``, ``model_calls``, ``replans`` (AC's replaced
        plans) and, for a LeRobot DiffusionPolicy, ``denoiser_evals``."""
        driver = self._slot.driver
        if driver is None:
            return {}
        out: dict[str, Any] = {
            "steps": len(driver.trace),
            "model_calls": int(driver.num_queries),
            "replans": int(sum(bool(t.replanned[0]) for t in driver.trace)),
        }
        if "denoiser_evals" in self._slot.record:
            out["denoiser_evals"] = int(self._slot.record["denoiser_evals"])
        return out

    def end(self) -> None:
        """End the running episode (if any) and remove its guidance from the model."""
        slot = self._slot
        slot.episode, slot.driver, slot.record, slot.done, slot.obs = None, None, {}, False, {}
        if self._loop._wave is not None:
            self._loop._set_wave(None)

    def close(self) -> None:
        """End the episode and drop the policy."""
        self.end()
        self._loop.close()


def run_loop(
    episodes: Sequence[Episode], source: PolicySource, settings: EnvSettings, n: int = 1, shared: Any = _UNLOADED
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` on one :class:`EpisodeLoop` of ``n`` slots in this process; yields records."""
    loop = EpisodeLoop(source, settings, n, shared)
    try:
        yield from loop.run(batch_order(episodes))
    finally:
        loop.close()
