"""Batched evaluation: N environments per worker in lockstep, one batched policy call per step.

A tiny random DiffusionPolicy checkpoint in the harness's low-dim layout (real LeRobot classes, saved with its
processors) keeps the episodes short and cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from eval_libero.methods import method_spec
from eval_libero.policies import LeRobotSource, ScriptedSource
from eval_libero.run.loop import EpisodeLoop, batch_order, run_loop
from eval_libero.run.planning import EnvSettings, plan_episodes
from eval_libero.run.records import RESULTS_FILE, read_results
from eval_libero.run.runner import run_episodes
from eval_libero.sim.env import LiberoSpatialEnv

_VOLATILE = ("wall_s", "latency_p50_ms", "latency_p95_ms", "traceback", "setup", "platform", "attempt")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from eval_plugins import save_tiny_lowdim_checkpoint

    return save_tiny_lowdim_checkpoint(tmp_path_factory.mktemp("ckpt"))


def _comparable(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {r["key"]: {k: v for k, v in r.items() if k not in _VOLATILE} for r in records}


def _specs(*names: str) -> list:
    params = {"bid": {"num_samples": 4, "num_modes": 2}}
    return [method_spec(n, params.get(n)) for n in names]


@pytest.mark.slow
def test_n1_records_equal_the_unbatched_runner(checkpoint: Path, tmp_path: Path) -> None:
    source = LeRobotSource(str(checkpoint), device="cpu")
    settings = EnvSettings(max_steps=6)
    episodes = plan_episodes(_specs("cl", "ol", "ema", "ac", "bid", "sg", "sg+ac"), [0.0, 2.0], [0], 1, [7])
    plain = run_episodes(episodes, source, tmp_path / "plain", settings=settings, progress=False)
    batched = list(run_loop(episodes, source, settings, n=1))
    assert all(r["error"] is None for r in plain + batched), [r.get("traceback") for r in plain + batched]
    assert _comparable(batched) == _comparable(plain)


def _end_task_1_early(monkeypatch: pytest.MonkeyPatch) -> None:
    """Episodes of task 1 succeed at their 3rd step: their rows free up early and are refilled."""
    original = LiberoSpatialEnv.step

    def step(self: LiberoSpatialEnv, action: Any) -> Any:
        result = original(self, action)
        if self.task == 1 and self.steps >= 3:
            return type(result)(obs=result.obs, success=True, done=True)
        return result

    monkeypatch.setattr(LiberoSpatialEnv, "step", step)


@pytest.mark.slow
def test_n4_runs_each_episode_once_refills_rows_and_mixes_methods(
    checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _end_task_1_early(monkeypatch)
    source = LeRobotSource(str(checkpoint), device="cpu")
    settings = EnvSettings(max_steps=8)
    episodes = plan_episodes(_specs("ol", "cl", "ac", "sg+ac"), [0.0], [1, 0], 1, [7])  # 8 episodes
    runner = EpisodeLoop(source, settings, n=4)
    try:
        records = list(runner.run(batch_order(episodes)))
        assert runner.loads == 1
    finally:
        runner.close()
    by_key = {r["key"]: r for r in records}
    assert sorted(by_key) == sorted(e.key for e in episodes) and len(records) == len(episodes)
    assert all(r["error"] is None for r in records), [r.get("traceback") for r in records if r["error"]]
    for r in records:
        assert r["steps"] == (3 if r["task"] == 1 else 8)
        # the shipped AC (and sg+ac) query every 2nd step: steps 0, 2 (of 3) and 0, 2, 4, 6 (of 8)
        expected_calls = {"ol": (1, 1), "cl": (3, 8), "ac": (2, 4), "sg+ac": (2, 4)}[r["method"]]
        assert r["model_calls"] == expected_calls[0 if r["task"] == 1 else 1]  # each row by its own rules


@pytest.mark.slow
def test_a_record_depends_on_its_episode_and_n_only(checkpoint: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same episodes in other company (another plan, so other rows beside them) give the same records."""
    _end_task_1_early(monkeypatch)
    source = LeRobotSource(str(checkpoint), device="cpu")
    settings = EnvSettings(max_steps=8)
    full = plan_episodes(_specs("cl", "ol", "sg"), [0.0, 2.0], [1, 0], 1, [7])
    alone = [e for e in full if e.task == 0 and e.P == 2.0]
    first = _comparable(list(run_loop(full, source, settings, n=4)))
    second = _comparable(list(run_loop(alone, source, settings, n=4)))
    assert second == {k: first[k] for k in second}


