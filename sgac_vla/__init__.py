"""sgac-vla: self-guidance (SG) and adaptive chunking (AC) for generative robot policies, at inference time.

One call makes a policy self-guided, an executor decides when to replan::

    from sgac_vla import apply_self_guidance, AdaptiveChunking
    handle = apply_self_guidance(policy, w=1.0)          # LeRobot π0 / π0.5 / SmolVLA / DiffusionPolicy
    handle = apply_self_guidance(vla, w=0.5, layers=[-2]) # a transformer VLA (activation steering)
    executor = AdaptiveChunking(chunk_policy, tau=0.97)

Only torch and numpy are needed to import this package; LeRobot, transformers and LIBERO are imported by the
adapters that use them, when they are used.
"""

from sgac_vla.adapters import ADAPTERS, apply_self_guidance, register_adapter
from sgac_vla.executors import (
    EXECUTORS,
    ActionStats,
    AdaptiveChunking,
    BidirectionalDecoding,
    ChunkExecutor,
    ClosedLoop,
    OpenLoop,
    StepTrace,
    TemporalEnsemble,
    make_executor,
)
from sgac_vla.guidance import NEGATIVES, NegativeBranch, guide, register_negative, resolve_negative
from sgac_vla.handle import GuidanceHandle
from sgac_vla.history import ObservationHistory

__version__ = "0.1.0"

__all__ = [
    "ADAPTERS",
    "EXECUTORS",
    "NEGATIVES",
    "ActionStats",
    "AdaptiveChunking",
    "BidirectionalDecoding",
    "ChunkExecutor",
    "ClosedLoop",
    "GuidanceHandle",
    "NegativeBranch",
    "ObservationHistory",
    "OpenLoop",
    "StepTrace",
    "TemporalEnsemble",
    "apply_self_guidance",
    "guide",
    "make_executor",
    "register_adapter",
    "register_negative",
    "resolve_negative",
]
