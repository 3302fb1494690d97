"""The benchmark interface: LIBERO-Spatial and Push-T behind one harness, the ``move`` and ``noise`` perturbations."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from eval_libero.benchmarks.base import BENCHMARK_NAMES, get_benchmark
from eval_libero.benchmarks.noise import ChunkNoise, ExecutionNoise
from eval_libero.cli import build_parser, main, prepare_run
from eval_libero.methods import method_spec
from eval_libero.run.planning import EnvSettings, episode_key, plan_episodes
from eval_libero.run.records import RESULTS_FILE, SETUP_FILE, read_results
from eval_libero.run.schema import check_record


def test_registry_names_both_benchmarks_and_refuses_others() -> None:
    assert BENCHMARK_NAMES == ("libero_spatial", "pusht")
    assert get_benchmark("pusht").num_tasks == 1 and get_benchmark("libero_spatial").num_init_states == 50
    with pytest.raises(ValueError, match="--benchmark: unknown benchmark 'metaworld'"):
        get_benchmark("metaworld")


def test_default_settings_and_keys_are_the_ones_recorded_before_the_interface() -> None:
    settings = EnvSettings()
    assert "benchmark" not in settings.outcome_fields() and "noise_correlation" not in settings.outcome_fields()
    (episode,) = plan_episodes([method_spec("cl", None)], [2.0], [3], 1, [7])
    assert episode.key == json.dumps(["cl{}", 2.0, 3, 0, episode.seed], sort_keys=True)
    noisy = plan_episodes([method_spec("cl", None)], [2.0], [3], 1, [7], noise=[0.0, 1.5])
    assert [e.key for e in noisy] == [episode.key, episode_key("cl{}", 2.0, 3, 0, episode.seed, noise=1.5)]
    assert noisy[1].key.endswith('{"noise": 1.5}]')


def test_pusht_settings_drop_libero_only_fields_and_plans_take_its_init_states() -> None:
    settings = EnvSettings(convention="pusht", benchmark="pusht")
    assert settings.max_steps is None  # 300, or 400 under move: the benchmark's per episode
    assert settings.outcome_fields() == {"benchmark": "pusht", "convention": "pusht", "max_steps": None}
    plan = plan_episodes([method_spec("ol", None)], [0.0], [0], 300, [7], first_init=100, benchmark="pusht")
    assert [e.init for e in plan] == list(range(100, 400))
    with pytest.raises(ValueError, match=r"task must be an int in \[0, 1\) for Push-T"):
        plan_episodes([method_spec("ol", None)], [0.0], [1], 1, [7], benchmark="pusht")
    with pytest.raises(ValueError, match="exceed LIBERO's 50"):
        plan_episodes([method_spec("ol", None)], [0.0], [0], 51, [7])
    with pytest.raises(ValueError, match="'lowdim' observation, which --benchmark pusht does not provide"):
        EnvSettings(benchmark="pusht")


def test_execution_noise_follows_the_chunk_it_executes() -> None:
    chunk = np.cumsum(np.ones((16, 2)), axis=0) * np.array([3.0, -2.0])  # steady motion: diffs (3, -2)
    quiet, first_action = ExecutionNoise(0.0, 0.9, seed=5), chunk[0]
    assert quiet(first_action, True, chunk) is first_action
    a, b = ExecutionNoise(1.0, 0.9, seed=5), ExecutionNoise(1.0, 0.9, seed=5)
    executed = [a(chunk[k], k == 0, chunk if k == 0 else None) for k in range(8)]  # open loop: one draw, 8 steps
    again = [b(chunk[k], k == 0, chunk if k == 0 else None) for k in range(8)]
    assert np.array_equal(np.stack(executed), np.stack(again))  # deterministic by the episode's seed
    draw = ChunkNoise(1.0, 0.9)(chunk, np.random.default_rng([5, 0x401CE]))
    assert np.allclose(np.stack(executed) - chunk[:8], draw[:8])  # entry k on the action k steps after the replan
    scale = np.abs(np.diff(np.stack(executed) - chunk[:8], axis=0)) / np.array([3.0, 2.0])  # σ·m per dimension
    assert np.allclose(scale, scale[0]) and np.all((scale >= 0.5) & (scale < 1.5))
    closed = ExecutionNoise(1.0, 0.9, seed=5)
    first = [closed(chunk[0], True, chunk) - chunk[0] for _ in range(3)]  # closed loop: a fresh draw every step
    assert all(np.any(f != 0) for f in first) and not np.allclose(first[0], first[1])
    assert np.all(ExecutionNoise(1.0, 0.9, seed=5)(chunk[0], True, chunk[:1]) == chunk[0])  # no motion: no noise


def _short_pusht(tmp_path: Path, steps: int) -> Path:
    path = tmp_path / "pusht.yaml"
    path.write_text(f"run: {{benchmark: pusht, tasks: [0]}}\nenv: {{max_steps: {steps}}}\n")
    return path


def test_pusht_runs_every_method_through_the_shared_harness_and_resumes(tmp_path: Path, capsys) -> None:
    out = tmp_path / "pusht"
    argv = ["--methods", "ol", "cl", "ema", "bid", "ac", "sg", "sg+ac", "--P", "0", "1", "--episodes", "1",
            "--config", str(_short_pusht(tmp_path, 24)), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    records = read_results(out / RESULTS_FILE)
    assert sorted({(r["method"], r["P"]) for r in records}) == sorted(
        (m, p) for m in ("ol", "cl", "ema", "bid", "ac", "sg", "sg+ac") for p in (0.0, 1.0)
    )
    for r in records:
        check_record(r)
        assert r["error"] is None, r.get("traceback")
        assert r["steps"] == 24 and r["task"] == 0 and r["init"] == 0
        assert 0.0 <= r["final_coverage"] <= r["max_coverage"] <= 1.0
        assert len(r["trace"]["coverage"]) == 24 and "gripper" not in r["trace"]
        assert r["success"] == (r["final_coverage"] >= 0.95)
    setup = json.loads((out / SETUP_FILE).read_text())
    assert setup["env"]["benchmark"] == "pusht" and setup["policy"]["convention"] == "pusht"
    assert "P=1 px/step" in (out / "summary.md").read_text() and "coverage" in capsys.readouterr().out
    # the same folder again: every episode is already recorded, nothing runs
    assert main(argv) == 0
    assert len(read_results(out / RESULTS_FILE)) == len(records)


def test_noise_changes_the_executed_actions_not_the_unperturbed_episode(tmp_path: Path) -> None:
    out = tmp_path / "noise"
    config = _short_pusht(tmp_path, 40)
    argv = ["--methods", "cl", "ol", "ema", "--P", "0", "--noise", "0", "2", "--episodes", "1", "--config",
            str(config), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    by = {(r["method"], r.get("noise", 0.0)): r for r in read_results(out / RESULTS_FILE)}
    assert set(by) == {(m, s) for m in ("cl", "ol", "ema") for s in (0.0, 2.0)}
    for method in ("cl", "ol", "ema"):  # EMA blends every step (no replan): it draws at every query too
        clean, noisy = by[(method, 0.0)], by[(method, 2.0)]
        assert "noise" not in clean and noisy["noise"] == 2.0 and noisy["key"].endswith('{"noise": 2.0}]')
        assert noisy["trace"]["coverage"] != clean["trace"]["coverage"]
    other = tmp_path / "clean"
    assert main(["--methods", "cl", "--P", "0", "--episodes", "1", "--config", str(config), "--out", str(other),
                 "--no-progress"]) == 0
    (alone,) = read_results(other / RESULTS_FILE)
    assert alone["trace"]["coverage"] == by[("cl", 0.0)]["trace"]["coverage"]  # a noisy arm beside it changes nothing


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--benchmark", "pusht", "--policy", "default"], "does not provide (it provides pusht)"),
        (["--policy", "pusht"], "'pusht' observation, which --benchmark libero_spatial does not provide"),
        (["--benchmark", "pusht", "--tasks", "1"], "task index must lie in [0, 1) for Push-T"),
        (["--benchmark", "pusht", "--noise", "-1"], "--noise"),
        (["--benchmark", "pusht", "--first-init", "-1"], "--first-init"),
        (["--benchmark", "pusht", "--realtime", "--latency-ms", "100"], "env.realtime.idle = 'still' does not hold"),
    ],
)
def test_bad_benchmark_arguments_are_refused_while_preparing(tmp_path: Path, argv: list[str], message: str) -> None:
    out = tmp_path / "bad"
    args = build_parser().parse_args([*argv, "--methods", "ol", "--P", "0", "--episodes", "1", "--out", str(out)])
    with pytest.raises(ValueError, match=re.escape(message)):
        prepare_run(args)
    assert not (out / RESULTS_FILE).exists()


def test_pusht_runs_in_real_time_on_its_own_control_period(tmp_path: Path) -> None:
    """Push-T's control step is 100 ms (LIBERO's 50): a 150 ms call spans 2 of its steps; the idle action repeats
    the last target."""
    config = tmp_path / "rt.yaml"
    config.write_text("run: {benchmark: pusht, tasks: [0]}\nenv: {max_steps: 20, realtime: {idle: repeat}}\n")
    out = tmp_path / "rt"
    assert main(["--config", str(config), "--methods", "cl", "--P", "0", "--episodes", "1", "--realtime",
                 "--latency-ms", "150", "--out", str(out), "--no-progress"]) == 0
    (record,) = read_results(out / RESULTS_FILE)
    assert record["error"] is None and record["realtime"]["delay_steps"] == 2 and record["steps"] == 20


def test_the_libero_plate_heading_comes_from_the_full_episode_seed() -> None:
    """Episode seeds are 32-bit; the simulator takes 31 bits, the plate's heading the whole seed (as every record
    before the interface)."""
    from eval_libero.sim.moving_target import heading_from_seed

    seed = 3_831_201_730  # >= 2**31
    env = get_benchmark("libero_spatial").make_env(0, "lowdim", EnvSettings(max_steps=2))
    try:
        env.reset(1, seed, 1.0)
        assert env.native.target.heading == heading_from_seed(seed) != heading_from_seed(seed % 2**31)
    finally:
        env.close()
