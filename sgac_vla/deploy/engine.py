"""``lerobot-rollout --inference.type=sgac``: self-guidance and the library's executors as a LeRobot inference engine.

LeRobot 0.7 picks a rollout's inference engine with ``--inference.type`` (``sync`` | ``rtc`` | ``remote``; a draccus
``ChoiceRegistry``, :class:`lerobot.inference.InferenceEngineConfig`). This module registers one more, ``sgac``
(:class:`SGACInferenceConfig`), so an SO-100/101 user runs SG + AC with LeRobot's own command and no wrapper::

    lerobot-rollout --robot.type=so101_follower --robot.port=/dev/ttyACM0 --policy.path=<checkpoint> \\
        --inference.type=sgac --inference.w=1 --inference.executor=ac --strategy.type=base --duration=30

Every field of the engine is a typed flag under ``--inference.`` (``lerobot-rollout --help`` lists them): the
guidance (``w``, ``method``, ``layers``, ``mode``, ``negative``, ``delta_t``), the executor (``executor`` =
``ac`` | ``cl`` | ``ol`` | ``ema``, ``ac_rule`` = ``default`` | ``paper``, ``tau``, ``period``, ``metric``, ``h``,
``lam``), the clamp (``clamp``, ``clamp_margin``, ``clamp_num_std``) and ``report_path``. A bad value is refused
while the command line is parsed, before the policy loads or the robot connects, with the flag named.

How it runs. LeRobot builds the rollout as for ``sync`` (the checkpoint, its processors, the robot); the engine,
:class:`SGACInferenceEngine`, is LeRobot's :class:`~lerobot.inference.SyncInferenceEngine` around an
:class:`~sgac_vla.diffusion.sgac_policy.SGACPolicy`: every control tick runs LeRobot's preprocessing, then the
executor's ``select_action`` (the shipped AC by default: a guided chunk every 2nd step, blended into the plan), then
LeRobot's postprocessing. Per action handed to the robot, in this order:

1. a non-finite action (NaN or inf) is refused: nothing is sent that tick (LeRobot's control loop sends nothing
   when the engine returns none), the refusal is counted and logged with the dimensions named;
2. the action is clamped to the checkpoint's action statistics (``--inference.clamp``), counted per dimension;
3. the control tick and each policy call's latency are timed (:class:`~sgac_vla.deploy.timing.ControlTimer`).

``reset()`` (LeRobot calls it between episodes) clears the guidance history and the executor's plans: an episode's
first chunk is unguided. ``stop()`` writes the report (``report_path``: timing, clamp counts, refusals, guidance
and executor) and removes the guidance, so the loaded policy object is left as LeRobot built it.

Why a patched factory. LeRobot's ``create_inference_engine`` is a closed ``isinstance`` chain (it raises for a type
it does not know), so :func:`register` wraps the name the rollout context calls: an :class:`SGACInferenceConfig`
builds this engine, every other config goes to LeRobot's factory unchanged. :func:`register` is idempotent and runs
when LeRobot imports the plugin distribution ``lerobot_strategy_sgac`` (``plugins/``; LeRobot discovers
``lerobot_strategy_*`` distributions in ``lerobot-rollout``: it has no prefix for engines).

No ``from __future__ import annotations``: draccus reads the config's annotations as objects.
"""

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from lerobot.inference import InferenceEngineConfig, SyncInferenceEngine

from sgac_vla.deploy.flags import DeployFlags
from sgac_vla.deploy.guidance_trace import guidance_summary
from sgac_vla.deploy.safety import NonFiniteAction, check_finite, clamp_from_postprocessor
from sgac_vla.deploy.timing import ControlTimer, time_policy_calls
from sgac_vla.diffusion.sgac_policy import SGACPolicy
from sgac_vla.patching import PatchSet

__all__ = [
    "ENGINE_TYPE",
    "LEROBOT_EQUIVALENT",
    "SGACInferenceConfig",
    "SGACInferenceEngine",
    "check_executor_fits",
    "chunk_spec",
    "register",
]

logger = logging.getLogger(__name__)

ENGINE_TYPE = "sgac"
"""The engine's ``--inference.type``."""


