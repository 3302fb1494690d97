"""``sgac-eval``: a short run writes results, table and plots; bad arguments fail before any episode."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eval_libero.cli import main
from eval_libero.config import DEFAULT_CONFIG, load_config
from eval_libero.run.records import RESULTS_FILE, read_results

REPO = Path(__file__).resolve().parents[1]


def short_config(tmp_path: Path, max_steps: int = 30) -> Path:
    """A config whose episodes stop after ``max_steps`` control steps (keeps tests quick)."""
    path = tmp_path / "short.yaml"
    path.write_text(f"env: {{max_steps: {max_steps}}}\n")
    return path


def test_shipped_yaml_matches_the_builtin_defaults() -> None:
    assert load_config(REPO / "configs" / "libero_spatial.yaml") == DEFAULT_CONFIG


def test_short_scripted_run_writes_results_table_and_plots(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    argv = ["--policy", "scripted", "--methods", "cl,ac", "--P", "0", "3", "--tasks", "0", "--episodes", "1"]
    status = main([*argv, "--config", str(short_config(tmp_path)), "--out", str(out), "--no-progress"])
    assert status == 0
    records = read_results(out / RESULTS_FILE)
    assert sorted((r["method"], r["P"]) for r in records) == [("ac", 0.0), ("ac", 3.0), ("cl", 0.0), ("cl", 3.0)]
    for r in records:
        calls = 30 if r["method"] == "cl" else 15  # the shipped AC queries every 2nd step
        assert r["error"] is None and r["steps"] == 30 and r["model_calls"] == calls
        assert r["latency_p50_ms"] is not None and r["latency_p95_ms"] >= r["latency_p50_ms"]
        assert {"key", "params", "task", "init", "seed", "success", "replans", "wall_s"} <= set(r)
    assert all(len(r["trace"]["replanned"]) == 30 for r in records if r["method"] == "ac")
    table = (out / "summary.md").read_text()
    assert "| cl |" in table and "| ac |" in table and "P=3 cm/s" in table
    assert (out / "success_vs_P.png").stat().st_size > 1000
    assert (out / "ac_trace.png").stat().st_size > 1000
    assert json.loads((out / "run_config.json").read_text())["policy"]["policy"] == "scripted"
    assert "| cl |" in capsys.readouterr().out


def test_plugin_policy_crashing_on_every_episode_is_recorded_reported_and_exits_1(tmp_path: Path, capsys) -> None:
    out = tmp_path / "plugin"
    config = tmp_path / "crash.yaml"
    config.write_text("env: {max_steps: 5}\npolicy: {options: {message: 'action must have 7 values'}}\n")
    argv = ["--policy", "py:eval_plugins:crashing", "--methods", "cl", "--P", "0"]  # tests/eval_plugins.py
    status = main([*argv, "--tasks", "0", "1", "--episodes", "1", "--config", str(config), "--out", str(out),
                   "--no-progress"])
    assert status == 1  # every episode of a method errored: the run does not look fine
    records = read_results(out / RESULTS_FILE)
    assert len(records) == 2  # both episodes recorded; the run went on after the first crash
    assert all(not r["success"] and "action must have 7 values" in r["error"] for r in records)
    err = capsys.readouterr().err
    assert "cl: 2 of 2 episode(s) ended with an error; first: RuntimeError: action must have 7 values" in err
    assert "(n=0, 2 err)" in (out / "summary.md").read_text()


@pytest.mark.slow
def test_video_flag_writes_an_mp4_per_episode(tmp_path: Path) -> None:
    import av

    out = tmp_path / "video"
    argv = ["--policy", "py:eval_libero.constant_policy:make_policy", "--methods", "cl", "--P", "2", "--tasks", "0"]
    config = short_config(tmp_path, max_steps=4)
    assert main([*argv, "--episodes", "1", "--config", str(config), "--out", str(out), "--video", "--no-progress"]) == 0
    (record,) = read_results(out / RESULTS_FILE)
    assert record["error"] is None and "video_error" not in record
    with av.open(record["video"]) as container:
        assert sum(1 for _ in container.decode(video=0)) == 4  # the frame each action was chosen on


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--methods", "cl", "warp"], "unknown method 'warp'"),
        (["--P", "-1"], "-1"),
        (["--tasks", "10"], "got 10"),
        (["--policy", "/no/such/checkpoint"], "/no/such/checkpoint"),
        (["--policy", "scripted", "--methods", "sg"], "sg"),
        (["--episodes", "0"], "got 0"),
        (["--workers", "0"], "got 0"),
        (["--policy", "py:no_such_module_xyz:f"], "no_such_module_xyz"),
        (["--policy", "scripted", "--sweep", "ac.tau=2"], "tau"),
        (["--policy", "scripted", "--sweep", "ac.nope=1,2"], "'nope'"),
        (["--policy", "scripted", "--sweep", "actau=1"], "'actau=1'"),
        (["--policy", "scripted", "--sweep", "warp.w=1"], "unknown method 'warp'"),
        (["--policy", "scripted", "--sweep", "ema.lam=0.5,0.5"], "repeated values"),
    ],
)
def test_bad_arguments_fail_before_any_episode(tmp_path: Path, capsys, argv: list[str], message: str) -> None:
    out = tmp_path / "bad"
    with pytest.raises(SystemExit) as info:
        main([*argv, "--out", str(out), "--no-progress"])
    assert info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (out / RESULTS_FILE).exists()


def test_unknown_config_key_is_named(tmp_path: Path, capsys) -> None:
    config = tmp_path / "typo.yaml"
    config.write_text("env: {max_step: 10}\n")
    with pytest.raises(SystemExit):
        main(["--config", str(config), "--out", str(tmp_path / "x")])
    assert "max_step" in capsys.readouterr().err


def test_sweep_runs_one_variant_per_value_and_plots_them(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    argv = ["--policy", "scripted", "--methods", "cl,ema", "--sweep", "ema.lam=0.1,0.9", "--P", "0", "2"]
    config = short_config(tmp_path, max_steps=6)
    assert main([*argv, "--tasks", "0", "--episodes", "1", "--config", str(config), "--out", str(out),
                 "--no-progress"]) == 0
    records = read_results(out / RESULTS_FILE)
    got = sorted((r["method"], r["params"].get("lam"), r["P"]) for r in records)
    assert got == [("cl", None, 0.0), ("cl", None, 2.0), ("ema", 0.1, 0.0), ("ema", 0.1, 2.0),
                   ("ema", 0.9, 0.0), ("ema", 0.9, 2.0)]
    table = (out / "summary.md").read_text()
    assert "| ema(lam=0.1) |" in table and "| ema(lam=0.9) |" in table and "| cl |" in table
    assert (out / "sweeps.png").stat().st_size > 1000
    assert json.loads((out / "run_config.json").read_text())["sweeps"] == ["ema.lam"]


def test_parse_sweep_reads_numbers_and_names() -> None:
    from eval_libero.cli import parse_sweep

    assert parse_sweep("sg+ac.tau=0.9,0.97,inf") == ("sg+ac", "tau", [0.9, 0.97, float("inf")])
    assert parse_sweep("ol.h=4,8") == ("ol", "h", [4, 8])
    assert parse_sweep("ac.metric=cos,l2") == ("ac", "metric", ["cos", "l2"])


def test_a_float_parameter_given_as_an_int_is_the_same_method_with_the_same_key() -> None:
    """``--sweep sg.w=0.5,1,2`` parses ``1`` as an int; its arm must be the default SG (w = 1.0), whose records
    exist already, not a second method with another episode key."""
    from eval_libero.methods import method_spec

    assert method_spec("sg", {"w": 1}) == method_spec("sg")
    assert method_spec("sg", {"w": 1}).label == method_spec("sg", {"w": 1.0}).label
    assert method_spec("ema", {"lam": 1}).params["lam"] == 1.0 and method_spec("ol", {"h": 4}).params["h"] == 4


def test_the_main_job_plan_is_the_quick_run_with_guided_methods_for_the_built_in_policy(tmp_path: Path) -> None:
    from eval_libero.cli import build_parser, prepare_run
    from eval_libero.config import QUICK_RUN
    from eval_libero.run.planning import plan_episodes

    plan = prepare_run(build_parser().parse_args(["--out", str(tmp_path / "quick")]))  # --out: not a run flag
    assert plan.source.guidable, "the built-in policy is a LeRobot checkpoint with a model"
    assert [m.name for m in plan.methods] == [*QUICK_RUN["methods"], "sg", "sg+ac"]
    assert (plan.levels, plan.tasks, plan.episodes) == (QUICK_RUN["levels"], QUICK_RUN["tasks"], 3)
    assert plan.workers == QUICK_RUN["workers"] == 2
    episodes = plan_episodes(plan.methods, plan.levels, plan.tasks, plan.episodes, plan.seeds)
    assert len(episodes) == 7 * 2 * 3 * 3


def test_the_ac_trace_plot_shows_an_episode_whose_rule_measured_a_similarity() -> None:
    from eval_libero.cli import ac_trace_record

    def record(method: str, P: float, sims: list) -> dict:
        return {"method": method, "P": P, "task": 0, "init": 0, "trace": {"replanned": [True] * len(sims),
                                                                         "similarity": sims}}

    ol, ac = record("ol", 2.0, [None, None]), record("ac", 0.0, [None, 0.98])
    assert ac_trace_record([ol, ac]) is ac  # not the more perturbed open-loop episode, which measured nothing
    assert ac_trace_record([ol]) is None
