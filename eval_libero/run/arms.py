"""Running a method (:mod:`eval_libero.methods`) on a policy: its driver, its composition and its checks.

:func:`arm_driver` gives the :class:`~sgac_vla.execution.ChunkDriver` the episode loop runs for one environment
(:mod:`eval_libero.run.loop`): the method's rule (:meth:`~eval_libero.methods.Method.rule`; AC compares in the
policy's statistics under ``stats: checkpoint``) with the run's latency and idle action. :func:`check_methods`
refuses, before any episode, what a policy cannot run: a guided method without a model to guide, a method without
the weak checkpoint it needs, and each method's own requirements (:meth:`~eval_libero.methods.Method.check`).
:func:`build_method` composes a method over one bound policy outside the loop (to inspect its executor). Nothing
here branches on a method's name: what a method needs is read off its class.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from eval_libero.methods import Method
from eval_libero.policies import EpisodePolicy, PolicySource
from eval_libero.run.realtime import RealtimeSettings, idle_rule
from sgac_vla import Composition, SGACConfig
from sgac_vla.execution import ChunkDriver

if TYPE_CHECKING:
    from torch import Tensor

__all__ = ["arm_driver", "build_method", "check_methods", "load_weak_model", "method_config"]


def check_methods(specs: Sequence[Method], source: PolicySource) -> None:
    """Refuse, before any episode starts, guided methods for a policy that has no model to guide, a method
    without the weak checkpoint it needs (given or shipped with the policy), and whatever a method's own
    :meth:`~eval_libero.methods.Method.check` refuses (RTC without real-time chunking, AC's ``stats: checkpoint``
    without action statistics, ...)."""
    for spec in specs:
        spec.check(source)
    guided = [s.name for s in specs if s.guided]
    if guided and not source.guidable:
        raise ValueError(
            f"methods {guided} need a generative model to guide, but policy {source.describe()['policy']!r} has "
            "none (the scripted expert is a controller); use a LeRobot checkpoint or a plugin with a model"
        )
    for spec in specs:
        try:
            spec.weak_path(source.weak_checkpoint())
        except ValueError as exc:
            policy = source.describe()["policy"]
            raise ValueError(f"{exc}; policy {policy!r} ships none in a 'weak' sub-folder") from None


def load_weak_model(path: str) -> Any:
    """The LeRobot policy of the weak checkpoint directory ``path`` (BID's forward contrast, AutoGuidance)."""
    from eval_libero.policies import LeRobotSource

    policy, _, _ = LeRobotSource(path).load()
    return policy


def _action_stats(spec: Method, policy: EpisodePolicy) -> Any:
    if not spec.needs_action_stats:
        return None
    stats = policy.action_stats
    if stats is None:
        raise ValueError(f"methods.{spec.name}.stats: checkpoint needs the policy's action normalisation "
                         f"statistics; {type(policy).__name__} has none")
    return stats


def method_config(spec: Method, policy: EpisodePolicy, weak_model: Any = None) -> SGACConfig:
    """:meth:`~eval_libero.methods.Method.config` for ``spec`` on ``policy``: under ``stats: checkpoint`` AC
    compares in the policy's :attr:`~eval_libero.policies.EpisodePolicy.action_stats`.

    Raises:
        ValueError: ``stats: checkpoint`` and the policy has no action statistics.
    """
    return spec.config(weak_model=weak_model, action_stats=_action_stats(spec, policy))


def arm_driver(
    spec: Method,
    policy: EpisodePolicy,
    realtime: RealtimeSettings | None = None,
    period_ms: float | None = None,
    first_hold: Callable[[], Tensor] | None = None,
) -> ChunkDriver:
    """The driver that runs ``spec``'s chunks for one environment bound to ``policy``.

    Its rule is the method's (:meth:`~eval_libero.methods.Method.rule`). Calls take ``realtime``'s latency for the
    method (a :class:`~eval_libero.run.realtime.RealtimeSettings`, or ``None``: no time; a method run by real-time
    chunking always gets settings, with no delay in the paused world), and a row with an empty plan runs
    ``realtime``'s idle action; ``period_ms``: the benchmark's control period (``None``: LIBERO's 50 ms);
    ``first_hold``: the benchmark's hold action before a row's first action.
    """
    rule = spec.rule(_action_stats(spec, policy))
    if spec.rtc and realtime is None:
        realtime = RealtimeSettings()
    if realtime is None:
        return ChunkDriver(rule)
    latency = realtime.latency(spec.name) if period_ms is None else realtime.latency(spec.name, period_ms)
    return ChunkDriver(rule, latency=latency, idle=idle_rule(realtime.idle, first_hold))


def build_method(spec: Method, policy: EpisodePolicy) -> Composition:
    """The composition of ``spec`` over one bound ``policy`` (guidance installed on ``policy.model`` when guided;
    :meth:`~sgac_vla.Composition.remove` undoes it) — to inspect a method's executor outside the episode loop."""
    if spec.guided and policy.model is None:
        raise ValueError(f"method {spec.name!r} needs a model to guide; this policy has none")
    if spec.rtc:
        raise ValueError(f"method {spec.name!r} runs in the episode loop only (its calls take RTC's arguments)")
    weak_path = spec.weak_path(policy.weak_checkpoint)  # raises for a method that needs one
    weak_model = load_weak_model(weak_path) if spec.uses_weak_model and weak_path is not None else None
    weak = None
    if spec.samples_weak_model and weak_path is not None:
        bid_weak = load_weak_model(weak_path)
        num_samples = int(spec.values()["num_samples"])
        weak = lambda obs: policy.sample_with(bid_weak, obs, num_samples)  # noqa: E731
    config = method_config(spec, policy, weak_model=weak_model)
    return config.compose(policy, model=policy.model, weak=weak)
