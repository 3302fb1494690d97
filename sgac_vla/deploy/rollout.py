"""``sgac-rollout``: LeRobot 0.6.1's ``lerobot-rollout`` with self-guidance, adaptive chunking and a clamp.

Every LeRobot flag works unchanged (``--robot.*``, ``--policy.path``, ``--inference.type=sync|rtc``,
``--strategy.*``, ``--fps``, ``--duration``...); the ``--sgac.*`` flags (:class:`SGACDeployConfig`) add::

    --sgac.w=1.0  --sgac.method=auto|velocity|epsilon|activation  --sgac.layers=[-1]  --sgac.mode=cached
    --sgac.negative=past  --sgac.delta_t=1  --sgac.executor=ac  --sgac.ac_rule=default|paper  --sgac.tau=...
    --sgac.period=...  --sgac.metric=cos  --sgac.h=...
    --sgac.clamp=minmax|quantile|mean_std|none  --sgac.clamp_margin=0.0  --sgac.report_path=report.json

The guidance and executor flags are read into one :class:`~sgac_vla.composition.SGACConfig`
(:meth:`SGACDeployConfig.sgac_config`), the configuration the harness and the policy server use too.

How it runs: LeRobot builds the rollout context as usual (policy from ``--policy.path``, its processors, the
robot, the inference engine). :func:`install_sgac` then

1. wraps the loaded policy in :class:`~sgac_vla.diffusion.sgac_policy.SGACPolicy` (guidance in place +
   executor) and rebuilds the inference engine around it. Sync engine: ``select_action`` runs the executor
   (AC by default) on guided chunks every control step. RTC engine: RTC's own action queue executes the
   chunks (it *is* the executor there), each chunk guided; ``--sgac.executor`` must stay ``ac`` (its
   default) or be ``rtc``.
2. prepends an :class:`~sgac_vla.deploy.steps.ActionClampStep` to the robot-action pipeline, bounded by the
   action statistics of the checkpoint's postprocessor; ``max_relative_target`` still applies inside
   ``send_action``;
3. times every policy call and every action sent (:class:`~sgac_vla.deploy.timing.ControlTimer`).

Episode resets (``engine.reset()`` between episodes, at setup and after warm-up) call ``SGACPolicy.reset()``,
which clears the self-guidance history and the executor's plan: the first chunk of an episode is unguided.
:func:`run_rollout` removes the guidance when the run ends (normally or not), so the loaded policy object is
left exactly as LeRobot built it.

Why an entry point and not a LeRobot policy plugin: LeRobot discovers plugins as installed distributions named
``lerobot_policy_*`` whose config class registers a new ``--policy.type``; ``--policy.path`` then reads that
type from the checkpoint's ``config.json``. A plugin would need its own distribution and a re-saved wrapper
checkpoint per inner checkpoint, and ``make_pre_post_processors`` would not find the inner policy's
processors under the new type. Wrapping the policy *after* LeRobot loaded it keeps every checkpoint,
processor and flag as it is.

This module deliberately does not use ``from __future__ import annotations``: LeRobot's ``parser.wrap`` hands
the *annotation object* of ``_cli``'s first parameter to ``draccus.parse``, which needs the dataclass itself,
not its name as a string.
"""

import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from threading import Event
from typing import Any, ClassVar

import lerobot.scripts.lerobot_rollout  # noqa: F401  (registers its robot / teleop / camera types)
from lerobot.configs import parser
from lerobot.inference import RTCInferenceConfig, create_inference_engine
from lerobot.rollout import RolloutConfig, build_rollout_context, create_strategy
from lerobot.rollout.context import RolloutContext
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.process import ProcessSignalHandler
from lerobot.utils.utils import init_logging

from sgac_vla.deploy.flags import DeployFlags
from sgac_vla.deploy.guidance_trace import guidance_summary
from sgac_vla.deploy.safety import ActionClamp, clamp_from_postprocessor
from sgac_vla.deploy.steps import ActionClampStep, ControlTickStep, with_steps
from sgac_vla.deploy.timing import ControlTimer, TimingReport, time_policy_calls
from sgac_vla.diffusion.sgac_policy import SGACPolicy
from sgac_vla.patching import PatchSet

__all__ = ["SGACDeployConfig", "SGACRolloutConfig", "Deployment", "install_sgac", "run_rollout", "main"]

logger = logging.getLogger(__name__)



@dataclass
class SGACDeployConfig(DeployFlags):
    """The ``--sgac.*`` flags (:class:`~sgac_vla.deploy.flags.DeployFlags`: guidance, executor, clamp, report);
    ``--sgac.executor`` also takes ``"rtc"`` with LeRobot's RTC engine, whose own queue then executes the guided
    chunks."""

    extra_executors: ClassVar[tuple[str, ...]] = ("rtc",)


@dataclass
class SGACRolloutConfig(RolloutConfig):
    """``lerobot-rollout``'s configuration plus the ``--sgac.*`` flags."""

    sgac: SGACDeployConfig = field(default_factory=SGACDeployConfig)


