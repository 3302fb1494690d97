"""sgac-vla: self-guidance (SG) and adaptive chunking (AC) for generative robot policies, at inference time.

One call makes a policy self-guided, an executor decides when to replan::

    from sgac_vla import apply_self_guidance, AdaptiveChunking
    handle = apply_self_guidance(policy, w=1.0)          # LeRobot π0 / π0.5 / SmolVLA / DiffusionPolicy
    handle = apply_self_guidance(vla, w=0.5, layers=[-2]) # a transformer VLA (activation steering)
    executor = AdaptiveChunking(chunk_policy)             # shipped: a chunk every 2nd step, blended (λ = 0.5)
    paper = AdaptiveChunking.paper(chunk_policy)          # the paper's AC: every step, keep while cos ≥ 0.97

and one typed configuration composes the two (what the harness, ``sgac-rollout`` and the policy server run)::

    from sgac_vla import SGACConfig, GuidanceConfig, ExecutorConfig
    run = SGACConfig(GuidanceConfig(w=1.0), ExecutorConfig("ac")).compose(source, model=policy)
    action = run.step(obs)

Only torch and numpy are needed to import this package; LeRobot, transformers and LIBERO are imported by the
adapters that use them, when they are used.
"""

from sgac_vla.adapters import ADAPTERS, apply_self_guidance, register_adapter
from sgac_vla.composition import ChunkSource, Composition, ExecutorConfig, GuidanceConfig, SGACConfig
from sgac_vla.execution import (
    DEFAULT_AC_RULE,
    PAPER_AC_RULE,
    ChunkDriver,
    Comparison,
    KeepPolicy,
    Latency,
    Rule,
    Schedule,
)
from sgac_vla.executors import (
    EXECUTORS,
    ACRule,
    ActionStats,
    AdaptiveChunking,
    BidirectionalDecoding,
    ChunkExecutor,
    ClosedLoop,
    OpenLoop,
    RealtimeExecutor,
    StepTrace,
    TemporalEnsemble,
    executor_defaults,
    make_executor,
)
from sgac_vla.guidance import (
    NEGATIVES,
    ModelNegative,
    NegativeBranch,
    ObservationNegative,
    TimestepNegative,
    guide,
    register_negative,
    resolve_negative,
)
from sgac_vla.handle import GuidanceHandle, GuidanceTrace
from sgac_vla.history import ObservationHistory

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_AC_RULE",
    "PAPER_AC_RULE",
    "Comparison",
    "KeepPolicy",
    "Schedule",
    "ADAPTERS",
    "EXECUTORS",
    "NEGATIVES",
    "ACRule",
    "ActionStats",
    "AdaptiveChunking",
    "BidirectionalDecoding",
    "ChunkDriver",
    "ChunkExecutor",
    "ChunkSource",
    "ClosedLoop",
    "Composition",
    "ExecutorConfig",
    "GuidanceConfig",
    "GuidanceHandle",
    "GuidanceTrace",
    "Latency",
    "ModelNegative",
    "NegativeBranch",
    "ObservationHistory",
    "ObservationNegative",
    "OpenLoop",
    "RealtimeExecutor",
    "Rule",
    "SGACConfig",
    "StepTrace",
    "TemporalEnsemble",
    "TimestepNegative",
    "apply_self_guidance",
    "executor_defaults",
    "guide",
    "make_executor",
    "register_adapter",
    "register_negative",
    "resolve_negative",
]
