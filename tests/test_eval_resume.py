"""Resuming: a run killed with SIGKILL and rerun holds every episode exactly once; workers do not change results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eval_libero.run.records import RESULTS_FILE, ResultsFileWarning, read_results
from eval_libero.run.records import repair_tail as _repair_tail

REPO = Path(__file__).resolve().parents[1]
_VOLATILE = ("wall_s", "latency_p50_ms", "latency_p95_ms", "traceback")


def _argv(out: Path, config: Path, policy: str, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "eval_libero.cli", "--policy", policy, "--tasks", "0", "--out", str(out),
        "--config", str(config), "--no-progress", *extra,
    ]


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "short.yaml"
    path.write_text("env: {max_steps: 25}\n")
    return path


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO)}


def _line(key: str) -> bytes:
    record = {"key": key, "method": "cl", "params": {}, "P": 0.0, "task": 0, "init": 0, "seed": 1, "success": True,
              "steps": 3, "model_calls": 3, "replans": 3, "error": None}
    return json.dumps(record).encode() + b"\n"


def test_truncated_last_line_is_ignored_and_repaired(tmp_path: Path) -> None:
    path = tmp_path / RESULTS_FILE
    path.write_bytes(_line("a") + _line("b")[:20])
    with pytest.warns(ResultsFileWarning, match=":2: skipped"):
        assert [r["key"] for r in read_results(path)] == ["a"]
    _repair_tail(path)
    assert path.read_bytes() == _line("a")


@pytest.mark.slow
def test_sigkill_mid_run_then_rerun_gives_each_episode_once(tmp_path: Path) -> None:
    out, config = tmp_path / "run", _config(tmp_path)
    constant = "py:eval_libero.constant_policy:make_policy"  # no look-ahead: short episodes
    argv = _argv(out, config, constant, "--methods", "cl", "ac", "--P", "0", "2", "--episodes", "2")  # 8 episodes
    proc = subprocess.Popen(argv, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = out / RESULTS_FILE
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and (not results.exists() or len(read_results(results)) < 2):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = len(read_results(results))
    assert 2 <= partial < 8
    subprocess.run(argv, cwd=REPO, env=_env(), check=True, timeout=600,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    keys = [r["key"] for r in read_results(results)]
    assert len(keys) == 8 and len(set(keys)) == 8
    lines = results.read_bytes().splitlines()
    assert len(lines) == 8 and all(json.loads(line) for line in lines)


@pytest.mark.slow
def test_results_identical_for_one_and_two_workers(tmp_path: Path) -> None:
    config = _config(tmp_path)
    runs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        flags = ("--methods", "cl", "--P", "3", "--episodes", "2", "--workers", str(workers))
        argv = _argv(out, config, "scripted", *flags)
        subprocess.run(argv, cwd=REPO, env=_env(), check=True, timeout=600,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        records = read_results(out / RESULTS_FILE)
        runs[workers] = {r["key"]: {k: v for k, v in r.items() if k not in _VOLATILE} for r in records}
    assert len(runs[1]) == 2
    assert runs[1] == runs[2]
