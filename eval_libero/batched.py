"""Batched evaluation: N environments per worker in lockstep, one batched policy call per control step.

A :class:`BatchedRunner` holds N *slots*. Each slot runs one episode at a time in its own environment (rebuilt
when its next episode is of another task), with its own executor (batch 1: exactly the executor an unbatched
episode uses, so every row follows its own method's rules — OL, CL, EMA, AC and BID rows can share a worker).
Per control step:

1. every running slot's observation is preprocessed (as the unbatched policy does) and the N rows are stacked;
   a DiffusionPolicy's observation window comes from an N-row :class:`~sgac_vla.history.ObservationHistory`
   (a refilled row restarts its window: the warm-up rule repeats its first frame, as LeRobot's queues do);
2. *probe*: each slot's executor steps; one that needs a chunk asks its chunk source, which raises
   :class:`NeedChunk` before the executor changes any state, so the step is simply repeated in 4.; OL and BID rows
   that still have queued actions do not ask and are not part of the call;
3. **one** model call for the chunks of all asking rows. It always has all N rows (rows that did not ask are
   computed and dropped), and each row's prior noise is drawn from its own episode's generator (seeded with the
   episode seed): with fixed shapes a row's chunk does not depend on which other rows share the call, so a record
   depends on its episode and N only. A BID row's ``n`` samples are one call of ``n`` rows of its own (already a
   batch; padding it to N rows would cost N times the samples);
4. the asking slots step again and get their chunk; every running slot's environment steps.

A slot whose episode ended takes the next episode at once. Guided methods run in *waves*: the guidance of one
guided method is installed on the model while only episodes of that method run (its handle sees the N-row batch
every step); episodes of another method wait until the wave drains. The LeRobot handles forget single rows
(``reset(rows=...)``), so a refilled row restarts its own past (its first call is its row of the unguided call)
while the others stay guided; with a handle that cannot, rows of a guided wave start together and refill when all
of them ended (synchronous waves).
Guided batching needs a LeRobot DiffusionPolicy checkpoint; other sources (the scripted expert, plugins, the π0
family) step in lockstep with one call per asking row.

Records are those of :func:`eval_libero.workspace.run_episode` (same keys and fields); ``latency_*`` are the wall
times of the calls the row took part in. With N = 1 the records equal the unbatched runner's.
"""

from __future__ import annotations

import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from eval_libero.env import LiberoSpatialEnv
from eval_libero.methods import GUIDED_METHODS, MethodSpec, _weak_model, method_config, weak_checkpoint_for
from eval_libero.moving_target import MovingTarget, heading_from_seed
from eval_libero.planning import EnvSettings, Episode
from eval_libero.policies import EpisodePolicy, LeRobotSource, PolicySource
from eval_libero.realtime import realtime_executor
from eval_libero.workspace import _base_record, close_record

__all__ = ["BatchedRunner", "NeedChunk", "SharedBatchedRunner", "batch_order", "run_batched"]

_UNLOADED = object()


