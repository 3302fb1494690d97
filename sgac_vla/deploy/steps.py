"""LeRobot robot-action pipeline steps: the clamp and the control-tick probe.

Both run in LeRobot's ``robot_action_processor`` (``RobotProcessorPipeline[(action, observation), action]``),
which every rollout strategy applies to each action right before ``robot.send_action``, for the sync and the
RTC
engine alike. The clamp goes first, the tick last, so the tick marks an action that is about to be sent.
"""

from __future__ import annotations

from typing import Any

from lerobot.processor import RobotActionProcessorStep, RobotProcessorPipeline

from sgac_vla.deploy.safety import ActionClamp
from sgac_vla.deploy.timing import ControlTimer

__all__ = ["ActionClampStep", "ControlTickStep", "with_steps"]


class ActionClampStep(RobotActionProcessorStep):
    """Applies an :class:`~sgac_vla.deploy.safety.ActionClamp` to each ``{name: value}`` robot action."""

    def __init__(self, clamp: ActionClamp) -> None:
        self.clamp = clamp

    def action(self, action: dict[str, Any]) -> dict[str, Any]:
        return self.clamp.clamp_dict(action)

    def transform_features(self, features: dict[Any, Any]) -> dict[Any, Any]:
        return features


class ControlTickStep(RobotActionProcessorStep):
    """Records a :meth:`~sgac_vla.deploy.timing.ControlTimer.tick` per action and passes it on unchanged."""

    def __init__(self, timer: ControlTimer) -> None:
        self.timer = timer

    def action(self, action: dict[str, Any]) -> dict[str, Any]:
        self.timer.tick()
        return action

    def transform_features(self, features: dict[Any, Any]) -> dict[Any, Any]:
        return features


def with_steps(
    pipeline: RobotProcessorPipeline, before: list[Any], after: list[Any]
) -> RobotProcessorPipeline:
    """A copy of a robot pipeline with ``before`` steps prepended and ``after`` steps appended."""
    return RobotProcessorPipeline(
        steps=[*before, *pipeline.steps, *after],
        name=pipeline.name,
        to_transition=pipeline.to_transition,
        to_output=pipeline.to_output,
    )
