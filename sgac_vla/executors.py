"""Chunk executors: a chunk policy, an execution rule and a driver, stepped once per control step.

A *chunk policy* is any callable ``policy(obs) -> Tensor`` returning action chunks of shape ``(B, H, D)``
(``B`` environments, horizon ``H`` actions, ``D`` action dims), or ``(B, N, H, D)`` — ``N`` sampled chunks per
row — for the sampling baseline :class:`BidirectionalDecoding`. An executor turns it into a step policy:

    executor.reset()
    action = executor.step(obs)        # (B, D), once per control step

Each executor is a thin convenience over :mod:`sgac_vla.execution`: its rule
(:mod:`sgac_vla.execution.rules`, which never calls a policy) says when a row wants a chunk and how a chunk merges
into the row's plan, and a :class:`~sgac_vla.execution.driver.ChunkDriver` holds the per-row plans;
:meth:`ChunkExecutor.step` is :func:`~sgac_vla.execution.driver.drive_step`: ask the policy for the rows that want a
chunk, deliver, act. Every executor keeps per-row state (``reset(rows=...)`` restarts some rows) and a per-step
:attr:`ChunkExecutor.trace` of :class:`StepTrace` records.

=============================  =================================================================================
:class:`OpenLoop` ``(h)``        query every ``h`` steps, execute the first ``h`` actions (``h = H/2``: the paper's
                                 OL; ``h = 1``: closed loop, :class:`ClosedLoop`)
:class:`TemporalEnsemble`        query every step, execute the EMA Â_t = λ·Â_{t−1} + (1−λ)·A_t of overlapping plans
:class:`AdaptiveChunking`        keep the queue while sim(queue[0], new[0]) ≥ τ, else replace it by the new chunk;
                                 default: a query every 2nd step, every chunk kept and blended (λ = 0.5, τ = −1);
                                 :meth:`AdaptiveChunking.paper`: every step, τ = 0.97, appending new[H−1]
:class:`BidirectionalDecoding`   BID: pick among ``N`` samples by backward coherence and forward contrast
:class:`RealtimeExecutor`        any of them with calls that take time (stale actions dropped; RTC)
=============================  =================================================================================
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Sequence
from typing import Any

from torch import Tensor

from sgac_vla.execution import rules
from sgac_vla.execution.driver import ChunkDriver, IdleRule, StepTrace, drive_step
from sgac_vla.execution.latency import Latency
from sgac_vla.execution.rules import (
    DEFAULT_AC,
    DEFAULT_TAU,
    METRICS,
    PAPER_AC,
    PAPER_TAU,
    ACRule,
    ActionStats,
    Rule,
)

__all__ = [
    "ChunkPolicy",
    "StepTrace",
    "ChunkExecutor",
    "OpenLoop",
    "ClosedLoop",
    "TemporalEnsemble",
    "ACRule",
    "AdaptiveChunking",
    "BidirectionalDecoding",
    "RealtimeExecutor",
    "DEFAULT_AC",
    "DEFAULT_TAU",
    "METRICS",
    "PAPER_AC",
    "PAPER_TAU",
    "ActionStats",
    "EXECUTORS",
    "executor_defaults",
    "make_executor",
    "nullable_parameters",
    "make_rule",
]

ChunkPolicy = Callable[..., Tensor]
"""A chunk policy: ``obs -> (B, H, D)`` actions (``(B, N, H, D)`` samples for a sampled rule such as BID)."""


def _rule_parameter(name: str, doc: str) -> property:
    """A read-only executor attribute that is its rule's parameter ``name`` (the rule holds every parameter)."""
    return property(lambda self: getattr(self.rule, name), doc=doc)