class NeedChunk(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised by a slot's chunk source when the executor asks for a chunk that is not computed yet."""

    def __init__(self, copies: int) -> None:
        super().__init__(copies)
        self.copies = copies


def batch_order(episodes: Iterable[Episode]) -> list[Episode]:
    """The order a batched worker takes episodes in: unguided methods first, task-major (they share calls),
    then each guided method as one wave, task-major."""
    return sorted(
        episodes,
        key=lambda e: (e.method.name in GUIDED_METHODS, e.method.label if e.method.name in GUIDED_METHODS else "",
                       e.task, e.init, e.seed, e.P),
    )


# ---------------------------------------------------------------------------------------------- models
class _Rows:
    """How a slot's observations become model inputs and chunks: one call for many rows, or one per row."""

    batched = False

    def batches(self, copies: int) -> bool:
        """Whether requests of ``copies`` (0: one chunk) are served by one call for all asking rows."""
        return False

    def start(self, slot: _Slot) -> None:
        """A new episode in ``slot`` (its row's past is forgotten)."""

    def observe(self, slot: _Slot) -> None:
        """Record the step's observation of a running slot (``slot.obs``)."""
        assert slot.policy is not None
        slot.policy.observe(slot.obs)

    def commit(self, slots: Sequence[_Slot]) -> None:
        """All running slots observed: complete the step's record (the N-row batch, for batched rows)."""

    def chunks(self, slots: Sequence[_Slot], copies: int) -> list[Tensor]:
        """Per slot, a chunk ``(1, H, D)`` (``copies == 0``) or ``copies`` samples ``(1, copies, H, D)``."""
        out = []
        for slot in slots:
            assert slot.policy is not None
            out.append(slot.policy(slot.obs) if copies == 0 else slot.policy.sample(slot.obs, copies))
        return out

    def weak(self, slot: _Slot, model: Any, copies: int) -> Tensor:
        """BID's weak samples for one slot, ``(1, copies, H, D)``."""
        assert slot.policy is not None
        return slot.policy.sample_with(model, slot.obs, copies)


class _DiffusionRows(_Rows):
    """A LeRobot DiffusionPolicy over N rows: the window from an N-row history, one call for the asking rows."""

    batched = True

    def __init__(self, shared: Any, n: int) -> None:
        from sgac_vla.diffusion.batching import stack_cameras
        from sgac_vla.history import ObservationHistory

        self.model, self._pre, self._post = shared
        self.n = n
        self._stack_cameras = stack_cameras
        self._cameras = list(self.model.config.image_features)
        self._history = ObservationHistory(n_obs_steps=int(self.model.config.n_obs_steps))
        self._rows: list[dict[str, Any] | None] = [None] * n
        self._fresh: set[int] = set()

    def start(self, slot: _Slot) -> None:
        self._fresh.add(slot.index)

    def observe(self, slot: _Slot) -> None:
        assert slot.policy is not None
        self._rows[slot.index] = slot.policy.preprocess(slot.obs)  # type: ignore[attr-defined]

    def commit(self, slots: Sequence[_Slot]) -> None:
        filler = next(r for r in self._rows if r is not None)
        rows = [r if r is not None else filler for r in self._rows]  # a slot never used yet repeats a row
        stacked: dict[str, Any] = {}
        for key, value in rows[0].items():
            if isinstance(value, Tensor):
                stacked[key] = torch.cat([r[key] for r in rows], dim=0)
            else:
                stacked[key] = [item for r in rows for item in r[key]]
        handle = _guidance(self.model)
        if self._fresh:
            fresh = sorted(self._fresh)
            self._history.reset(rows=fresh)
            if handle is not None:
                if resets_rows(handle):
                    handle.reset(rows=fresh)  # the other rows keep their past
                else:
                    handle.reset()  # a new synchronous wave: every row starts now (see BatchedRunner.accepts)
            self._fresh.clear()
        if handle is not None:
            handle.observe(stacked)
        window = {k: v for k, v in stacked.items() if isinstance(v, Tensor)}
        self._history.push(self._stack_cameras(window, self._cameras))

    def _call(self, model: Any, slots: Sequence[_Slot], copies: int) -> Tensor:
        """``(copies · rows, H, D)``, sample-major, for the rows of ``slots``.

        A chunk call (``copies == 0``) always runs all N rows (rows that did not ask get zero noise and are
        dropped): a fixed shape keeps each row's numbers independent of how many rows asked, so a record depends on
        its episode and N only; and a guided call needs every row its handle records. A sampling call (BID's
        ``copies`` samples) runs the one asking row (``slots`` holds one slot): its shape is fixed by ``copies``,
        so it needs no padding — which would cost N times the samples.
        """
        from sgac_vla.diffusion.batching import repeat_rows

        window = self._history.window()
        rows = list(range(self.n)) if copies == 0 else [s.index for s in slots]
        if copies > 0 and len(rows) != 1:
            raise ValueError(f"a sampling call runs one row at a time, got {len(rows)}")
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
        handle = _guidance(model) if model is self.model else None
        with torch.no_grad():
            if handle is not None:
                with handle.querying():
                    chunk = model.diffusion.generate_actions(inputs, noise=noise)
            else:
                chunk = model.diffusion.generate_actions(inputs, noise=noise)
        chunk = self._post(chunk).to(torch.float32)
        if copies > 0:
            return chunk
        keep = torch.as_tensor([s.index for s in slots])  # the asking rows only
        return chunk.index_select(0, keep.to(chunk.device))

    def batches(self, copies: int) -> bool:
        return copies == 0

    def chunks(self, slots: Sequence[_Slot], copies: int) -> list[Tensor]:
        if copies > 0:  # (copies, H, D) of one row -> (1, copies, H, D)
            return [self._call(self.model, [slot], copies).unsqueeze(0) for slot in slots]
        chunk = self._call(self.model, slots, copies)
        return [chunk[i : i + 1] for i in range(len(slots))]

    def weak(self, slot: _Slot, model: Any, copies: int) -> Tensor:
        return self._call(model, [slot], copies).unsqueeze(0)


def _guidance(model: Any) -> Any:
    from sgac_vla.handle import guidance_of

    return guidance_of(model)


def resets_rows(handle: Any) -> bool:
    """Whether a guidance handle can forget the past of some rows only (``reset(rows=...)``)."""
    import inspect

    return "rows" in inspect.signature(handle.reset).parameters


# ---------------------------------------------------------------------------------------------- slots
class _SlotSource:
    """The chunk source a slot's executor sees: chunks computed by the batched call, else :class:`NeedChunk`."""

    def __init__(self) -> None:
        self.ready: dict[int, Tensor] = {}

    def observe(self, obs: Any) -> None:
        """Observations are recorded by the runner for all rows at once."""

    def reset(self) -> None:
        self.ready.clear()

    def _take(self, copies: int) -> Tensor:
        chunk = self.ready.pop(copies, None)
        if chunk is None:
            raise NeedChunk(copies)
        return chunk

    def __call__(self, obs: Any) -> Tensor:
        return self._take(0)

    def sample(self, obs: Any, n: int) -> Tensor:
        return self._take(n)


@dataclass
class _Slot:
    index: int
    env: LiberoSpatialEnv | None = None
    policy: EpisodePolicy | None = None
    episode: Episode | None = None
    executor: Any = None
    source: _SlotSource = field(default_factory=_SlotSource)
    generator: torch.Generator | None = None
    obs: dict[str, Any] = field(default_factory=dict)
    record: dict[str, Any] = field(default_factory=dict)
    latencies: list[float] = field(default_factory=list)
    frames: list[np.ndarray] | None = None
    started: float = 0.0
    action: Tensor | None = None


class BatchedRunner:
    """N environment slots of one worker, stepped in lockstep (see the module docstring).

    Args:
        source: the resolved ``--policy``.
        settings: the run's environment settings.
        n: slots (environments) per worker, >= 1.
        shared: ``source.load_shared()`` when already loaded (else loaded on the first episode).

    Use :meth:`run` (an iterable of episodes in, records out in completion order) or :meth:`admit` /
    :meth:`step` to drive it.
    """

    def __init__(self, source: PolicySource, settings: EnvSettings, n: int, shared: Any = _UNLOADED) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"envs per worker must be an int >= 1, got {n!r}")
        self.source = source
        self.settings = settings
        self.n = n
        self.loads = 0
        self._shared = shared
        self._rows: _Rows | None = None
        self._slots = [_Slot(index=i) for i in range(n)]
        self._wave: MethodSpec | None = None  # the guided method installed on the model
        self._wave_steps = 0  # control steps since the running rows of the wave started
        self._handle: Any = None
        self._weak: dict[str, Any] = {}
        self.call_seconds = 0.0
        """Wall time spent in policy calls (batched calls, per-row calls and BID's weak samples), seconds."""
        self.calls = 0
        """Policy calls made (a batched call counts once)."""

    # ------------------------------------------------------------------ setup
    def _ensure_loaded(self) -> None:
        if self._shared is _UNLOADED:
            self._shared = self.source.load_shared()
            self.loads += 1
        if self._rows is None:
            shared = self._shared
            diffusion = isinstance(self.source, LeRobotSource) and shared[0].config.type == "diffusion"
            self._rows = _DiffusionRows(shared, self.n) if diffusion else _Rows()

    @property
    def free(self) -> int:
        """Slots without an episode."""
        return sum(slot.episode is None for slot in self._slots)

    @property
    def running(self) -> int:
        return self.n - self.free

    def accepts(self, episode: Episode) -> bool:
        """Whether ``episode`` may start now: a free slot, and it belongs to the current wave (guided methods
        run alone, one method at a time)."""
        if not self.free:
            return False
        guided = episode.method.name in GUIDED_METHODS
        if self._wave is not None:
            if not (guided and episode.method.label == self._wave.label):
                return False
            # a handle that forgets all rows at once runs synchronous waves: rows join only before the first step
            return self._handle is None or resets_rows(self._handle) or self._wave_steps == 0
        return not guided or self.running == 0

    def _weak_path(self, spec: MethodSpec) -> str | None:
        """The weak checkpoint of ``spec`` (``bid`` / ``ag``), by :func:`~eval_libero.methods.weak_checkpoint_for`."""
        return weak_checkpoint_for(spec, self.source.weak_checkpoint())

    def _weak_model(self, path: str) -> Any:
        if path not in self._weak:
            self._weak[path] = _weak_model(path)
        return self._weak[path]

    def _set_wave(self, spec: MethodSpec | None) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle, self._wave = None, None
        if spec is not None:
            self._ensure_loaded()
            model = self._shared[0] if isinstance(self._shared, tuple) else getattr(self._shared, "model", None)
            path = self._weak_path(spec) if spec.name == "ag" else None  # raises for ag without one
            weak = None if path is None else self._weak_model(path)
            config = spec.config(weak_model=weak)
            assert config.guidance is not None
            if not (self._rows is not None and self._rows.batched) and self.n > 1:
                raise ValueError(
                    f"method {spec.name!r} with several envs per worker needs a LeRobot DiffusionPolicy checkpoint"
                )
            self._handle = config.guidance.apply(model)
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
        slot.executor = None
        slot.record = _base_record(episode)
        slot.frames = [] if self.settings.video_dir is not None else None
        try:
            self._ensure_loaded()
            if episode.method.name in GUIDED_METHODS and self._wave is None:
                self._set_wave(episode.method)
            s = self.settings
            if slot.env is None or slot.env.task != episode.task:
                if slot.env is not None:
                    slot.env.close()
                    slot.env, slot.policy = None, None
                mode = "camera" if s.video_dir is not None else self.source.obs_mode
                slot.env = LiberoSpatialEnv(
                    episode.task, mode, s.image_size, s.max_steps, s.num_wait_steps, convention=s.convention
                )
                slot.policy = self.source.bind_shared(slot.env, self._shared)
            assert slot.env is not None and slot.policy is not None and self._rows is not None
            torch.manual_seed(episode.seed)
            slot.generator = torch.Generator().manual_seed(episode.seed)
            slot.executor = self._executor(episode.method, slot)
            target = None
            if episode.P > 0:
                target = MovingTarget(episode.P, heading_from_seed(episode.seed), start=s.start, bounds=s.bounds)
            slot.obs = slot.env.reset(episode.init, seed=episode.seed % (2**31), target=target)
            if not self._rows.batched:
                slot.policy.reset()  # batched rows: the slot's policy only preprocesses; its row restarts below
            slot.source.reset()
            self._rows.start(slot)
        except Exception as exc:  # noqa: BLE001 - the episode's failure is data
            self._fail(slot, exc)

    def _executor(self, spec: MethodSpec, slot: _Slot) -> Any:
        if spec.name == "rtc":
            raise ValueError("method 'rtc' passes each row's own RTC arguments to its call: run it with "
                             "--envs-per-worker 1")
        weak = None
        weak_path = self._weak_path(spec) if spec.name == "bid" else None
        if weak_path is not None:
            weak_model = self._weak_model(weak_path)
            copies = int(spec.params["num_samples"])
            rows = self._rows
            assert rows is not None
            weak = lambda obs: self._timed(slot, lambda: rows.weak(slot, weak_model, copies), join=True)  # noqa: E731
        assert slot.policy is not None
        # the wave's guidance is installed once, on the model; AC's stats are the slot policy's (stats: checkpoint)
        config = replace(method_config(spec, slot.policy), guidance=None)
        executor = config.compose(slot.source, weak=weak).executor
        if self.settings.realtime is None:
            return executor
        # real time: the row runs its queue (or idles) while its call is in flight, and asks only when none is;
        # a measured latency is the batched call's wall time
        return realtime_executor(
            executor,
            self.settings.realtime,
            spec.name,
            measure=lambda: 1000.0 * slot.latencies[-1],
            prefetch=bool(spec.params.get("prefetch")),
        )

    def _timed(self, slot: _Slot, fn: Callable[[], Tensor], join: bool = False) -> Tensor:
        start = time.perf_counter()
        out = fn()
        elapsed = time.perf_counter() - start
        self.call_seconds += elapsed
        self.calls += 1
        if join and slot.latencies:
            slot.latencies[-1] += elapsed  # BID's weak samples belong to the same query
        else:
            slot.latencies.append(elapsed)
        return out

    def _fail(self, slot: _Slot, exc: BaseException) -> None:
        slot.record["error"] = f"{type(exc).__name__}: {exc}"
        slot.record["traceback"] = traceback.format_exc(limit=5)
        slot.action = None
        slot.record["_done"] = True

    def _finish(self, slot: _Slot) -> dict[str, Any]:
        record = slot.record
        record.pop("_done", None)
        episode = slot.episode
        assert episode is not None
        close_record(record, episode, slot.executor, self.settings, slot.frames, slot.latencies, slot.started)
        if self.n > 1:
            record["envs_per_worker"] = self.n  # batched numbers differ from N = 1 in floating-point rounding
        slot.episode, slot.executor, slot.record = None, None, {}
        return record

    # ------------------------------------------------------------------ one control step
    def step(self) -> list[dict[str, Any]]:
        """Advance every running slot by one control step; returns the records of the episodes that ended."""
        done = [self._finish(s) for s in self._slots if s.episode is not None and s.record.get("_done")]
        live = [s for s in self._slots if s.episode is not None]
        if not live:
            self._after(done)
            return done
        rows = self._rows
        assert rows is not None
        for slot in live:
            try:
                rows.observe(slot)
            except Exception as exc:  # noqa: BLE001 - an observation the model refuses ends that episode
                self._fail(slot, exc)
        done += [self._finish(s) for s in live if s.record.get("_done")]
        live = [s for s in live if s.episode is not None]
        if not live:
            self._after(done)
            return done
        try:
            rows.commit(live)
        except Exception as exc:  # noqa: BLE001 - the batch the model records failed: every running episode ends
            for slot in live:
                self._fail(slot, exc)
            done += [self._finish(s) for s in live]
            self._after(done)
            return done
        for slot in live:
            if slot.frames is not None and slot.env is not None:
                frame = slot.env.video_frame()
                if frame is not None:
                    slot.frames.append(frame)
        asking: dict[int, list[_Slot]] = {}
        for slot in live:
            try:
                slot.action = slot.executor.step(slot.obs)
            except NeedChunk as need:
                asking.setdefault(need.copies, []).append(slot)
                slot.action = None
            except Exception as exc:  # noqa: BLE001
                self._fail(slot, exc)
        for copies, group in asking.items():
            calls = [group] if rows.batches(copies) else [[slot] for slot in group]  # one call, or one per row
            for call in calls:
                start = time.perf_counter()
                try:
                    chunks = rows.chunks(call, copies)
                except Exception as exc:  # noqa: BLE001 - the call failed for every row in it
                    for slot in call:
                        self._fail(slot, exc)
                    continue
                elapsed = time.perf_counter() - start
                self.call_seconds += elapsed
                self.calls += 1
                for slot, chunk in zip(call, chunks, strict=True):
                    slot.latencies.append(elapsed)
                    slot.source.ready[copies] = chunk
            for slot in group:
                if slot.record.get("_done"):
                    continue
                try:
                    slot.action = slot.executor.step(slot.obs)
                except Exception as exc:  # noqa: BLE001
                    self._fail(slot, exc)
        for slot in live:
            if slot.record.get("_done"):
                continue
            try:
                assert slot.env is not None and slot.action is not None
                result = slot.env.step(slot.action[0].detach().cpu().numpy())
                slot.obs = result.obs
                if result.done:
                    slot.record["success"] = bool(result.success)
                    slot.record["_done"] = True
            except Exception as exc:  # noqa: BLE001
                self._fail(slot, exc)
        done += [self._finish(s) for s in live if s.record.get("_done")]
        self._wave_steps += 1
        self._after(done)
        return done

    def _after(self, done: list[dict[str, Any]]) -> None:
        if self.running == 0:
            self._wave_steps = 0
            if self._wave is not None:
                self._set_wave(None)  # the wave drained: the model is plain again

    def run(self, episodes: Iterable[Episode]) -> Iterator[dict[str, Any]]:
        """Run ``episodes``, taken in order and only when a slot is free (an episode of another wave waits
        until the running wave drains); yields records in completion order."""
        source = iter(episodes)
        head = next(source, None)
        while head is not None or self.running:
            while head is not None and self.accepts(head):
                self.admit(head)
                head = next(source, None)
            if head is not None and not self.running:
                self._set_wave(None)
                self.admit(head)
                head = next(source, None)
            yield from self.step()

    def close(self) -> None:
        """Remove guidance, close every environment and drop the model."""
        self._set_wave(None)
        for slot in self._slots:
            if slot.env is not None:
                slot.env.close()
            slot.env, slot.policy, slot.episode = None, None, None
        self._rows = None
        self._shared = _UNLOADED