def test_scripted_rows_step_in_lockstep_with_one_call_per_asking_row() -> None:
    settings = EnvSettings(max_steps=5)
    episodes = plan_episodes(_specs("cl", "ol"), [0.0], [0], 2, [7])
    batched = _comparable(list(run_loop(episodes, ScriptedSource(), settings, n=3)))
    assert len(batched) == 4
    assert {r["method"]: r["model_calls"] for r in batched.values()} == {"cl": 5, "ol": 1}


@pytest.mark.slow
def test_cli_envs_per_worker_resumes_after_sigkill_without_duplicates(checkpoint: Path, tmp_path: Path) -> None:
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    from collections import Counter

    repo = Path(__file__).resolve().parents[1]
    config = tmp_path / "c.yaml"
    config.write_text("env: {max_steps: 30}\n")
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "eval_libero.cli", "--policy", str(checkpoint), "--methods", "cl", "ac",
            "--P", "0", "2", "--tasks", "0", "--episodes", "3", "--envs-per-worker", "4", "--out", str(out),
            "--config", str(config), "--no-progress", "--device", "cpu"]  # 12 episodes
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(repo)}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": repo, "env": env}
    proc = subprocess.Popen(argv, **quiet)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(read_results(out / RESULTS_FILE)) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 2 <= len(read_results(out / RESULTS_FILE)) < 12
    subprocess.run(argv, check=True, timeout=600, **quiet)
    keys = Counter(json.loads(line)["key"] for line in (out / RESULTS_FILE).read_bytes().splitlines())
    assert len(keys) == 12 and set(keys.values()) == {1}


def test_envs_per_worker_is_checked_and_enters_the_run_setup(tmp_path: Path, capsys) -> None:
    from eval_libero.cli import main

    config = tmp_path / "c.yaml"
    config.write_text("env: {max_steps: 2}\n")
    argv = ["--policy", "scripted", "--methods", "cl", "--P", "0", "--tasks", "0", "--episodes", "1",
            "--config", str(config), "--no-progress"]
    with pytest.raises(SystemExit) as info:
        main([*argv, "--envs-per-worker", "0", "--out", str(tmp_path / "bad")])
    assert info.value.code == 2 and "--envs-per-worker: must be >= 1, got 0" in capsys.readouterr().err
    out = str(tmp_path / "run")
    assert main([*argv, "--envs-per-worker", "2", "--out", out]) == 0
    with pytest.raises(SystemExit):  # resuming at another N would mix roundings: refused
        main([*argv, "--envs-per-worker", "1", "--out", out])
    assert "run.envs_per_worker: 2 -> '(absent)'" in capsys.readouterr().err