LEROBOT_EQUIVALENT: dict[str, str] = {
    "ol": "ExecutionMode.CHUNK with execution_steps = h (LeRobot's n_action_steps playback slice)",
    "cl": "ExecutionMode.CHUNK with execution_steps = 1",
    "ema": "none (LeRobot's chunk runner refuses temporal ensembling)",
    "ac": "none (the plan is kept, blended or replaced by the rule at every query)",
}
"""Where a library executor overlaps LeRobot 0.7's chunk vocabulary (:class:`lerobot.policies.ChunkPolicySpec`: a
policy predicts ``prediction_steps`` actions per call, LeRobot plays ``execution_steps`` of them)."""


def chunk_spec(policy: Any) -> Any | None:
    """The policy's :class:`~lerobot.policies.ChunkPolicySpec`, or ``None`` when it declares none (a policy with
    observation history, e.g. DiffusionPolicy's ``n_obs_steps = 2``, has no direct-chunk contract in LeRobot 0.7;
    the library feeds it its history itself)."""
    declare = getattr(policy, "chunk_inference_spec", None)
    if not callable(declare):
        return None
    try:
        return declare()
    except ValueError:
        return None


def check_executor_fits(executor: Any, spec: Any | None, prefix: str = "--inference.") -> None:
    """Refuse an executor a policy's :class:`~lerobot.policies.ChunkPolicySpec` forbids, naming the flag.

    The library's chunk horizon H is the spec's ``prediction_steps`` (``predict_action_chunk`` returns
    ``[B, prediction_steps, A]``), so every horizon check of the rule (OL's ``h ≤ H``, AC's window...) runs against
    it before the robot connects.

    Raises:
        ValueError: the rule does not fit chunks of ``prediction_steps`` actions.
    """
    if spec is None:
        return
    try:
        executor.check_horizon(int(spec.prediction_steps))
    except ValueError as err:
        raise ValueError(
            f"{prefix}executor={executor.name} does not fit this policy's chunks (ChunkPolicySpec prediction_steps="
            f"{spec.prediction_steps}, execution_steps={spec.execution_steps}): {err}"
        ) from None


@InferenceEngineConfig.register_subclass(ENGINE_TYPE)
@dataclass
class SGACInferenceConfig(InferenceEngineConfig, DeployFlags):
    """``--inference.type=sgac``: the guidance, executor and clamp flags of
    :class:`~sgac_vla.deploy.flags.DeployFlags` under ``--inference.`` (see the module docstring)."""

    flag_prefix: ClassVar[str] = "--inference."

    def __post_init__(self) -> None:
        InferenceEngineConfig.__post_init__(self)
        DeployFlags.__post_init__(self)


