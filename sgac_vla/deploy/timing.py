"""Achieved control rate and model latency of a deployed policy.

A :class:`ControlTimer` collects two streams of wall-clock times (``time.perf_counter``, seconds):

* **ticks** -- one per action sent to the robot (:meth:`ControlTimer.tick`); the achieved control rate is
  ``(ticks − 1) / (t_last − t_first)`` in Hz;
* **latencies** -- one per policy call made by the inference engine (:meth:`ControlTimer.measure`), i.e. the
  time the control loop (sync engine) or the inference thread (RTC engine) waited for the policy.

:func:`time_policy_calls` times a policy's ``select_action`` and ``predict_action_chunk`` through a
:class:`~sgac_vla.patching.PatchSet`; nested calls (LeRobot's ``select_action`` calls
``predict_action_chunk``) count once, as the outer call.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sgac_vla.patching import PatchSet

__all__ = ["TimingReport", "ControlTimer", "time_policy_calls", "TIMED_ENTRIES"]

TIMED_ENTRIES: tuple[str, ...] = ("select_action", "predict_action_chunk")
"""The policy methods inference engines call (sync: ``select_action``; RTC / async server: the chunk)."""


@dataclass(frozen=True)
class TimingReport:
    """What a rollout achieved.

    Attributes:
        target_hz: the requested control rate (Hz).
        control_hz: achieved rate of actions sent to the robot (Hz); NaN with fewer than two.
        actions: actions sent.
        period_p95_ms: 95th percentile of the interval between sends (ms); NaN with fewer than two.
        policy_calls: policy calls timed.
        latency_p50_ms, latency_p95_ms: median and 95th percentile of the policy-call latency (ms);
            NaN without calls.
        latency_max_ms: slowest policy call (ms); NaN without calls.
    """

    target_hz: float
    control_hz: float
    actions: int
    period_p95_ms: float
    policy_calls: int
    latency_p50_ms: float
    latency_p95_ms: float
    latency_max_ms: float

    def holds(self, tolerance: float = 0.1) -> bool:
        """True when the achieved rate is within ``tolerance`` (a fraction) below the target, or above it."""
        return self.control_hz >= (1.0 - tolerance) * self.target_hz

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def line(self) -> str:
        """One log line: ``control 29.9/30 Hz | latency p50 4.1 ms p95 6.3 ms (62 calls)``."""
        return (
            f"control {self.control_hz:.1f}/{self.target_hz:g} Hz over {self.actions} actions | "
            f"policy latency p50 {self.latency_p50_ms:.1f} ms p95 {self.latency_p95_ms:.1f} ms "
            f"({self.policy_calls} calls)"
        )


class ControlTimer:
    """Thread-safe recorder of control ticks and policy latencies.

    Args:
        target_hz: the control rate the loop aims at (> 0), for the report.
        clock: a monotonic clock in seconds (``time.perf_counter`` by default).
    """

    def __init__(self, target_hz: float, clock: Callable[[], float] = time.perf_counter) -> None:
        if isinstance(target_hz, bool) or not isinstance(target_hz, (int, float)) or not target_hz > 0:
            raise ValueError(f"target_hz must be a number > 0, got {target_hz!r}")
        self.target_hz = float(target_hz)
        self.clock = clock
        self._lock = threading.Lock()
        self._ticks: list[float] = []
        self._latencies: list[float] = []

    def reset(self) -> None:
        """Forget every tick and latency."""
        with self._lock:
            self._ticks.clear()
            self._latencies.clear()

    def tick(self) -> None:
        """Record that an action was sent now."""
        now = self.clock()
        with self._lock:
            self._ticks.append(now)

    def add_latency(self, seconds: float) -> None:
        """Record one policy call that took ``seconds``."""
        with self._lock:
            self._latencies.append(float(seconds))

    @contextlib.contextmanager
    def measure(self) -> Iterator[None]:
        """Time the enclosed block as one policy call (recorded also when it raises)."""
        start = self.clock()
        try:
            yield
        finally:
            self.add_latency(self.clock() - start)

    @property
    def ticks(self) -> list[float]:
        with self._lock:
            return list(self._ticks)

    @property
    def latencies(self) -> list[float]:
        """Policy-call latencies in seconds, in call order."""
        with self._lock:
            return list(self._latencies)

    def report(self) -> TimingReport:
        """Rates and percentiles of what was recorded so far."""
        ticks = np.asarray(self.ticks)
        lat_ms = np.asarray(self.latencies) * 1e3
        nan = float("nan")
        if ticks.size >= 2:
            span = float(ticks[-1] - ticks[0])
            control_hz = (ticks.size - 1) / span if span > 0 else float("inf")
            period_p95 = float(np.percentile(np.diff(ticks) * 1e3, 95))
        else:
            control_hz, period_p95 = nan, nan
        if lat_ms.size:
            p50, p95, worst = (
                float(np.percentile(lat_ms, 50)),
                float(np.percentile(lat_ms, 95)),
                float(lat_ms.max()),
            )
        else:
            p50, p95, worst = nan, nan, nan
        return TimingReport(
            target_hz=self.target_hz,
            control_hz=control_hz,
            actions=int(ticks.size),
            period_p95_ms=period_p95,
            policy_calls=int(lat_ms.size),
            latency_p50_ms=p50,
            latency_p95_ms=p95,
            latency_max_ms=worst,
        )


def time_policy_calls(policy: Any, timer: ControlTimer, patches: PatchSet) -> None:
    """Time every outside call of ``policy.select_action`` / ``policy.predict_action_chunk`` into ``timer``.

    The wrappers are instance attributes recorded in ``patches`` (``patches.restore()`` removes them) and wrap
    whatever the attribute holds now, so they compose with guidance adapters installed before.
    """
    depth = threading.local()

    def timed(entry: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            level = getattr(depth, "value", 0)
            if level:
                return entry(*args, **kwargs)
            depth.value = 1
            try:
                with timer.measure():
                    return entry(*args, **kwargs)
            finally:
                depth.value = 0

        call.__wrapped__ = entry  # type: ignore[attr-defined]
        return call

    for name in TIMED_ENTRIES:
        entry = getattr(policy, name, None)
        if callable(entry):
            patches.setattr(policy, name, timed(entry))