class ChunkExecutor:
    """A chunk policy run by a rule's driver (see the module docstring).

    Args:
        policy: the chunk policy (``obs -> (B, H, D)``; ``(B, N, H, D)`` for a sampled rule).
        rule: the execution rule.
        horizon: expected H; ``None`` takes it from the first chunk. A chunk of another length is an error.
        weak: BID's weak sampling policy ``obs -> (B, M, H, D)`` (forward contrast), or ``None``.
        latency: how long each call takes (default: no time, the synchronous executor).
        idle: the action of a row whose plan is empty while its call is in flight (see
            :data:`~sgac_vla.execution.driver.IdleRule`).
        measure: the wall time (ms) of the call just made, when it was computed elsewhere.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        rule: Rule,
        horizon: int | None = None,
        weak: ChunkPolicy | None = None,
        latency: Latency | None = None,
        idle: IdleRule | None = None,
        measure: Callable[[], float] | None = None,
    ) -> None:
        if hasattr(policy, "select_action") and hasattr(policy, "predict_action_chunk"):
            raise TypeError(
                f"{type(policy).__name__} is a LeRobot policy, not a chunk policy (obs -> (B, H, D)); wrap it instead: "
                "sgac_vla.diffusion.SGACPolicy(policy, w=..., executor=...).select_action(obs) runs this executor "
                "on it with LeRobot's own observation handling"
            )
        if not callable(policy):
            raise TypeError(f"policy must be callable (obs -> chunk), got {type(policy).__name__}")
        if weak is not None and not callable(weak):
            raise TypeError(f"weak must be a chunk policy (callable), got {type(weak).__name__}")
        self.policy = policy
        self.weak = weak
        self.measure = measure
        self.driver = ChunkDriver(rule, latency=latency, idle=idle, horizon=horizon)

    @classmethod
    def from_rule(cls, policy: ChunkPolicy, rule: Rule, **runtime: Any) -> ChunkExecutor:
        """An executor of this class over an already built ``rule`` (``runtime``: as :class:`ChunkExecutor`)."""
        executor = cls.__new__(cls)
        ChunkExecutor.__init__(executor, policy, rule, **runtime)
        return executor

    @property
    def name(self) -> str:
        """The rule's name (``ol``, ``cl``, ``ema``, ``ac``, ``bid``, ``rtc``)."""
        return self.rule.name

    @property
    def rule(self) -> Rule:
        """The execution rule."""
        return self.driver.rule

    @property
    def latency(self) -> Latency:
        """The latency model of the calls."""
        return self.driver.latency

    def reset(self, rows: Sequence[int] | Tensor | None = None) -> None:
        """Forget plans of all rows (new episodes), or of ``rows`` only (indices or a ``(B,)`` bool mask)."""
        self.driver.reset(rows)

    def step(self, obs: Any) -> Tensor:
        """Advance one control step: returns the action to execute now, shape ``(B, D)``."""
        return drive_step(self.driver, self.policy, obs, weak=self.weak, measure=self.measure)

    @property
    def trace(self) -> list[StepTrace]:
        """Per control step: which rows merged a fresh chunk, replaced their plan, and AC's similarity."""
        return self.driver.trace

    @property
    def num_queries(self) -> int:
        """Policy calls since the last full reset."""
        return self.driver.num_queries

    @property
    def calls(self) -> list[Any]:
        """One :class:`~sgac_vla.execution.latency.CallRecord` per policy call."""
        return self.driver.calls

    @property
    def idle_steps(self) -> list[int]:
        """Per row, the control steps it ran the idle action since its reset."""
        return self.driver.idle_steps

    @property
    def horizon(self) -> int | None:
        """H, given or from the first chunk."""
        return self.driver.horizon

    @property
    def action_dim(self) -> int | None:
        """D, from the first chunk since the last full reset."""
        return self.driver.action_dim

    def plan(self, row: int = 0) -> Tensor | None:
        """The actions row ``row`` has planned from the current step on, ``(T, D)``."""
        return self.driver.plan(row)

    @property
    def queue(self) -> Tensor | None:
        """The actions still planned per row, ``(B, L, D)`` (``None`` before the first chunk).

        Raises:
            ValueError: rows hold plans of different lengths (read them with :meth:`plan`).
        """
        import torch

        batch = self.driver.batch_size
        if batch is None:
            return None
        plans = [self.driver.plan(r) for r in range(batch)]
        if any(p is None for p in plans) or len({p.shape[0] for p in plans}) != 1:  # type: ignore[union-attr]
            raise ValueError("rows hold plans of different lengths; read them with plan(row)")
        return torch.stack(plans, dim=0)  # type: ignore[arg-type]

    def describe(self) -> dict[str, Any]:
        """Name and parameters, for result logs."""
        out = self.driver.describe()
        return {**out, "weak": self.weak is not None} if self.rule.sampled else out


class OpenLoop(ChunkExecutor):
    """Open-loop chunking: query every ``h`` steps and execute the first ``h`` actions of each chunk.

    Args:
        policy: chunk policy, ``obs -> (B, H, D)``.
        h: actions executed per chunk, ``1 ≤ h ≤ H`` (``H/2`` is the paper's OL, ``1`` is closed loop).
        horizon: expected chunk length H (optional; checked against every chunk).
    """

    def __init__(self, policy: ChunkPolicy, h: int, horizon: int | None = None, **runtime: Any) -> None:
        super().__init__(policy, rules.OpenLoopRule(h=h), horizon, **runtime)

    h = _rule_parameter("h", "Actions executed per chunk.")