class SharedBatchedRunner:
    """A :class:`BatchedRunner` that several threads feed: :meth:`run_episode` (thread-safe) blocks until its
    episode's record is ready, while one engine thread steps all slots (a Ray actor with ``max_concurrency = n``
    holds one)."""

    def __init__(self, source: PolicySource, settings: EnvSettings, n: int) -> None:
        import threading

        self.runner = BatchedRunner(source, settings, n)
        self._cond = threading.Condition()
        self._pending: deque[Episode] = deque()
        self._results: dict[str, dict[str, Any]] = {}
        self._failure: BaseException | None = None
        self._thread = threading.Thread(target=self._engine, daemon=True, name="batched-engine")
        self._thread.start()

    def run_episode(self, episode: Episode) -> dict[str, Any]:
        """Run ``episode`` in the next free slot of its wave; returns its record."""
        with self._cond:
            self._pending.append(episode)
            self._cond.notify_all()
            while episode.key not in self._results:
                if self._failure is not None:
                    raise RuntimeError(f"the batched engine stopped: {self._failure}") from self._failure
                self._cond.wait()
            return self._results.pop(episode.key)

    def _engine(self) -> None:
        runner = self.runner
        try:
            while True:
                with self._cond:
                    while not self._pending and not runner.running:
                        self._cond.wait()
                    while self._pending and runner.accepts(self._pending[0]):
                        runner.admit(self._pending.popleft())
                    if self._pending and not runner.running:
                        runner._set_wave(None)
                        runner.admit(self._pending.popleft())
                done = runner.step()
                if done:
                    with self._cond:
                        self._results.update((r["key"], r) for r in done)
                        self._cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - waiting callers must learn why
            with self._cond:
                self._failure = exc
                self._cond.notify_all()


def run_batched(
    episodes: Sequence[Episode], source: PolicySource, settings: EnvSettings, n: int, shared: Any = _UNLOADED
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` on one :class:`BatchedRunner` of ``n`` slots in this process; yields records."""
    runner = BatchedRunner(source, settings, n, shared)
    try:
        yield from runner.run(batch_order(episodes))
    finally:
        runner.close()
