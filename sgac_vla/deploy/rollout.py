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

1. wraps the loaded policy in :class:`~sgac_vla.denoising.sgac_policy.SGACPolicy` (guidance in place +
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
from typing import Any

import lerobot.scripts.lerobot_rollout  # noqa: F401  (registers its robot / teleop / camera types)
from lerobot.configs import parser
from lerobot.rollout import RolloutConfig, RTCInferenceConfig, build_rollout_context, create_strategy
from lerobot.rollout.context import RolloutContext
from lerobot.rollout.inference import create_inference_engine
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.process import ProcessSignalHandler
from lerobot.utils.utils import init_logging

from sgac_vla.composition import ExecutorConfig, SettingError, SGACConfig
from sgac_vla.denoising.sgac_policy import SGACPolicy
from sgac_vla.deploy.flags import FLAG_NAMES, GuidanceFlags, flag_error
from sgac_vla.deploy.guidance_trace import guidance_summary
from sgac_vla.deploy.safety import BOUNDS_SOURCES, ActionBounds, ActionClamp, action_stats_from_postprocessor
from sgac_vla.deploy.steps import ActionClampStep, ControlTickStep, with_steps
from sgac_vla.deploy.timing import ControlTimer, TimingReport, time_policy_calls
from sgac_vla.executors import EXECUTORS, PAPER_AC, executor_defaults
from sgac_vla.patching import PatchSet

__all__ = ["SGACDeployConfig", "SGACRolloutConfig", "Deployment", "install_sgac", "run_rollout", "main"]

logger = logging.getLogger(__name__)

CLAMP_CHOICES: tuple[str, ...] = (*BOUNDS_SOURCES, "none")


_EXECUTOR_FLAGS: tuple[str, ...] = ("tau", "metric", "period", "h", "lam")
AC_RULES: tuple[str, ...] = ("default", "paper")
"""``--sgac.ac_rule``: AC's shipped default (a query every 2nd step, every chunk blended with λ = 0.5) or the
paper's rule (a query every step, keep while cos ≥ 0.97 and append, else replace)."""


@dataclass
class SGACDeployConfig(GuidanceFlags):
    """The ``--sgac.*`` flags: the guidance flags of :class:`~sgac_vla.deploy.flags.GuidanceFlags`, plus:

    Attributes:
        executor: ``"ac"`` (default), ``"cl"``, ``"ol"``, ``"ema"`` (sync engine); ``"rtc"`` or ``"ac"``
            with RTC.
        ac_rule: ``"default"`` (AC's shipped rule, :data:`~sgac_vla.execution.rules.DEFAULT_AC`) or ``"paper"``
            (:data:`~sgac_vla.execution.rules.PAPER_AC`); the flags below override it.
        tau: AC threshold (cosine similarity); ``None``: the rule's (−1 shipped, 0.97 paper).
        metric: AC similarity ``"cos"``, ``"l1"`` or ``"l2"``.
        period: control steps between AC's queries; ``None``: the rule's (2 shipped, 1 paper).
        h: actions per chunk for ``executor="ol"``.
        lam: EMA weight for ``executor="ema"``.
        clamp: bounds of the action clamp: ``"minmax"`` (dataset range, default), ``"quantile"`` (1st–99th
            percentile), ``"mean_std"`` (mean ± ``clamp_num_std``·std) or ``"none"``.
        clamp_margin: widen the clamp by this fraction of each dimension's range.
        clamp_num_std: standard deviations for ``clamp="mean_std"``.
        report_path: write the timing / clamp / guidance report there as JSON at the end.
    """

    executor: str = "ac"
    ac_rule: str = "default"
    tau: float | None = None
    metric: str = executor_defaults("ac")["metric"]
    period: int | None = None
    h: int | None = None
    lam: float = executor_defaults("ema")["lam"]
    clamp: str = "minmax"
    clamp_margin: float = 0.0
    clamp_num_std: float = 3.0
    report_path: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.clamp not in CLAMP_CHOICES:
            raise ValueError(f"--sgac.clamp must be one of {CLAMP_CHOICES}, got {self.clamp!r}")
        if self.executor not in (*EXECUTORS, "rtc"):
            raise ValueError(
                f"--sgac.executor must be one of {sorted(EXECUTORS)} or 'rtc', got {self.executor!r}"
            )
        if self.ac_rule not in AC_RULES:
            raise ValueError(f"--sgac.ac_rule must be one of {AC_RULES}, got {self.ac_rule!r}")
        if self.executor == "bid":
            raise ValueError("--sgac.executor=bid samples N chunks per step and is not offered on hardware")
        self.sgac_config()

    def sgac_config(self) -> SGACConfig:
        """Guidance + executor as one :class:`~sgac_vla.composition.SGACConfig` (``"rtc"`` maps to AC,
        which RTC never steps: its own queue executes the chunks)."""
        name = "ac" if self.executor == "rtc" else self.executor
        takes = executor_defaults(name)
        params = dict(PAPER_AC) if name == "ac" and self.ac_rule == "paper" else {}
        params.update({k: getattr(self, k) for k in _EXECUTOR_FLAGS if k in takes and getattr(self, k) is not None})
        try:
            return SGACConfig(guidance=self.guidance_config(), executor=ExecutorConfig(name, params))
        except SettingError as err:
            raise flag_error(err) from None
        except ValueError as err:  # a value the rule refuses: name the flags that set it
            given = ", ".join(f"{FLAG_NAMES[k]}={v}" for k, v in params.items() if k in FLAG_NAMES)
            raise ValueError(f"--sgac.executor={name} ({given or 'its defaults'}): {err}") from None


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


def _clamp_for(ctx: RolloutContext, options: SGACDeployConfig) -> ActionClamp:
    if options.clamp == "none":
        return ActionClamp(bounds=None)
    stats = action_stats_from_postprocessor(ctx.policy.postprocessor)
    names = ctx.data.dataset_features["action"]["names"]
    bounds = ActionBounds.from_stats(
        stats, names, source=options.clamp, margin=options.clamp_margin, num_std=options.clamp_num_std
    )
    return ActionClamp(bounds=bounds)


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
    clamp = _clamp_for(ctx, options)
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
            hw_features=ctx.data.hw_features,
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
