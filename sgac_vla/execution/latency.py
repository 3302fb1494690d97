"""Latency of policy calls in simulated time: how many control steps a call spans.

Control runs at a fixed period Δ (50 ms: 20 Hz). Every policy call has a latency L and spans k = ⌈L / Δ⌉ control
steps: a call started at step t sees step t's observation and its chunk arrives at step t + k, when its first k
actions (planned for steps t … t+k−1) are stale. :class:`Latency` is the model (a fixed L, or each call's measured
wall time); :class:`CallRecord` is what the driver (:class:`~sgac_vla.execution.driver.ChunkDriver`) records of
each call. A fixed latency of 0 ms is the synchronous case: every chunk is merged at the step it was asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["CONTROL_PERIOD_MS", "LATENCY_MODELS", "CallRecord", "Latency", "LatencyModel", "delay_steps"]

CONTROL_PERIOD_MS: float = 50.0
"""One control step at 20 Hz, milliseconds."""

LatencyModel = Literal["fixed", "measured"]
"""How long a policy call takes: ``fixed`` (a given L in ms) or ``measured`` (each call's own wall time)."""
LATENCY_MODELS: tuple[str, ...] = ("fixed", "measured")
"""The values :data:`LatencyModel` takes."""

def delay_steps(latency_ms: float, period_ms: float = CONTROL_PERIOD_MS) -> int:
    """k = ⌈L / Δ⌉: control steps a call of ``latency_ms`` spans (0 for L = 0; 100 ms → 2 at 20 Hz).

    A ratio within 1e-9 of an integer counts as that integer, so 100 / 50 is 2 whatever the rounding.
    """
    ok = isinstance(latency_ms, (int, float)) and not isinstance(latency_ms, bool)
    if not (ok and math.isfinite(latency_ms) and latency_ms >= 0):
        raise ValueError(f"latency must be a finite number of milliseconds >= 0, got {latency_ms!r}")
    ratio = float(latency_ms) / float(period_ms)
    nearest = round(ratio)
    return int(nearest) if abs(ratio - nearest) < 1e-9 else math.ceil(ratio)


@dataclass(frozen=True)
class Latency:
    """How long each policy call takes, in simulated time.

    Attributes:
        ms: the fixed latency L of every call, milliseconds (``model="fixed"``; finite, >= 0).
        model: ``"fixed"`` (deterministic: L = ``ms`` for every call, so results reproduce) or ``"measured"``
            (L = the call's measured wall time, synchronised on CUDA; ``ms`` is then unused).
        period_ms: the control period Δ (50 ms at 20 Hz).
    """

    ms: float = 0.0
    model: LatencyModel = "fixed"
    period_ms: float = CONTROL_PERIOD_MS

    def __post_init__(self) -> None:
        if self.model not in LATENCY_MODELS:
            raise ValueError(f"latency model must be 'fixed' or 'measured', got {self.model!r}")
        ms = self.ms
        if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms) or ms < 0:
            raise ValueError(f"latency ms must be a finite number >= 0, got {ms!r}")
        period = self.period_ms
        if isinstance(period, bool) or not isinstance(period, (int, float)) or not math.isfinite(period) or period <= 0:
            raise ValueError(f"period_ms must be a finite number > 0, got {period!r}")
        object.__setattr__(self, "ms", float(ms))
        object.__setattr__(self, "period_ms", float(period))

    @property
    def is_zero(self) -> bool:
        """Every call takes no time (fixed 0 ms): execution is exactly the executor's own."""
        return self.model == "fixed" and self.ms == 0.0

    def call_ms(self, measured_ms: float) -> float:
        """L of a call whose wall time was ``measured_ms``."""
        return self.ms if self.model == "fixed" else float(measured_ms)

    def steps(self, latency_ms: float) -> int:
        """k for a call of ``latency_ms`` (see :func:`delay_steps`)."""
        return delay_steps(latency_ms, self.period_ms)

    def describe(self) -> dict[str, Any]:
        """JSON-friendly settings."""
        if self.model == "measured":
            return {"model": "measured", "period_ms": self.period_ms}
        steps = self.steps(self.ms)
        return {"model": "fixed", "latency_ms": self.ms, "delay_steps": steps, "period_ms": self.period_ms}


@dataclass(frozen=True)
class CallRecord:
    """One policy call under latency.

    Attributes:
        step: the control step it started at (it saw that step's observation).
        rows: the rows it served.
        latency_ms: its latency L (fixed, or measured).
        delay_steps: k = ⌈L / Δ⌉: it arrived at ``step + delay_steps``.
        measured_ms: its wall time here.
    """

    step: int
    rows: tuple[int, ...]
    latency_ms: float
    delay_steps: int
    measured_ms: float
