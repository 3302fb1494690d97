"""ControlTimer rates and percentiles (with a scripted clock), and policy-call timing patches."""

from __future__ import annotations

import math

import pytest

from sgac_vla.deploy.timing import ControlTimer, time_policy_calls
from sgac_vla.patching import PatchSet


def test_rates_and_percentiles_from_recorded_times() -> None:
    ticks = iter([0.0, 0.1, 0.2, 0.3, 0.4])
    timer = ControlTimer(10.0, clock=lambda: next(ticks))
    for _ in range(5):
        timer.tick()
    for seconds in (0.001, 0.002, 0.003, 0.004, 0.010):
        timer.add_latency(seconds)
    report = timer.report()
    assert report.actions == 5 and report.control_hz == pytest.approx(10.0)
    assert report.period_p95_ms == pytest.approx(100.0)
    assert report.policy_calls == 5
    assert report.latency_p50_ms == pytest.approx(3.0) and report.latency_p95_ms == pytest.approx(8.8)
    assert report.latency_max_ms == pytest.approx(10.0)
    assert report.holds() and "control 10.0/10 Hz over 5 actions" in report.line()


def test_empty_report_is_nan_not_made_up() -> None:
    report = ControlTimer(30).report()
    assert report.actions == 0 and math.isnan(report.control_hz) and math.isnan(report.latency_p50_ms)


def test_bad_target_rate_is_named() -> None:
    with pytest.raises(ValueError, match="target_hz must be a number > 0, got 0"):
        ControlTimer(0)


class _Policy:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def predict_action_chunk(self, batch: int) -> int:
        self.calls.append("chunk")
        return batch * 2

    def select_action(self, batch: int) -> int:
        self.calls.append("select")
        return self.predict_action_chunk(batch) + 1


def test_nested_policy_calls_count_once_and_patches_restore() -> None:
    times = iter(float(i) for i in range(100))
    timer = ControlTimer(30, clock=lambda: next(times))
    policy = _Policy()
    patches = PatchSet("timing")
    time_policy_calls(policy, timer, patches)
    assert policy.select_action(3) == 7 and policy.predict_action_chunk(1) == 2
    assert len(timer.latencies) == 2 and policy.calls == ["select", "chunk", "chunk"]
    patches.restore()
    assert "select_action" not in policy.__dict__ and "predict_action_chunk" not in policy.__dict__
    policy.select_action(1)
    assert len(timer.latencies) == 2
