"""``ol``: open loop, and ``cl``: closed loop (:class:`~sgac_vla.executors.OpenLoop`,
:func:`~sgac_vla.executors.ClosedLoop`).

OL queries every ``h`` steps and executes the chunk's first ``h`` actions (``h: null``: the checkpoint's
``n_action_steps``, :data:`OL_DEFAULT_H` = H/2 = 8 when the policy does not say); CL queries every step and executes
the first action. ``prefetch`` (real time only) asks for the next chunk while ``k`` actions are still planned, so it
arrives as they run out (LeRobot's async client's early request); without ``--realtime`` it changes nothing and is
refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from eval_libero.methods.base import Method, method, param

if TYPE_CHECKING:
    from sgac_vla.execution.rules import Rule
    from sgac_vla.executors import ActionStats

__all__ = ["OL_DEFAULT_H", "ClosedLoopMethod", "OpenLoopMethod", "Prefetch"]

OL_DEFAULT_H = 8
"""OL's ``h`` when the config leaves it ``null`` and the policy has no ``n_action_steps`` (H/2 for H = 16)."""


@dataclass(frozen=True)
class Prefetch(Method):
    """A method that executes several actions per chunk (OL, BID), with its real-time request schedule."""

    prefetch: bool = param(False, legacy=False)

    def validate(self) -> None:
        if not isinstance(self.prefetch, bool):
            raise ValueError(f"methods.{self.name}.prefetch must be true or false, got {self.prefetch!r}")
        super().validate()

    def check_schedule(self, realtime: bool, where: str) -> None:
        if self.prefetch and not realtime:
            raise ValueError(
                f"{where}: methods.{self.name}.prefetch = true only changes when a real-time call starts; it needs "
                "--realtime (env.realtime.enabled)"
            )
        super().check_schedule(realtime, where)

    def rule(self, action_stats: ActionStats | None = None) -> Rule:
        config = self.config(action_stats=action_stats)
        return config.executor.rule(**({"prefetch": True} if self.prefetch else {}))


def resolve_h(values: dict[str, Any], n_action_steps: int | None) -> dict[str, Any]:
    """``h: null`` → the policy's ``n_action_steps`` (:data:`OL_DEFAULT_H` when it has none)."""
    if values["h"] is None:
        values["h"] = OL_DEFAULT_H if n_action_steps is None else int(n_action_steps)
    return values


@method("ol", executor="ol", order=1)
class OpenLoopMethod(Prefetch):
    """``ol``: execute ``h`` actions of each chunk, then query."""

    h: int | None = param(None)

    @classmethod
    def resolve(cls, values: dict[str, Any], n_action_steps: int | None) -> dict[str, Any]:
        return resolve_h(values, n_action_steps)


@method("cl", executor="cl", order=2)
class ClosedLoopMethod(Method):
    """``cl``: query every step, execute the first action."""
