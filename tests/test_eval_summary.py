"""Summary statistics and method/config validation of the harness (no simulator)."""

from __future__ import annotations

import itertools
import math

import pytest

from eval_libero.core import episode_key, episode_seed
from eval_libero.methods import method_spec
from eval_libero.policies import ScriptedSource, resolve_policy
from eval_libero.reporting.summary import markdown_table, summarize, sweep_points, task_table, wilson_interval
from eval_libero.run.arms import check_methods
from eval_libero.run.planning import plan_episodes


def test_wilson_interval_matches_known_values() -> None:
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(45, 50)
    assert lo == pytest.approx(0.7864, abs=1e-4) and hi == pytest.approx(0.9565, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes=3"):
        wilson_interval(3, 2)


_EPISODES = itertools.count()


def _record(method: str, level: float, success: bool, params: dict | None = None) -> dict:
    """A record of a new, distinct episode (its own key)."""
    return {"method": method, "params": params or {}, "P": level, "success": success, "steps": 100,
            "model_calls": 100, "replans": 10, "error": None, "key": f"{method}{level}{success}#{next(_EPISODES)}"}


def test_table_has_one_cell_per_method_and_level() -> None:
    records = [_record("cl", 0, True), _record("cl", 0, False), _record("ac", 0, True), _record("cl", 3, True)]
    cells = summarize(records)
    assert [(c.method, c.P, c.successes, c.trials) for c in cells] == [
        ("cl", 0.0, 1, 2), ("cl", 3.0, 1, 1), ("ac", 0.0, 1, 1)
    ]
    table = markdown_table(cells)
    assert "| cl | 50 % [" in table and "| ac | 100 % [" in table and "–" in table


def test_two_parameter_sets_of_one_method_stay_apart() -> None:
    records = [_record("ac", 0, True, {"tau": 0.97}), _record("ac", 0, False, {"tau": 0.99})]
    assert sorted(c.method for c in summarize(records)) == ["ac(tau=0.97)", "ac(tau=0.99)"]


def test_task_table_counts_per_task_and_pools_with_an_interval() -> None:
    records = [
        {**_record("ol", 0, True), "task": 0}, {**_record("ol", 0, False), "task": 0},
        {**_record("ol", 0, True), "task": 4}, {**_record("cl", 2, False), "task": 4},
    ]
    lines = task_table(records).splitlines()
    assert lines[0] == "| task | ol P=0 | cl P=2 |"
    assert lines[2] == "| 0 | 1/2 | – |" and lines[3] == "| 4 | 1/1 | 0/1 |"
    lo, hi = wilson_interval(2, 3)
    assert lines[4] == f"| all | **2/3** [{100 * lo:.0f}, {100 * hi:.0f}] % | **0/1** [0, 79] % |"


def test_sweep_points_group_by_value_per_level_in_value_order() -> None:
    records = [_record("sg", 0, True, {"w": 1.5}), _record("sg", 0, False, {"w": 0.0}),
               _record("sg", 0, True, {"w": 0.0}), _record("sg", 2, False, {"w": 1.5}), _record("cl", 0, True)]
    assert sweep_points(records, "sg", "w") == {0.0: [(0.0, 1, 2), (1.5, 1, 1)], 2.0: [(1.5, 0, 1)]}


def test_method_parameters_are_validated_with_names() -> None:
    assert method_spec("ac").params["tau"] == -1.0  # the shipped rule's
    with pytest.raises(ValueError, match="'taux'"):
        method_spec("ac", {"taux": 0.9})
    with pytest.raises(ValueError, match="1.5"):
        method_spec("ac", {"tau": 1.5})
    with pytest.raises(ValueError, match="-1"):
        method_spec("sg", {"w": -1})
    # null: the policy's own weak checkpoint; a policy without one is refused by check_methods (see
    # test_eval_lerobot_policy::test_a_checkpoint_shipping_its_weak_model_runs_bid_and_ag_with_no_flag)
    assert method_spec("ag").params["weak_checkpoint"] is None
    with pytest.raises(ValueError, match="'zz'"):
        method_spec("zz")


def test_guided_methods_refuse_the_scripted_policy() -> None:
    check_methods([method_spec("cl"), method_spec("ac")], ScriptedSource())
    with pytest.raises(ValueError, match="sg"):
        check_methods([method_spec("sg")], ScriptedSource())


def test_missing_default_checkpoint_falls_back_to_scripted(tmp_path, monkeypatch, capsys) -> None:
    from eval_libero import policies

    monkeypatch.setattr(policies, "DEFAULT_POLICY_DIR", tmp_path / "no_checkpoint")
    assert isinstance(resolve_policy("default"), ScriptedSource)
    assert "scripted" in capsys.readouterr().err


def test_episode_identity_and_seeds_do_not_depend_on_order() -> None:
    methods = [method_spec("cl"), method_spec("ol")]
    plan = plan_episodes(methods, [0, 2], [3, 1], 2, [7])
    assert len(plan) == 2 * 2 * 2 * 2 and len({e.key for e in plan}) == len(plan)
    again = plan_episodes(methods[::-1], [2, 0], [1, 3], 2, [7])
    assert {e.key for e in again} == {e.key for e in plan}
    assert episode_seed(7, 1, 0) == episode_seed(7, 1, 0) != episode_seed(7, 1, 1)
    assert episode_key("cl{}", 0, 1, 2, 3) == episode_key("cl{}", 0.0, 1, 2, 3)
    with pytest.raises(ValueError, match="-1"):
        plan_episodes(methods, [-1.0], [0], 1, [7])
    with pytest.raises(ValueError, match="nan"):
        plan_episodes(methods, [math.nan], [0], 1, [7])


def test_wilson_bounds_at_zero_and_all_successes_are_exact_and_plot(tmp_path) -> None:
    from eval_libero.reporting.summary import plot_success_vs_level

    assert wilson_interval(0, 3)[0] == 0.0 and wilson_interval(3, 3)[1] == 1.0  # rounding once gave 5.6e-17
    cells = summarize([_record("cl", 0, False) for _ in range(3)] + [_record("cl", 2, True) for _ in range(3)])
    assert plot_success_vs_level(cells, tmp_path / "p.png").stat().st_size > 1000


def test_errors_are_counted_apart_from_failures_and_each_episode_once() -> None:
    ok, failed = _record("cl", 0, True), _record("cl", 0, False)
    crashed = {**_record("cl", 0, False), "error": "RuntimeError: boom"}
    retried = {**crashed, "error": None, "success": True}  # the same episode, run again after its error
    (cell,) = summarize([ok, failed, crashed, retried])
    assert (cell.successes, cell.trials, cell.errors) == (2, 3, 0)
    (cell,) = summarize([ok, failed, crashed])
    assert (cell.successes, cell.trials, cell.errors) == (1, 2, 1)
    assert "(n=2, 1 err)" in markdown_table([cell])


def test_the_ac_trace_plot_shades_the_task_phases(tmp_path) -> None:
    from eval_libero.reporting.summary import _phase_spans, plot_ac_trace
    from eval_libero.reporting.traces import phases

    trace = {"replanned": [True, False, True, False, False, True], "similarity": [None, 0.99, 0.5, 0.98, 0.97, 0.2],
             "gripper": [-1, -1, 1, 1, 1, 1], "bowl_plate_mm": [300, 300, 250, 120, 40, 20]}
    assert phases(trace) == ["reach", "reach", "carry", "carry", "place", "place"]
    assert _phase_spans(phases(trace)) == [("reach", 0, 2), ("carry", 2, 4), ("place", 4, 6)]
    record = {"key": "k", "method": "ac", "params": {"tau": 0.97}, "P": 2.0, "task": 0, "init": 0, "success": True,
              "trace": trace}
    out = plot_ac_trace(record, tmp_path / "ac_trace.png")
    assert out.is_file() and out.stat().st_size > 1000
