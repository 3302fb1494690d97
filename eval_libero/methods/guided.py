"""``sg``: self-guidance, ``sg+ac``: self-guidance with adaptive chunking, and ``ag``: AutoGuidance
(:class:`sgac_vla.GuidanceConfig`).

``sg`` guides the model against its own prediction from the observation ``delta_t`` steps back (``negative: past``;
``keys``: only these observation entries from the past, ``null``: all) with weight ``w`` (``w_schedule``: ``w`` over
the denoising steps, :data:`sgac_vla.guidance.WEIGHT_SCHEDULES`) and runs its chunks with ``executor`` (``cl``).
``kind`` picks the guidance: ``auto`` (velocity guidance for π0 / π0.5 / SmolVLA, ε guidance for a DiffusionPolicy)
or ``activation`` (OpenVLA-OFT-style steering of the transformer blocks ``layers``, e.g. ``[-2, -1]``);
``velocity`` / ``epsilon`` force an adapter. ``sg+ac`` is ``sg`` run by AC (every AC parameter,
:mod:`eval_libero.methods.adaptive`). ``ag`` guides against a weaker checkpoint (``weak_checkpoint``; ``null``: the
one the policy ships) instead of the past.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from eval_libero.methods.adaptive import AdaptiveOptions
from eval_libero.methods.base import Method, method, param
from eval_libero.methods.ensembles import WeakCheckpoint
from sgac_vla.guidance import DEFAULT_W, PastObservation, check_schedule, check_weight

if TYPE_CHECKING:
    from sgac_vla.executors import ActionStats

__all__ = ["GUIDED_EXECUTORS", "AutoGuidanceMethod", "SelfGuidanceMethod", "SelfGuidedACMethod", "SelfGuidance"]

GUIDED_EXECUTORS: tuple[str, ...] = ("ac", "cl", "ema", "ol")
"""Executors ``sg`` / ``ag`` may name (BID samples N chunks per step: it is its own method)."""


def _check_weight_schedule(spec: Method, schedule: str, kind: str) -> None:
    try:
        check_schedule(schedule)
    except ValueError as err:
        raise ValueError(f"methods.{spec.name}.w_schedule: {err}") from None
    if schedule != "constant" and kind == "activation":
        raise ValueError(f"methods.{spec.name}.w_schedule {schedule!r} varies w over denoising steps; "
                         "activation steering (kind: activation) steers one forward pass and has none")


def _check_executor(spec: Method, executor: str) -> None:
    if executor not in GUIDED_EXECUTORS:
        raise ValueError(
            f"method {spec.name!r}: executor must be one of {sorted(GUIDED_EXECUTORS)}, got {executor!r}"
        )


@dataclass(frozen=True)
class SelfGuidance(Method):
    """Self-guidance's parameters (``sg``, ``sg+ac``)."""

    guided = True

    w: float = param(DEFAULT_W)
    delta_t: int = param(1)
    negative: str = param("past")
    kind: str = param("auto", legacy="auto", label_only=True)
    layers: tuple[int, ...] | None = param(None, legacy=None, label_only=True)
    keys: tuple[str, ...] | None = param(None, legacy=None)
    w_schedule: str = param("constant", legacy="constant")

    def validate(self) -> None:
        check_weight(self.w)
        _check_weight_schedule(self, self.w_schedule, self.kind)
        if self.keys is not None:
            try:
                PastObservation(delta_t=int(self.delta_t or 1), keys=self.keys)
            except (TypeError, ValueError) as err:
                raise ValueError(f"methods.{self.name}.keys: {err}") from None
        super().validate()

    def guidance_flat(self, weak_model: Any = None) -> dict[str, Any]:
        options: dict[str, Any] = {}
        if self.keys is not None:
            options["keys"] = tuple(self.keys)
        if self.w_schedule != "constant":
            options["schedule"] = self.w_schedule
        flat: dict[str, Any] = {"w": self.w, "negative": self.negative, "delta_t": self.delta_t, "kind": self.kind,
                                "layers": None if self.layers is None else list(self.layers)}
        return {**flat, "options": options} if options else flat


@method("sg", executor="cl", order=5)
class SelfGuidanceMethod(SelfGuidance):
    """``sg``: self-guidance run by ``executor``."""

    executor: str = param("cl")

    @property
    def executor_name(self) -> str:
        return self.executor

    def validate(self) -> None:
        _check_executor(self, self.executor)
        super().validate()

    def executor_flat(self, action_stats: ActionStats | None) -> dict[str, Any]:
        return {}  # the executor runs at its defaults


@method("sg+ac", executor="ac", order=7)
class SelfGuidedACMethod(SelfGuidance, AdaptiveOptions):
    """``sg+ac``: self-guidance run by adaptive chunking."""

    def check(self, source: Any) -> None:
        if self.probe is not None:
            raise ValueError("methods.sg+ac.probe: the probe stops an unguided sampler early; the guided sampler "
                             "(sg+ac) has no early stop yet")
        super().check(source)


@method("ag", executor="cl", order=8)
class AutoGuidanceMethod(WeakCheckpoint):
    """``ag``: guidance against a weaker checkpoint, run by ``executor``."""
    guided = True
    uses_weak_model = True

    w: float = param(DEFAULT_W)
    executor: str = param("cl")
    w_schedule: str = param("constant", legacy="constant")

    @property
    def executor_name(self) -> str:
        return self.executor

    def validate(self) -> None:
        check_weight(self.w)
        _check_executor(self, self.executor)
        _check_weight_schedule(self, self.w_schedule, "auto")
        super().validate()

    def executor_flat(self, action_stats: ActionStats | None) -> dict[str, Any]:
        return {}

    def guidance_flat(self, weak_model: Any = None) -> dict[str, Any]:
        options: dict[str, Any] = {"weak_model": weak_model} if weak_model is not None else {}
        if self.w_schedule != "constant":
            options["schedule"] = self.w_schedule
        flat: dict[str, Any] = {"w": self.w, "negative": "weak"}
        return {**flat, "options": options} if options else flat

    def weak_path(self, shipped: str | None) -> str | None:
        path = super().weak_path(shipped)
        if path is None:
            raise ValueError("method 'ag' needs methods.ag.weak_checkpoint (a weaker LeRobot checkpoint directory)")
        return path
