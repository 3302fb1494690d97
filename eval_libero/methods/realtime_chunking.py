"""``rtc``: LeRobot's real-time chunking (π0 / π0.5 / SmolVLA checkpoints), run by
:class:`~sgac_vla.execution.rules.RTCRule`.

The next call starts after ``h`` actions while the chunk keeps running; its first ``k`` actions are inpainted onto
the ones still planned (``execution_horizon``, ``max_guidance_weight``, ``schedule``: LeRobot's ``RTCConfig``,
at its defaults: horizon 10, weight cap 10, linear prefix weights). Under ``--realtime`` ``k`` is the run's delay,
otherwise 0.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from eval_libero.methods.base import Method, method, param
from eval_libero.methods.open_loop import resolve_h
from sgac_vla.execution import RTCRule

if TYPE_CHECKING:
    from eval_libero.policies import PolicySource
    from sgac_vla.execution.rules import Rule
    from sgac_vla.executors import ActionStats

__all__ = ["RTC_SCHEDULES", "RealTimeChunkingMethod"]

RTC_SCHEDULES: tuple[str, ...] = ("zeros", "ones", "linear", "exp")
"""LeRobot RTC's prefix attention schedules (``schedule``: how the inpainted prefix's weights fall off)."""


@method("rtc", executor="ol", order=9)
class RealTimeChunkingMethod(Method):
    """``rtc``: OL's chunks (``h``) by real-time chunking."""
    rtc = True

    h: int | None = param(None)
    execution_horizon: int = param(10)
    max_guidance_weight: float = param(10.0)
    schedule: str = param("linear")

    @classmethod
    def resolve(cls, values: dict[str, Any], n_action_steps: int | None) -> dict[str, Any]:
        return resolve_h(values, n_action_steps)

    def validate(self) -> None:
        horizon, weight, schedule = self.execution_horizon, self.max_guidance_weight, self.schedule
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"methods.rtc.execution_horizon must be an int >= 1, got {horizon!r}")
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0 < weight < float("inf"):
            raise ValueError(f"methods.rtc.max_guidance_weight must be a finite number > 0, got {weight!r}")
        if schedule not in RTC_SCHEDULES:
            raise ValueError(f"methods.rtc.schedule must be one of {', '.join(RTC_SCHEDULES)}, got {schedule!r}")
        super().validate()

    def rule(self, action_stats: ActionStats | None = None) -> Rule:
        return RTCRule(h=int(self.h))  # type: ignore[arg-type]  # resolved by build

    def rtc_options(self) -> dict[str, Any]:
        return {
            "execution_horizon": int(self.execution_horizon),
            "max_guidance_weight": float(self.max_guidance_weight),
            "prefix_attention_schedule": str(self.schedule).upper(),
        }

    def check(self, source: PolicySource) -> None:
        if not source.supports_rtc:
            raise ValueError(
                f"method 'rtc' (real-time chunking) needs a LeRobot pi0 / pi05 / smolvla checkpoint; policy "
                f"{source.describe()['policy']!r} has no RTC"
            )
        super().check(source)
