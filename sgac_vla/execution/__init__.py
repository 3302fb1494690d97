"""One execution engine: rules that never call a policy, and one driver that feeds them chunks.

* :mod:`sgac_vla.execution.rules` — OL, CL, EMA, AC, BID and RTC as small rules: when a row wants a chunk
  (given the expected delay) and how a delivered chunk, aligned to the current step, merges into its plan. AC is
  composed of three parts — a :class:`Comparison`, a :class:`KeepPolicy`, a :class:`Schedule` — with two named
  compositions, :data:`PAPER_AC_RULE` and the shipped :data:`DEFAULT_AC_RULE`.
* :mod:`sgac_vla.execution.driver` — :class:`ChunkDriver`: per-row plans and in-flight calls,
  ``wants() -> (B,) bool``, ``deliver(rows, chunks, latency_ms)``, ``act() -> (B, D)``; latency 0 is the
  synchronous case of the same code. :func:`drive_step` is the loop over a callable chunk source.
* :mod:`sgac_vla.execution.many` — :func:`drive_many`: one step of many one-row drivers whose rows a
  :class:`RowSource` serves with batched calls (the harness's episode loop).
* :mod:`sgac_vla.execution.latency` — :class:`Latency` (fixed or measured) and k = ⌈L / Δ⌉.

Everything that runs a policy step by step — :mod:`sgac_vla.executors`' conveniences, :class:`~sgac_vla.Composition`,
the harness's episode loop, the deploy client's merge — goes through these.
"""

from sgac_vla.execution.driver import ChunkDriver, IdleRule, StepTrace, drive_step
from sgac_vla.execution.latency import CONTROL_PERIOD_MS, LATENCY_MODELS, CallRecord, Latency, delay_steps
from sgac_vla.execution.many import RowOutcome, RowSource, drive_many
from sgac_vla.execution.rules import (
    DEFAULT_AC,
    DEFAULT_AC_RULE,
    DEFAULT_TAU,
    PAPER_AC,
    PAPER_AC_RULE,
    PAPER_TAU,
    RULES,
    ACRule,
    ActionStats,
    AdaptiveChunkingRule,
    BidirectionalRule,
    ClosedLoopRule,
    Comparison,
    KeepPolicy,
    Merge,
    OpenLoopRule,
    Probe,
    RowState,
    RTCRule,
    Rule,
    Schedule,
    TemporalEnsembleRule,
)

__all__ = [
    "CONTROL_PERIOD_MS",
    "DEFAULT_AC",
    "DEFAULT_AC_RULE",
    "DEFAULT_TAU",
    "PAPER_AC",
    "PAPER_AC_RULE",
    "PAPER_TAU",
    "LATENCY_MODELS",
    "RULES",
    "ACRule",
    "ActionStats",
    "AdaptiveChunkingRule",
    "BidirectionalRule",
    "CallRecord",
    "ChunkDriver",
    "ClosedLoopRule",
    "Comparison",
    "IdleRule",
    "KeepPolicy",
    "Latency",
    "Merge",
    "OpenLoopRule",
    "Probe",
    "RTCRule",
    "RowOutcome",
    "RowSource",
    "RowState",
    "Rule",
    "Schedule",
    "StepTrace",
    "TemporalEnsembleRule",
    "delay_steps",
    "drive_many",
    "drive_step",
]