class ClosedLoop(ChunkExecutor):
    """Closed-loop control: replan every step and execute only the first action (``OpenLoop(h=1)``)."""

    h = 1

    def __init__(self, policy: ChunkPolicy, horizon: int | None = None, **runtime: Any) -> None:
        super().__init__(policy, rules.ClosedLoopRule(), horizon, **runtime)


class TemporalEnsemble(ChunkExecutor):
    """EMA temporal ensembling: query every step, blend the overlapping plans, execute the blend's head.

    With the previous (ensembled, shifted by one step) plan Â_{t−1} and the new chunk A_t:
    Â_t[:H−1] = λ·Â_{t−1}[1:] + (1 − λ)·A_t[:H−1],  Â_t[H−1] = A_t[H−1]; the action is Â_t[0].

    Args:
        policy: chunk policy, ``obs -> (B, H, D)``.
        lam: λ ∈ [0, 1], the weight of the old plan (0.5 in the paper; 0 = closed loop).
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        lam: float = rules.TemporalEnsembleRule.lam,
        horizon: int | None = None,
        **runtime: Any,
    ) -> None:
        super().__init__(policy, rules.TemporalEnsembleRule(lam=lam), horizon, **runtime)

    lam = _rule_parameter("lam", "λ, the weight of the old plan.")


class AdaptiveChunking(ChunkExecutor):
    """Adaptive chunking (AC): keep the plan while it still agrees with the new chunk, else replace it.

    Per row, at each query, with the queue head q = queue[0] (the action about to run) and the new chunk's head
    n = new[0]:

    * ``cos``: keep if cos(q, n) ≥ τ;  ``l1`` / ``l2``: keep if ‖q − n‖ ≤ τ (mean absolute / Euclidean);
    * keep → merge the new chunk into the queue (``blend=λ``: λ·queue + (1 − λ)·new on the overlap; ``None``: append
      new[H−1]), execute the queue's head;
    * otherwise → replace the queue with the new chunk and execute new[0].

    The rule is :class:`~sgac_vla.execution.rules.AdaptiveChunkingRule`: a comparison, a keep policy and a
    schedule (:class:`~sgac_vla.execution.rules.Comparison`, :class:`~sgac_vla.execution.rules.KeepPolicy`,
    :class:`~sgac_vla.execution.rules.Schedule`). The default is the shipped rule
    (:data:`~sgac_vla.execution.rules.DEFAULT_AC_RULE`, docs/adaptive_rules.md): a query every 2nd step
    (``period=2``, half closed loop's model calls), τ = −1 (every chunk kept), λ = 0.5. The paper's AC (a query
    every step, τ = 0.97, append) is :meth:`paper`.

    Args:
        policy: chunk policy, ``obs -> (B, H, D)`` (``(B, n, H, D)`` with ``confirm=n``; it takes ``probe=`` with a
            probe, as :class:`~sgac_vla.diffusion.source.LeRobotChunks` over a DiffusionPolicy does).
        rule: the rule (default: the shipped one); ``options`` are set over it.
        horizon: expected chunk length H of the policy (with ``chunk``: checked, and H becomes ``chunk``).
        options: the rule's options by name — ``tau``, ``metric``, ``stats``, ``center``, ``window``, ``gripper``
            (the comparison), ``append``, ``keep``, ``blend`` (the keep policy), ``period``, ``confirm``,
            ``probe`` (the schedule), ``chunk``, or the parts ``comparison`` / ``keeping`` / ``schedule`` (see
            :class:`~sgac_vla.execution.rules.AdaptiveChunkingRule`) — and the runtime arguments of
            :class:`ChunkExecutor` (``latency``, ``idle``, ``measure``).

    Every option is also an attribute of the executor (``executor.tau`` is ``executor.rule.tau``).
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        rule: rules.AdaptiveChunkingRule | None = None,
        horizon: int | None = None,
        **options: Any,
    ) -> None:
        if rule is not None and not isinstance(rule, rules.AdaptiveChunkingRule):
            raise TypeError(f"AdaptiveChunking's rule must be an AdaptiveChunkingRule (options such as tau are "
                            f"keywords), got {type(rule).__name__}")
        settings = {k: options.pop(k) for k in list(options) if k in _AC_SETTINGS}
        if rule is None:
            rule = rules.AdaptiveChunkingRule(**settings)
        elif settings:
            rule = dataclasses.replace(rule, **settings)
        if rule.chunk is not None and horizon is not None:
            rule.check_horizon(horizon)
            horizon = rule.chunk
        super().__init__(policy, rule, horizon, **options)

    @classmethod
    def paper(cls, policy: ChunkPolicy, horizon: int | None = None, **options: Any) -> AdaptiveChunking:
        """The paper's AC (:data:`~sgac_vla.execution.rules.PAPER_AC_RULE`: a query every step, keep while
        cos(queue[0], new[0]) ≥ 0.97 and append new[H−1], else replace), with ``options`` (any of the rule's, e.g.
        ``tau=0.99``, and runtime arguments) over it."""
        return cls(policy, rules.PAPER_AC_RULE, horizon, **options)

    def similarity(self, a: Tensor, b: Tensor) -> Tensor:
        """:meth:`ACRule.similarity` of the rule's comparison: ``(B, D)`` × ``(B, D)`` → ``(B,)``."""
        return self.rule.comparison.similarity(a, b)  # type: ignore[attr-defined]