class SGACInferenceEngine(SyncInferenceEngine):
    """LeRobot's synchronous engine driving a self-guided policy through the library's executor.

    Args:
        config: the engine's flags.
        policy: the checkpoint's policy as LeRobot loaded it (π0, π0.5, SmolVLA or DiffusionPolicy); guided in
            place until :meth:`stop`.
        preprocessor: the checkpoint's preprocessor (raw observation → the policy's batch).
        postprocessor: the checkpoint's postprocessor (the policy's action → the robot's units).
        dataset_features: LeRobot's rollout features (``["action"]["names"]``: the action dimensions, in order).
        ordered_action_keys: the robot's action keys in dispatch order.
        task: the language instruction.
        device: the policy's device.
        robot_type: the robot's type name.
        fps: the control rate (Hz) the timer reports against.

    Attributes:
        sgac: the :class:`~sgac_vla.diffusion.sgac_policy.SGACPolicy` LeRobot's engine calls.
        clamp: the action clamp (counters, events).
        timer: control ticks and policy-call latencies.
        refused: actions refused as non-finite (none of them was sent).
        spec: the policy's LeRobot ``ChunkPolicySpec`` (``None``: it declares none), checked against the executor.
    """

    def __init__(
        self,
        config: SGACInferenceConfig,
        *,
        policy: Any,
        preprocessor: Any,
        postprocessor: Any,
        dataset_features: dict,
        ordered_action_keys: list[str],
        task: str,
        device: str | None,
        robot_type: str,
        fps: float,
    ) -> None:
        self.spec = chunk_spec(policy)
        check_executor_fits(config.executor_config(), self.spec, config.flag_prefix)
        names = list(dataset_features["action"]["names"])
        self.clamp = clamp_from_postprocessor(
            postprocessor, names, source=config.clamp, margin=config.clamp_margin, num_std=config.clamp_num_std
        )
        self.config = config
        self.names = names
        self.timer = ControlTimer(fps)
        self.refused = 0
        self.sgac = SGACPolicy(policy, config.sgac_config())
        self._patches = PatchSet("sgac inference engine")
        self._patches.on_restore("guidance", self.sgac.remove)  # a failed install leaves the policy unguided
        with self._patches.installing():
            time_policy_calls(self.sgac, self.timer, self._patches)
        self._stopped = False
        super().__init__(
            policy=self.sgac,  # type: ignore[arg-type]  (the LeRobot policy surface the engine calls)
            preprocessor=preprocessor,
            postprocessor=postprocessor,
            dataset_features=dataset_features,
            ordered_action_keys=ordered_action_keys,
            task=task,
            device=device,
            robot_type=robot_type,
        )
        logger.info("sgac inference engine: %s", self.sgac.describe())

    def get_action(self, obs_frame: dict | None) -> Any:
        """LeRobot's synchronous step through the executor; ``None`` (nothing sent) for a refused action."""
        result = super().get_action(obs_frame)
        if not isinstance(result, torch.Tensor):
            return result
        try:
            check_finite(result, self.names)
            action = self.clamp.clamp_tensor(result)
        except NonFiniteAction as err:
            self.refused += 1
            sent = len(self.timer.ticks)
            logger.error("sgac inference engine: %s (%d actions sent; %d refused so far)", err, sent, self.refused)
            return None
        self.timer.tick()
        return action

    def report(self) -> dict[str, Any]:
        """Timing, clamp counts, refusals and the guidance / executor setup, JSON-serialisable."""
        timing = self.timer.report().as_dict()
        return {
            "engine": ENGINE_TYPE,
            "guidance": guidance_summary(self.sgac.guidance) if self.sgac.run.guidance is not None else None,
            "executor": self.sgac.executor.describe(),
            "queries": self.sgac.executor.num_queries,
            "lerobot_equivalent": LEROBOT_EQUIVALENT.get(self.sgac.executor.rule.name),
            "chunk_spec": None
            if self.spec is None
            else {
                "prediction_steps": int(self.spec.prediction_steps),
                "execution_steps": int(self.spec.execution_steps),
                "modes": [str(m) for m in self.spec.modes],
            },
            "clamp": self.clamp.summary(),
            "refused_non_finite": self.refused,
            "timing": {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in timing.items()},
        }

    def stop(self) -> None:
        """Write the report (``report_path``) and remove the guidance; idempotent."""
        super().stop()
        if self._stopped:
            return
        self._stopped = True
        try:
            report = self.report()
            logger.info("sgac inference engine: %s | clamped %d/%d actions | %d refused", self.timer.report().line(),
                        self.clamp.actions_clamped, self.clamp.actions_seen, self.refused)
            if self.config.report_path:
                path = Path(self.config.report_path)
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(report, indent=2))
        finally:
            self._patches.restore()


def _factory(previous: Any) -> Any:
    def create_inference_engine(config: Any, **kwargs: Any) -> Any:
        if not isinstance(config, SGACInferenceConfig):
            return previous(config, **kwargs)
        return SGACInferenceEngine(
            config,
            policy=kwargs["policy"],
            preprocessor=kwargs["preprocessor"],
            postprocessor=kwargs["postprocessor"],
            dataset_features=kwargs["dataset_features"],
            ordered_action_keys=kwargs["ordered_action_keys"],
            task=kwargs["task"],
            device=kwargs.get("device"),
            robot_type=kwargs["robot_wrapper"].robot_type,
            fps=kwargs["fps"],
        )

    create_inference_engine.__wrapped__ = previous  # type: ignore[attr-defined]
    create_inference_engine.sgac = True  # type: ignore[attr-defined]
    return create_inference_engine


def register() -> None:
    """Make LeRobot's engine factory build :class:`SGACInferenceEngine` for ``--inference.type=sgac`` (idempotent;
    the config class registered itself when this module was imported)."""
    import lerobot.inference as inference
    import lerobot.inference.factory as factory
    import lerobot.rollout.context as context

    for module in (factory, inference, context):
        current = module.create_inference_engine
        if not getattr(current, "sgac", False):
            module.create_inference_engine = _factory(current)
