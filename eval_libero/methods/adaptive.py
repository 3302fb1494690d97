"""``ac``: adaptive chunking (:class:`~sgac_vla.executors.AdaptiveChunking`,
:class:`~sgac_vla.execution.rules.AdaptiveChunkingRule`).

At each query AC compares the plan's next action with the new chunk's first (``metric``, over ``window`` actions,
``gripper`` apart, ``center``-ed) and keeps the plan while they agree (≥ ``tau``, ``confirm`` disagreements in a row
to replace it), appending the new chunk's last action (``append``), or blends the two (``blend`` λ) or keeps ``keep``
actions; a query every ``period`` steps. ``probe`` (a LeRobot DiffusionPolicy's sampler only, ``ac`` only, latency 0)
stops the sampler after ``probe`` denoising steps when its clean-sample prediction agrees with the plan.

Every parameter's default is the shipped rule's (:data:`sgac_vla.execution.rules.DEFAULT_AC`: τ = −1, λ = 0.5, a
query every 2nd step); the paper's AC (τ = 0.97, every step, append) is :data:`PAPER_AC_PARAMS`
(``configs/paper_ac.yaml``). The legacy values (what a record without the parameter ran) are the paper's rule's:
``blend: null``, ``period: 1``, the rest at their defaults.

``stats`` picks the comparison space: ``raw`` (default) the actions in env units, ``checkpoint`` the checkpoint's
normalised action space (its postprocessor's statistics, :attr:`~eval_libero.policies.EpisodePolicy.action_stats`);
``chunk: null`` (default) compares against the whole predicted future, an int its first ``chunk`` actions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from eval_libero.methods.base import Method, method, param
from sgac_vla.execution import PAPER_AC
from sgac_vla.executors import executor_defaults

if TYPE_CHECKING:
    from eval_libero.policies import PolicySource
    from sgac_vla.executors import ActionStats

__all__ = ["AC_STATS", "PAPER_AC_PARAMS", "AdaptiveChunkingMethod", "AdaptiveOptions"]

_AC = executor_defaults("ac")
AC_STATS: tuple[str, ...] = ("raw", "checkpoint")
"""AC's comparison spaces (``stats``): the env's raw actions, or the checkpoint's normalised action space."""
PAPER_AC_PARAMS: dict[str, Any] = dict(PAPER_AC)
"""The paper's AC as ``ac`` / ``sg+ac`` parameters (τ = 0.97, ``blend: null``, ``period: 1``)."""


@dataclass(frozen=True)
class AdaptiveOptions(Method):
    """AC's parameters (``ac``, and ``sg+ac`` with guidance)."""

    tau: float = param(_AC["tau"])
    metric: str = param(_AC["metric"])
    stats: str = param("raw", legacy="raw")
    chunk: int | None = param(_AC["chunk"], legacy=None)
    window: int = param(_AC["window"], legacy=1)
    gripper: Any = param(_AC["gripper"], legacy=None)
    keep: int | None = param(_AC["keep"], legacy=None)
    confirm: int = param(_AC["confirm"], legacy=1)
    center: bool = param(_AC["center"], legacy=True)
    probe: int | None = param(_AC["probe"], legacy=None)
    append: bool = param(_AC["append"], legacy=True)
    blend: float | None = param(_AC["blend"], legacy=None)
    period: int = param(_AC["period"], legacy=1)

    def validate(self) -> None:
        if self.stats not in AC_STATS:
            raise ValueError(f"methods.{self.name}.stats must be one of {', '.join(AC_STATS)}, got {self.stats!r}")
        chunk = self.chunk
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
            raise ValueError(f"methods.{self.name}.chunk must be an int >= 1 or null, got {chunk!r}")
        super().validate()

    @property
    def needs_action_stats(self) -> bool:
        return self.stats == "checkpoint"

    def executor_flat(self, action_stats: ActionStats | None) -> dict[str, Any]:
        flat = super().executor_flat(action_stats)
        flat["stats"] = action_stats if self.stats == "checkpoint" else None
        return flat

    def check(self, source: PolicySource) -> None:
        if self.stats == "checkpoint" and source.action_stats() is None:
            raise ValueError(
                f"methods.{self.name}.stats: checkpoint needs the action normalisation statistics of a LeRobot "
                f"checkpoint (its postprocessor's); policy {source.describe()['policy']!r} has none"
            )
        super().check(source)

    def check_schedule(self, realtime: bool, where: str) -> None:
        if self.probe is not None and realtime:
            raise ValueError(
                f"{where}: methods.{self.name}.probe compares a partial sample with the plan at the step it was "
                "asked; it needs latency 0 (no --realtime)"
            )
        super().check_schedule(realtime, where)


@method("ac", executor="ac", order=6)
class AdaptiveChunkingMethod(AdaptiveOptions):
    """``ac``: keep, blend or replace the plan at every query by the first-action similarity."""

    def check(self, source: PolicySource) -> None:
        if self.probe is not None and not source.has_ddim_sampler:
            raise ValueError(f"methods.ac.probe needs a LeRobot DiffusionPolicy checkpoint (its DDIM sampler stops "
                             f"early); policy {source.describe()['policy']!r} has none")
        super().check(source)