_AC_SETTINGS: frozenset[str] = frozenset(rules.AdaptiveChunkingRule.option_defaults()) | {
    "comparison", "keeping", "schedule"}
"""What :class:`AdaptiveChunking` hands to its rule: the flat options and the parts."""
for _name in rules.AdaptiveChunkingRule.option_defaults():
    setattr(AdaptiveChunking, _name, _rule_parameter(_name, f"The rule's ``{_name}``."))
del _name


class BidirectionalDecoding(ChunkExecutor):
    """BID (Liu et al.): choose one of ``N`` sampled chunks, then execute it like :class:`OpenLoop` ``(h)``
    (the selection rule: :class:`~sgac_vla.execution.rules.BidirectionalRule`).

    Args:
        policy: sampling chunk policy, ``obs -> (B, N, H, D)``.
        h: actions executed per selection (``1 ≤ h ≤ H``); 8 for H = 16 in the paper.
        num_samples: N expected from ``policy`` (15 in the paper).
        num_modes: candidates kept after backward coherence: ``N // num_modes`` (3 in the paper).
        beta: decay β of the coherence weights (0.99).
        weak: optional weak sampling policy, ``obs -> (B, M, H, D)``.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        h: int = rules.BidirectionalRule.h,
        num_samples: int = rules.BidirectionalRule.num_samples,
        num_modes: int = rules.BidirectionalRule.num_modes,
        beta: float = rules.BidirectionalRule.beta,
        weak: ChunkPolicy | None = None,
        horizon: int | None = None,
        **runtime: Any,
    ) -> None:
        rule = rules.BidirectionalRule(h=h, num_samples=num_samples, num_modes=num_modes, beta=beta)
        super().__init__(policy, rule, horizon, weak=weak, **runtime)

    h = _rule_parameter("h", "Actions executed per selection.")
    num_samples = _rule_parameter("num_samples", "N, the samples per row of each call.")
    num_modes = _rule_parameter("num_modes", "Candidates kept after backward coherence: ``N // num_modes``.")
    beta = _rule_parameter("beta", "β, the decay of the coherence weights.")

    def select(self, candidates: Tensor, prior: Tensor | None, weak: Tensor | None = None) -> Tensor:
        """:meth:`~sgac_vla.execution.rules.BidirectionalRule.select`: indices ``(B,)`` of the chosen candidates."""
        return self.rule.select(candidates, prior, weak)  # type: ignore[attr-defined]


class RealtimeExecutor(ChunkExecutor):
    """``executor``'s policy and rule with calls that take time (:mod:`sgac_vla.execution.driver`).

    Args:
        executor: the executor whose chunk policy (and BID's weak policy) is called and whose rule merges chunks.
        latency: the latency model (a fixed 0 ms is exactly the executor's own schedule).
        idle: the action of a row whose plan is empty while a call is in flight (default: the last action again).
        rtc: real-time chunking on an :class:`OpenLoop` ``(h)`` executor (:class:`~sgac_vla.execution.rules.RTCRule`);
            its chunk policy must take the keyword arguments ``inference_delay`` and ``prev_chunk_left_over``.
        measure: the wall time (ms) of the call just made, when the chunk was computed elsewhere.
        prefetch: OL / BID (``h > 1``): ask when the plan holds at most the expected delay's worth of actions.

    Raises:
        TypeError: an executor without a latency rule, or ``rtc`` / ``prefetch`` on one they do not apply to.
    """

    def __init__(
        self,
        executor: ChunkExecutor,
        latency: Latency,
        idle: IdleRule | None = None,
        rtc: bool = False,
        measure: Callable[[], float] | None = None,
        prefetch: bool = False,
    ) -> None:
        if not isinstance(executor, ChunkExecutor):
            raise TypeError(f"RealtimeExecutor has no latency rule for {type(executor).__name__}")
        if not isinstance(latency, Latency):
            raise TypeError(f"latency must be a Latency, got {type(latency).__name__}")
        rule = executor.rule
        if rtc:
            if not isinstance(rule, rules.OpenLoopRule):
                raise TypeError(f"rtc=True runs an OpenLoop(h) executor's chunks, got {type(executor).__name__}")
            rule = rules.RTCRule(h=rule.h)
        if prefetch:
            if rtc or not isinstance(rule, (rules.OpenLoopRule, rules.BidirectionalRule)) or rule.h < 2:
                h = getattr(rule, "h", None)
                what = "rtc" if rtc else type(executor).__name__ + ("" if h is None else f"(h={h})")
                raise TypeError(
                    "prefetch=True asks early for an OpenLoop / BidirectionalDecoding executor with h > 1 (the "
                    f"others ask every step; rtc has its own schedule), got {what}"
                )
            rule = dataclasses.replace(rule, prefetch=True)
        super().__init__(
            executor.policy, rule, executor.horizon, weak=executor.weak, latency=latency, idle=idle, measure=measure
        )
        self.executor = executor


EXECUTORS: dict[str, type[ChunkExecutor]] = {
    "ol": OpenLoop,
    "cl": ClosedLoop,
    "ema": TemporalEnsemble,
    "ac": AdaptiveChunking,
    "bid": BidirectionalDecoding,
}
"""Executors by short name; the key is their rule's name (what ``describe()`` and traces report)."""


def executor_defaults(name: str) -> dict[str, Any]:
    """The parameters of executor ``name`` and their defaults (``inspect.Parameter.empty``: required).

    Read off the rule (:meth:`~sgac_vla.execution.rules.Rule.option_defaults`: its fields; AC's: its parts' fields
    at the shipped rule's values), so each default (e.g. ``tau``) is written only there. ``prefetch`` is a scheduling
    option of real-time runs, not an executor parameter.

    Raises:
        ValueError: unknown ``name``.
    """
    if name not in EXECUTORS:
        raise ValueError(f"unknown executor {name!r}; registered: {sorted(EXECUTORS)}")
    defaults = rules.RULES[name].option_defaults()
    return {k: inspect.Parameter.empty if v is dataclasses.MISSING else v for k, v in defaults.items()
            if k != "prefetch"}


def nullable_parameters(name: str) -> frozenset[str]:
    """The parameters of executor ``name`` that take ``None`` as a value (e.g. AC's ``blend=None``: no blend,
    while its default blends), read off the rule's field types.

    Raises:
        ValueError: unknown ``name``.
    """
    executor_defaults(name)
    return rules.RULES[name].nullable_options()


def make_rule(name: str, **params: Any) -> Rule:
    """The rule of executor ``name`` (``ol``, ``cl``, ``ema``, ``ac``, ``bid``, ``rtc``) with its parameters.

    Raises:
        ValueError: unknown ``name``, a parameter it does not take, a missing required one, or a bad value.
    """
    if name not in rules.RULES:
        raise ValueError(f"unknown executor {name!r}; registered: {sorted(rules.RULES)}")
    known = rules.RULES[name].option_defaults()
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ValueError(f"executor {name!r} has no parameter {unknown}; its parameters: {sorted(known)}")
    missing = sorted(k for k, default in known.items() if default is dataclasses.MISSING and k not in params)
    if missing:
        raise ValueError(f"executor {name!r} needs {missing}")
    return rules.RULES[name](**params)


_RUNTIME_PARAMS = ("horizon", "weak", "latency", "idle", "measure")


def make_executor(name: str, policy: ChunkPolicy, **params: Any) -> ChunkExecutor:
    """Build an executor by short name (``ol``, ``cl``, ``ema``, ``ac``, ``bid``) with its parameters; runtime
    arguments (``horizon``, BID's ``weak`` policy, ``latency``, ``idle``, ``measure``) go to the driver.

    Raises:
        ValueError: unknown ``name``, a parameter it does not take, a missing required one, or a bad value.
    """
    executor_defaults(name)  # an unknown name, before anything else
    runtime = {k: params.pop(k) for k in _RUNTIME_PARAMS if k in params}
    rule = make_rule(name, **params)
    chunk = getattr(rule, "chunk", None)
    if chunk is not None and runtime.get("horizon") is not None:
        rule.check_horizon(runtime["horizon"])
        runtime["horizon"] = chunk
    return EXECUTORS[name].from_rule(policy, rule, **runtime)
