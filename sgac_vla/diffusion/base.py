"""What velocity (π0 family) and ε (DiffusionPolicy) guidance share: the supported LeRobot classes, and one
handle base class that records observations, picks each call's path and installs the entry points.

**Supported classes** (:data:`LEROBOT_POLICIES`, the one table adapters, handles and ``SGACPolicy`` read):
a policy is recognised by ``isinstance`` against LeRobot's own class, looked up only in LeRobot modules that
are already imported. A LeRobot policy object cannot exist without its module having been imported, so this
never imports LeRobot (``import sgac_vla`` stays cheap) and never mistakes a look-alike class for LeRobot's.

**Observation contract** (:class:`LeRobotGuidanceHandle`): the policy's public entry points
(``select_action``, ``predict_action_chunk``) record the observation of every outside call; a composed
executor instead calls :meth:`~LeRobotGuidanceHandle.observe` once per control step and queries inside
:meth:`~LeRobotGuidanceHandle.querying`, so steps at which the executor does not query still advance the past.
The first call after apply / reset has no past and runs unguided. ``reset(rows=...)`` forgets the past of some
rows only (a batch of episodes that restarts one row): while some rows have a past and others not, an SG call
runs guided and each row without one gets, bit for bit, its row of the unguided call on the same inputs and
noise (computed first, with the random state restored, so the guided call draws the same numbers).
Non-finite observations are refused before they are recorded: a NaN would otherwise become the *next* call's
past and poison its guided prediction.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypedDict

import torch
from torch import Tensor

from sgac_vla.diffusion.branches import check_weak_model, reject_layers, resolve_branch
from sgac_vla.diffusion.recording import CallRecorder
from sgac_vla.guidance import NegativeBranch, check_negative, check_schedule, schedule_factor
from sgac_vla.handle import GuidanceHandle, GuidanceTrace
from sgac_vla.history import ObservationHistory, rows_mask
from sgac_vla.patching import PatchSet

__all__ = [
    "LeRobotClass",
    "LEROBOT_POLICIES",
    "adapter_of_type",
    "lerobot_class",
    "policy_types",
    "LeRobotGuidanceOptions",
    "read_options",
    "LeRobotGuidanceHandle",
]


@dataclass(frozen=True)
class LeRobotClass:
    """A LeRobot policy class guidance supports.

    Attributes:
        module: the LeRobot module defining it.
        name: the class name.
        adapter: the ``apply_self_guidance`` method that guides it (``"velocity"`` or ``"epsilon"``).
        type: its config's ``type`` (LeRobot's registry name, as in a checkpoint's ``config.json``).
        rtc: LeRobot's real-time chunking runs on it (``predict_action_chunk(inference_delay=...)``).
    """

    module: str
    name: str
    adapter: str
    type: str
    rtc: bool = False

    def resolve(self) -> type | None:
        """The class, if its module is imported (else no instance of it can exist)."""
        module = sys.modules.get(self.module)
        return None if module is None else getattr(module, self.name, None)


LEROBOT_POLICIES: tuple[LeRobotClass, ...] = (
    LeRobotClass("lerobot.policies.pi05.modeling_pi05", "PI05Policy", "velocity", "pi05", rtc=True),
    LeRobotClass("lerobot.policies.pi0.modeling_pi0", "PI0Policy", "velocity", "pi0", rtc=True),
    LeRobotClass("lerobot.policies.smolvla.modeling_smolvla", "SmolVLAPolicy", "velocity", "smolvla", rtc=True),
    LeRobotClass("lerobot.policies.diffusion.modeling_diffusion", "DiffusionPolicy", "epsilon", "diffusion"),
)
"""The one table of LeRobot policy families, for the library and the harness (:func:`policy_types`)."""


def policy_types(adapter: str | None = None, rtc: bool | None = None) -> tuple[str, ...]:
    """Config ``type`` names of :data:`LEROBOT_POLICIES` (of ``adapter``'s and / or ``rtc``'s, if given): e.g.
    ``policy_types("velocity")`` = the flow-matching families ``("pi05", "pi0", "smolvla")``."""
    return tuple(
        e.type for e in LEROBOT_POLICIES if (adapter is None or e.adapter == adapter) and (rtc is None or e.rtc == rtc)
    )


def adapter_of_type(policy_type: str | None) -> str | None:
    """The guidance adapter (``"velocity"`` / ``"epsilon"``) of a LeRobot config ``type``, or ``None``."""
    return next((e.adapter for e in LEROBOT_POLICIES if e.type == policy_type), None)


def lerobot_class(policy: Any, adapter: str | None = None) -> LeRobotClass | None:
    """The entry of :data:`LEROBOT_POLICIES` that ``policy`` is an instance of (of ``adapter``'s, if given)."""
    for entry in LEROBOT_POLICIES:
        if adapter is not None and entry.adapter != adapter:
            continue
        cls = entry.resolve()
        if cls is not None and isinstance(policy, cls):
            return entry
    return None


def supported_names(adapter: str | None = None) -> str:
    """``"PI05Policy, PI0Policy, ..."`` for error messages."""
    return ", ".join(e.name for e in LEROBOT_POLICIES if adapter is None or e.adapter == adapter)


class LeRobotGuidanceOptions(TypedDict, total=False):
    """The options velocity and ε guidance take (``apply_self_guidance(policy, w, **options)``).

    Attributes:
        negative: ``"past"`` (SG), ``"noised"``, ``"timestep"``, ``"weak"``, another registered name, or a
            :class:`~sgac_vla.guidance.NegativeBranch`.
        delta_t: SG lag Δt in calls (default 1).
        mode: ``"batched"`` (default: one 2B pass) or, velocity SG only, ``"cached"`` (reuse the prefix KV cache
            of s_{t−Δt} computed Δt calls ago).
        scale: noise scale (``"noised"``, default 0.1) or timestep shift scale (``"timestep"``, default 2).
        seed: seed of the private noise generator (``"noised"``).
        alpha: exponent of the timestep shift (``"timestep"``, default 1).
        keys: observation keys to noise (``"noised"``; default: float entries except images and language).
        weak_model: the weaker policy of the same type and I/O (``"weak"``).
        schedule: how ``w`` varies over the sampler's denoising steps (:data:`sgac_vla.guidance.WEIGHT_SCHEDULES`;
            default ``"constant"``).
    """

    negative: str | NegativeBranch
    delta_t: int | None
    mode: str
    scale: float | None
    seed: int | None
    alpha: float | None
    keys: Sequence[str] | None
    weak_model: Any
    schedule: str


def read_options(
    model: Any, layers: Any, options: Mapping[str, Any], *, weak_fields: Sequence[str]
) -> tuple[NegativeBranch, str]:
    """The negative branch and mode of one ``apply_*_guidance`` call, checked against ``model``.

    Raises:
        TypeError: an option neither adapter takes.
        ValueError: ``layers`` given, a bad branch or parameter, or a weak model whose ``weak_fields`` differ.
    """
    known = LeRobotGuidanceOptions.__annotations__
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise TypeError(f"unexpected keyword argument(s) {unknown}; the options are {sorted(known)}")
    reject_layers(layers)
    branch = resolve_branch(
        options.get("negative", "past"),
        delta_t=options.get("delta_t"),
        scale=options.get("scale"),
        seed=options.get("seed"),
        alpha=options.get("alpha"),
        keys=options.get("keys"),
        weak_model=options.get("weak_model"),
    )
    check_weak_model(model, branch, weak_fields)
    check_schedule(options.get("schedule", "constant"))
    return branch, options.get("mode", "batched")


def _check_finite(batch: Mapping[str, Any]) -> None:
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.is_floating_point() and not bool(value.isfinite().all()):
            raise ValueError(
                f"observation {key!r} has NaN or inf values; refusing it before it is recorded as the past of "
                "the next call"
            )


class LeRobotGuidanceHandle(GuidanceHandle):
    """Base of the velocity and ε handles (see the module docstring).

    Args:
        policy: the guided LeRobot policy.
        patches: where the adapter records its changes.
        w: guidance weight.
        negative: the negative branch (any of the three kinds).
        history: the observation history (``n_obs_steps`` of the policy, ``delta_t`` = the branch's lag).
        schedule: how ``w`` varies over the denoising steps (:data:`sgac_vla.guidance.WEIGHT_SCHEDULES`).

    Attributes:
        negative: the negative branch.
        recorder: the observations recorded since the last reset.
    """

    supported_kinds: tuple[str, ...] = ("observation", "timestep", "model")

    def __init__(
        self, policy: Any, patches: PatchSet, w: float, *, negative: NegativeBranch, history: ObservationHistory,
        schedule: str = "constant",
    ) -> None:
        super().__init__(policy, patches, w)
        self.negative = check_negative(negative)
        if self.negative.kind not in self.supported_kinds:
            raise ValueError(
                f"{self.method} guidance applies negatives of kind {self.supported_kinds}; negative "
                f"{self.negative.name!r} has kind {self.negative.kind!r}"
            )
        self.recorder = CallRecorder(history)
        self._plain_rows: Tensor | None = None  # (B,) rows of the current SG call that have no past
        self.schedule = check_schedule(schedule)

    def weight_at(self, progress: float) -> float:
        """The weight of a denoising step at ``progress`` p = k / K of the sampler (``w`` times the schedule's
        factor; exactly ``w`` for ``"constant"``)."""
        return self.w if self.schedule == "constant" else self.w * schedule_factor(self.schedule, progress)

    # ------------------------------------------------------------------ episode state
    @property
    def history(self) -> ObservationHistory:
        """The recorded observations of the current episode (frames ``(B, ...)``)."""
        return self.recorder.history

    def reset(self, rows: Sequence[int] | Tensor | None = None) -> None:
        """Start a new episode for all rows (``None``: the next call is unguided; clears the trace), or only for
        ``rows`` (indices or a ``(B,)`` bool mask): their next call uses its own present as its past, so those
        rows get exactly the unguided output while the other rows keep their past (and the negative its state).

        Raises:
            ValueError: ``rows`` fractional, out of range, or a mask of another shape than the recorded batch.
        """
        if rows is None:
            super().reset()
            return
        batch = self.history.batch
        mask = rows_mask(rows, batch)  # nothing recorded (batch None): no row has a past, the rows are still checked
        if batch is not None:
            self.history.reset(mask)

    def _reset(self) -> None:
        self.recorder.reset()
        self.negative.reset()

    def observe(self, batch: Mapping[str, Any]) -> None:
        """Record the observation of one control step (a composed executor calls this every step).

        Raises:
            ValueError: non-finite values, or keys / shapes that differ from the recorded past.
        """
        _check_finite(batch)
        self.recorder.record(batch)

    @contextmanager
    def querying(self) -> Iterator[None]:
        """Calls inside belong to the observation recorded last by :meth:`observe` (not recorded again)."""
        with self.recorder.inside():
            yield

    # ------------------------------------------------------------------ one call
    def _past_path(self, call: int) -> str:
        """The path of an SG call that has a past (velocity may reuse a cached prefix)."""
        return "batched"

    def open_call(self, rows: int) -> GuidanceTrace:
        """Decide how the current call runs and record it: ``path`` is ``"unguided"``, ``"batched"`` /
        ``"cached"`` (SG) or the negative's name; dispatch on the branch's ``kind`` for the rest."""
        call = self.recorder.calls
        reason = None
        self._plain_rows = None
        past = self.history.rows_with_past() if self.negative.uses_past else None
        if self.w == 0:
            path, reason = "unguided", "w=0"
        elif past is not None and not (self.recorder.inside_call and bool(past.any())):
            path, reason = "unguided", "no past yet"
        elif past is not None:
            path = self._past_path(call)
            if not bool(past.all()):
                self._plain_rows = ~past
                reason = f"rows {self._plain_rows.nonzero().flatten().tolist()} have no past yet: unguided"
        else:
            path = self.negative.name
        return self.record(
            GuidanceTrace(call=call, rows=rows, w=self.w, path=path, guided=path != "unguided", reason=reason)
        )

    def unguided_rows(self, unguided: Callable[[], Tensor]) -> Tensor | None:
        """The unguided output ``(B, ...)`` for the rows of this call without a past (``None`` if every row has
        one), run with the random state restored afterwards (the guided call then draws the same numbers)."""
        if self._plain_rows is None:
            return None
        device = next(self.model.parameters()).device
        cuda = [] if device.type != "cuda" else [torch.cuda.current_device() if device.index is None else device.index]
        with torch.random.fork_rng(devices=cuda):
            return unguided()

    def merge_rows(self, plain: Tensor | None, guided: Tensor) -> Tensor:
        """``guided`` with the rows without a past taken from ``plain`` (bit for bit); a call of k copies per
        recorded row (BID's samples, sample-major as :func:`~sgac_vla.diffusion.observation_batches.tile_rows`)
        repeats the rows' mask block-wise."""
        if plain is None or self._plain_rows is None:
            return guided
        mask = self._plain_rows.repeat(guided.shape[0] // self._plain_rows.numel())
        mask = mask.to(guided.device).view(-1, *([1] * (guided.dim() - 1)))
        return torch.where(mask, plain.to(guided), guided)

    # ------------------------------------------------------------------ installation
    def install_recording(self, entries: Mapping[str, Callable[..., Any]]) -> None:
        """Replace the policy's public entry points by recording versions of ``entries`` (name → function)
        and chain ``reset`` so that ``policy.reset()`` also starts a new guidance episode."""
        policy = self.model
        for name, entry in entries.items():
            self.patches.setattr(policy, name, self.recorder.wrap(entry, check=_check_finite))
        original_reset = policy.reset

        def reset() -> None:
            original_reset()
            if self.active:
                self.reset()

        self.patches.setattr(policy, "reset", reset)