class Deployment:
    """What :func:`install_sgac` changed in a rollout context, and what it measured.

    Attributes:
        policy: the :class:`SGACPolicy` the inference engine now drives.
        inner: the checkpoint's policy (guided in place).
        clamp: the action clamp (its counters and events).
        timer: control ticks and policy latencies.
        engine: ``"sync"`` or ``"rtc"``.
    """

    def __init__(
        self,
        policy: SGACPolicy,
        inner: Any,
        clamp: ActionClamp,
        timer: ControlTimer,
        patches: PatchSet,
        engine: str,
    ) -> None:
        self.policy = policy
        self.inner = inner
        self.clamp = clamp
        self.timer = timer
        self.patches = patches
        self.engine = engine

    def timing(self) -> TimingReport:
        return self.timer.report()

    def report(self) -> dict[str, Any]:
        """Timing, clamp counts and the guidance / executor setup, JSON-serialisable."""
        timing = self.timing().as_dict()
        executor = self.policy.executor.describe() if self.engine == "sync" else {"executor": "rtc"}
        return {
            "engine": self.engine,
            "guidance": guidance_summary(self.policy.guidance),
            **{"executor": executor},
            "clamp": self.clamp.summary(),
            "timing": {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in timing.items()},
        }

    def remove(self) -> None:
        """Undo the timing patches and the guidance; the inner policy is as LeRobot loaded it."""
        self.patches.restore()
        self.policy.remove()


def install_sgac(ctx: RolloutContext, options: SGACDeployConfig) -> Deployment:
    """Make a built LeRobot rollout context self-guided, clamped and timed (see the module docstring).

    Raises:
        ValueError: an executor other than ``ac`` / ``rtc`` with the RTC engine, or missing action
            statistics for the clamp (use ``--sgac.clamp=none`` to run without it).
        TypeError: the checkpoint's policy is not one SGACPolicy supports.
    """
    cfg = ctx.runtime.cfg
    rtc = isinstance(cfg.inference, RTCInferenceConfig)
    if rtc and options.executor not in ("ac", "rtc"):
        raise ValueError(
            f"--sgac.executor={options.executor} needs --inference.type=sync: with RTC the engine's action "
            "queue executes the chunks (use --sgac.executor=rtc)"
        )
    clamp = clamp_from_postprocessor(
        ctx.policy.postprocessor,
        ctx.data.dataset_features["action"]["names"],
        source=options.clamp,
        margin=options.clamp_margin,
        num_std=options.clamp_num_std,
    )
    timer = ControlTimer(cfg.fps)
    inner = ctx.policy.policy
    policy = SGACPolicy(inner, options.sgac_config())
    patches = PatchSet("sgac-rollout")
    patches.on_restore("guidance", policy.remove)  # a failed install leaves the loaded policy unguided
    with patches.installing():
        time_policy_calls(policy, timer, patches)
        ctx.processors.robot_action_processor = with_steps(
            ctx.processors.robot_action_processor,
            before=[ActionClampStep(clamp)],
            after=[ControlTickStep(timer)],
        )
        ctx.policy.policy = policy
        ctx.policy.inference = create_inference_engine(
            cfg.inference,
            policy=policy,
            preprocessor=ctx.policy.preprocessor,
            postprocessor=ctx.policy.postprocessor,
            robot_wrapper=ctx.hardware.robot_wrapper,
            dataset_features=ctx.data.dataset_features,
            ordered_action_keys=ctx.data.ordered_action_keys,
            task=cfg.dataset.single_task if cfg.dataset else cfg.task,
            fps=cfg.fps,
            device=cfg.device,
            use_torch_compile=cfg.use_torch_compile,
            compile_warmup_inferences=cfg.compile_warmup_inferences,
            shutdown_event=ctx.runtime.shutdown_event,
        )
    logger.info("sgac-rollout: %s", policy.describe())
    return Deployment(policy, inner, clamp, timer, patches, engine="rtc" if rtc else "sync")


def run_rollout(cfg: SGACRolloutConfig, shutdown_event: Event | None = None) -> dict[str, Any]:
    """Build the LeRobot rollout, install SGAC, run the strategy to its end, remove SGAC again; returns
    :meth:`Deployment.report`.

    ``shutdown_event`` (default: a signal handler's, so Ctrl-C stops the loop) ends the run early when set.
    """
    if shutdown_event is None:
        shutdown_event = ProcessSignalHandler(use_threads=True, display_pid=False).shutdown_event
    ctx = build_rollout_context(cfg, shutdown_event)
    deployment = install_sgac(ctx, cfg.sgac)
    strategy = create_strategy(cfg.strategy)
    try:
        try:
            strategy.setup(ctx)
            strategy.run(ctx)
        except KeyboardInterrupt:
            logger.info("Interrupted by user")
        finally:
            strategy.teardown(ctx)
        report = deployment.report()
    finally:
        deployment.remove()  # the guidance patches live on the loaded policy object: never leave them there
    logger.info(
        "sgac-rollout: %s | clamped %d/%d actions",
        deployment.timing().line(),
        deployment.clamp.actions_clamped,
        deployment.clamp.actions_seen,
    )
    if cfg.sgac.report_path:
        Path(cfg.sgac.report_path).write_text(json.dumps(report, indent=2))
    return report


@parser.wrap()
def _cli(cfg: SGACRolloutConfig) -> dict[str, Any]:
    init_logging()
    logger.info("sgac options: %s", asdict(cfg.sgac))
    return run_rollout(cfg)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Console entry point (``sgac-rollout`` / ``python -m sgac_vla.deploy.rollout``).

    ``argv`` replaces ``sys.argv[1:]`` while parsing (LeRobot's parser reads ``--policy.path`` from
    ``sys.argv``).
    """
    register_third_party_plugins()
    if argv is None:
        return _cli()
    saved = sys.argv
    sys.argv = [saved[0] if saved else "sgac-rollout", *argv]
    try:
        return _cli()
    finally:
        sys.argv = saved


if __name__ == "__main__":
    main()