@pytest.mark.slow
def test_guided_rows_refill_one_at_a_time_and_give_the_records_of_synchronous_waves(
    checkpoint: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """sg+ac at N = 4 with episodes ending at steps 3 and 8: a handle with reset(rows=...) refills a freed row at
    once (its next episode starts while the other rows run) and gives the records of the wave-based run."""
    import eval_libero.run.loop as batched

    _end_task_1_early(monkeypatch)
    source = LeRobotSource(str(checkpoint), device="cpu")
    settings = EnvSettings(max_steps=8)
    episodes = plan_episodes(_specs("sg+ac"), [0.0], [1, 0], 3, [7])  # 6 episodes, 3 end at step 3
    events: list[tuple[str, int]] = []
    admit, step = EpisodeLoop.admit, EpisodeLoop.step

    def logged_admit(self: EpisodeLoop, episode: Any) -> None:
        events.append(("admit", self.running))
        admit(self, episode)

    def logged_step(self: EpisodeLoop) -> list[dict[str, Any]]:
        events.append(("step", self.running))
        return step(self)

    monkeypatch.setattr(EpisodeLoop, "admit", logged_admit)
    monkeypatch.setattr(EpisodeLoop, "step", logged_step)

    def run(refill: bool) -> tuple[dict[str, dict[str, Any]], bool]:
        events.clear()
        monkeypatch.setattr(batched, "resets_rows", lambda handle: refill)  # False: synchronous waves
        records = list(run_loop(episodes, source, settings, n=4))
        assert all(r["error"] is None for r in records), [r.get("traceback") for r in records if r["error"]]
        # an episode admitted right after a step while other rows still run joined a running wave
        pairs = zip(events[:-1], events[1:], strict=True)
        joined = any(e[0] == "admit" and e[1] > 0 and prev[0] == "step" for prev, e in pairs)
        return _comparable(records), joined

    refilled, joined = run(refill=True)
    assert joined  # a row started its next episode before the others finished
    waves, joined = run(refill=False)
    assert not joined  # synchronous waves: rows join only when the wave has drained
    # A refilled episode takes the freed row (row 3 here) where its wave would put it on row 0; a batched UNet
    # pass rounds a row's float32 numbers differently at another position (about 1 ulp; its content and the
    # other rows' content do not matter), so AC's similarities may differ in their last bits: everything else,
    # AC's decisions included, is equal.
    assert sorted(refilled) == sorted(waves) and len(refilled) == len(episodes)
    for key, record in refilled.items():
        other = waves[key]
        # denoiser_evals: a call's evaluations are shared equally by its rows, and a guided call with fresh rows
        # (no past: they run unguided) costs what its mix of rows costs, which differs between refilling and waves
        same = ("trace", "denoiser_evals")
        assert {k: v for k, v in record.items() if k not in same} == {k: v for k, v in other.items() if k not in same}
        assert record["trace"]["replanned"] == other["trace"]["replanned"]
        for a, b in zip(record["trace"]["similarity"], other["trace"]["similarity"], strict=True):
            assert (a is None and b is None) or abs(a - b) <= 1e-5, (key, a, b)


@pytest.mark.slow
def test_a_probed_ac_row_gets_its_own_probed_call_beside_batched_rows(checkpoint: Path) -> None:
    """AC with a probe (τ = −1: every probe agrees) and CL in one N = 4 loop: the probed rows stop after one
    denoising step per keep, the CL rows evaluate every step; each row's compute is in its record."""
    source = LeRobotSource(str(checkpoint), device="cpu")
    settings = EnvSettings(max_steps=6)
    specs = [method_spec("ac", {"tau": -1.0, "probe": 1, "blend": None, "period": 1}), method_spec("cl")]
    episodes = plan_episodes(specs, [0.0], [0], 2, [7])  # ac, cl, ac, cl: mixed in one wave
    records = list(run_loop(episodes, source, settings, n=4))
    assert all(r["error"] is None for r in records), [r.get("traceback") for r in records]
    steps = source.load()[0].config.num_inference_steps
    for r in records:
        if r["method"] == "cl":
            assert r["denoiser_evals"] == steps * r["steps"]
        else:  # the first call samples fully (no plan yet); every later one stops after its first step
            assert r["replans"] == 1 and r["denoiser_evals"] == steps + (r["steps"] - 1)


@pytest.mark.slow
def test_a_guided_call_counts_its_stacked_rows_and_autoguidance_its_weak_model(checkpoint: Path) -> None:
    """Denoiser evaluations of guided rows: the first SG call has no past and runs unguided (``steps``), every later
    one runs the stacked [current; past] pass (2 · ``steps`` per row); AutoGuidance runs its own and the weak
    model's UNet at every step (2 · ``steps`` from the first call); CL beside them ``steps`` per call."""
    source = LeRobotSource(str(checkpoint), device="cpu")
    settings = EnvSettings(max_steps=5)
    specs = [method_spec("sg"), method_spec("ag", {"weak_checkpoint": str(checkpoint)}), method_spec("cl")]
    episodes = plan_episodes(specs, [0.0], [0], 1, [7])
    records = list(run_loop(episodes, source, settings, n=1))
    assert all(r["error"] is None for r in records), [r.get("traceback") for r in records]
    steps = source.load()[0].config.num_inference_steps
    evals = {r["method"]: (r["denoiser_evals"], r["model_calls"]) for r in records}
    calls = evals["cl"][1]
    assert calls == settings.max_steps and {m: c for m, (_, c) in evals.items()} == dict.fromkeys(evals, calls)
    assert evals["cl"][0] == steps * calls
    assert evals["sg"][0] == steps + 2 * steps * (calls - 1)
    assert evals["ag"][0] == 2 * steps * calls
