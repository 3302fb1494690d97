"""The Ray backend (``sgac-eval --backend ray``): same records as the local backend, worker deaths survived.

One local Ray (2 CPUs, loopback) serves the whole module. Killing a worker mid-item is made deterministic:
the first item (or policy call) past a chosen point claims a marker file, writes its process id there and
waits; a thread of the test then kills exactly that process with ``os.kill`` after checking that the pid is
one the scheduler got from its actors.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from torch import Tensor

from eval_libero.cli import main
from eval_libero.methods import method_spec
from eval_libero.policies import EpisodePolicy, ScriptedSource
from eval_libero.run.planning import EnvSettings, plan_episodes
from eval_libero.run.ray_backend import (
    RayOptions,
    RaySweepStats,
    lost_record,
    ray_session,
    run_episodes_ray,
    schedule_on_ray,
)
from eval_libero.run.records import RESULTS_FILE, read_results
from eval_libero.run.runner import run_episodes
from eval_libero.sim.env import LiberoSpatialEnv

pytestmark = pytest.mark.serial  # a local Ray cluster wants the machine's cores (scripts/run_tests.sh)

_WAIT_FOR_KILL_S = 300.0  # a deadline, not a sleep: Ray start-up on a loaded 2-core box took over 60 s
_VOLATILE_FIELDS = ("wall_s", "latency_p50_ms", "latency_p95_ms", "setup", "platform", "attempt")
"""Record fields measured in wall time: they differ between any two runs."""


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    """A private local Ray with 2 CPUs, started the way the backend starts one, shared by this module."""
    with ray_session(RayOptions(num_workers=2, num_cpus_per_worker=1.0)) as ray:
        yield ray


# ---------------------------------------------------------------------------------------------- kill helpers
def _claim(marker_dir: str, label: str = "") -> bool:
    """True for exactly one caller across all processes: the one creating ``claimed`` (holding ``label``)."""
    try:
        fd = os.open(os.path.join(marker_dir, "claimed"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    os.write(fd, label.encode())
    os.close(fd)
    return True


def _publish_pid_and_wait(marker_dir: str) -> None:
    """Write this process's pid for the test's killer, then wait for the kill (raise if it never comes)."""
    tmp = os.path.join(marker_dir, "pid.tmp")
    Path(tmp).write_text(str(os.getpid()), encoding="utf-8")
    os.replace(tmp, os.path.join(marker_dir, "pid"))
    deadline = time.monotonic() + _WAIT_FOR_KILL_S
    while time.monotonic() < deadline:
        time.sleep(0.05)
    raise RuntimeError("this worker was to be killed by the test and was not")


class _Killer(threading.Thread):
    """Waits for a published pid and SIGKILLs it once it is one of the scheduler's worker pids."""

    def __init__(self, marker_dir: Path, stats: RaySweepStats) -> None:
        super().__init__(daemon=True)
        self.marker_dir = marker_dir
        self.stats = stats
        self.killed: int | None = None
        self.problem: str | None = None

    def run(self) -> None:
        deadline = time.monotonic() + _WAIT_FOR_KILL_S
        pid_file = self.marker_dir / "pid"
        while time.monotonic() < deadline:
            if pid_file.is_file():
                pid = int(pid_file.read_text(encoding="utf-8"))
                if pid in self.stats.worker_pids:
                    os.kill(pid, signal.SIGKILL)
                    self.killed = pid
                    return
            time.sleep(0.05)
        self.problem = (
            f"no worker pid to kill appeared in {_WAIT_FOR_KILL_S:g} s (pids: {self.stats.worker_pids})"
        )


# ---------------------------------------------------------------------------------------------- cheap items
def _new_state() -> dict[str, int]:
    return {"pid": os.getpid()}


def _square_or_block(state: dict[str, int], item: tuple[int, str]) -> tuple[int, int]:
    """``item`` = (x, marker_dir) → (x², pid) after a short pause; the first item >= 2 to claim the marker
    blocks until it is killed."""
    x, marker_dir = item
    time.sleep(0.2)
    if x >= 2 and _claim(marker_dir, str(x)):
        _publish_pid_and_wait(marker_dir)
    return x * x, state["pid"]


def _exit_on_three(state: dict[str, int], x: int) -> int:
    """Kills its own worker process on item 3 (every attempt), squares the others."""
    if x == 3:
        os._exit(1)
    return x * x


def _raise_on_one(state: dict[str, int], x: int) -> int:
    if x == 1:
        raise ArithmeticError(f"item {x} is bad")
    return x


def _broken_state() -> dict[str, int]:
    raise OSError("no simulator on this node")


def _visible_gpus(state: dict[str, int], item: int) -> str | None:
    return os.environ.get("CUDA_VISIBLE_DEVICES")


def _lost(item: Any, message: str) -> str:
    return f"lost: {message}"


def test_scheduler_survives_a_killed_worker_and_yields_each_item_once(local_ray: Any, tmp_path: Path) -> None:
    stats = RaySweepStats()
    killer = _Killer(tmp_path, stats)
    killer.start()
    items = [(x, str(tmp_path)) for x in range(6)]
    options = RayOptions(num_workers=2, max_retries=2)
    out = list(schedule_on_ray(items, _new_state, _square_or_block, options, lost_result=_lost, stats=stats))
    killer.join(timeout=5)
    assert killer.problem is None
    assert killer.killed is not None and killer.killed in stats.worker_pids
    assert sorted(item for item, _ in out) == items  # every item exactly once
    assert {item[0]: square for item, (square, _) in out} == {x: x * x for x in range(6)}
    interrupted = int((tmp_path / "claimed").read_text(encoding="utf-8"))
    ran_on = {item[0]: pid for item, (_, pid) in out}
    assert ran_on[interrupted] != killer.killed  # the interrupted item ran again on another worker
    assert (stats.worker_deaths, stats.retries, stats.lost, stats.completed) == (1, 1, 0, 6)


def test_scheduler_records_an_item_lost_after_max_retries(local_ray: Any) -> None:
    stats = RaySweepStats()
    options = RayOptions(num_workers=2, max_retries=1)
    items = list(range(5))
    out = dict(schedule_on_ray(items, _new_state, _exit_on_three, options, lost_result=_lost, stats=stats))
    assert sorted(out) == [0, 1, 2, 3, 4]
    assert [out[x] for x in (0, 1, 2, 4)] == [0, 1, 4, 16]
    assert out[3].startswith("lost: the Ray worker running this episode died 2 time(s)")
    assert (stats.worker_deaths, stats.retries, stats.lost) == (2, 1, 1)


def test_scheduler_reraises_an_error_raised_by_an_item(local_ray: Any) -> None:
    with pytest.raises(ArithmeticError, match="item 1 is bad"):
        options = RayOptions(num_workers=1)
        list(schedule_on_ray([0, 1, 2], _new_state, _raise_on_one, options, lost_result=_lost))


def test_scheduler_names_the_cause_when_workers_cannot_start(local_ray: Any) -> None:
    options = RayOptions(num_workers=2, max_retries=0)
    with pytest.raises(RuntimeError, match="no simulator on this node"):
        list(schedule_on_ray([0, 1, 2], _broken_state, _raise_on_one, options, lost_result=_lost))


def test_workers_without_a_gpu_reservation_see_no_gpu(local_ray: Any) -> None:
    options = RayOptions(num_workers=2, num_gpus_per_worker=0.0)
    assert [seen for _, seen in schedule_on_ray([0, 1], _new_state, _visible_gpus, options, _lost)] == [
        "",
        "",
    ]


@pytest.mark.parametrize(
    ("field", "value"), [("num_gpus_per_worker", 1.0), ("num_cpus_per_worker", 3.0)], ids=["gpus", "cpus"]
)
def test_scheduler_refuses_workers_larger_than_the_cluster(local_ray: Any, field: str, value: float) -> None:
    options = RayOptions(num_workers=1, **{field: value})
    with pytest.raises(ValueError, match=rf"{field}={value:g} but the Ray cluster has"):
        list(schedule_on_ray([0], _new_state, _raise_on_one, options, lost_result=_lost))


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"num_workers": 0}, "num_workers"),
        ({"num_workers": 1.5}, "num_workers"),
        ({"num_cpus_per_worker": 0}, "num_cpus_per_worker"),
        ({"num_cpus_per_worker": float("nan")}, "num_cpus_per_worker"),
        ({"num_gpus_per_worker": -0.5}, "num_gpus_per_worker"),
        ({"max_retries": -1}, "max_retries"),
        ({"address": " "}, "address"),
    ],
)
def test_options_name_the_bad_value(kwargs: dict[str, Any], named: str) -> None:
    with pytest.raises(ValueError, match=named):
        RayOptions(**kwargs)


# -------------------------------------------------------------------------------------- ray stays optional
_WITHOUT_RAY = """
import sys
sys.modules["ray"] = None  # any `import ray` now raises ImportError
import sgac_vla, eval_libero.cli, eval_libero.run.runner, eval_libero.run.ray_backend
from eval_libero.run.ray_backend import RayOptions, ray_session
try:
    with ray_session(RayOptions()):
        pass
except ImportError as exc:
    print("IMPORT-ERROR:", exc)
"""


def test_core_and_local_backend_import_without_ray() -> None:
    proc = subprocess.run([sys.executable, "-c", _WITHOUT_RAY], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "IMPORT-ERROR:" in proc.stdout and "sgac-vla[ray]" in proc.stdout


def test_local_backend_does_not_import_ray() -> None:
    code = "import sys, eval_libero.cli, eval_libero.run.ray_backend; print('ray' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"


# ---------------------------------------------------------------------------------------------- LIBERO sweep
class _KillablePolicy(EpisodePolicy):
    """The scripted expert; the first policy call at step >= 5 of any episode (one claim across all workers)
    publishes its pid and waits to be killed — a worker death in the middle of an episode."""

    def __init__(self, inner: EpisodePolicy, marker_dir: str) -> None:
        self.inner = inner
        self.marker_dir = marker_dir
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0
        self.inner.reset()

    def observe(self, obs: Mapping[str, Any]) -> None:
        self.inner.observe(obs)

    def __call__(self, obs: Mapping[str, Any]) -> Tensor:
        self.calls += 1
        if self.calls >= 5 and _claim(self.marker_dir):
            _publish_pid_and_wait(self.marker_dir)
        return self.inner(obs)


@dataclass(frozen=True)
class _KillableScriptedSource(ScriptedSource):
    marker_dir: str = ""

    def bind(self, env: LiberoSpatialEnv) -> EpisodePolicy:
        return _KillablePolicy(super().bind(env), self.marker_dir)


def _comparable(record: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in _VOLATILE_FIELDS}


def _keys_in_file(out: Path) -> Counter[str]:
    lines = (out / RESULTS_FILE).read_text(encoding="utf-8").splitlines()
    return Counter(json.loads(line)["key"] for line in lines)


@pytest.mark.slow
def test_ray_sweep_equals_local_backend_and_survives_a_killed_worker(local_ray: Any, tmp_path: Path) -> None:
    """2 Ray workers, 4 scripted closed-loop episodes (P ∈ {0, 2} cm/s × 2 init states of task 0); one worker
    is SIGKILLed mid-episode. Each episode is in results.jsonl exactly once and equals the local backend's."""
    settings = EnvSettings()
    episodes = plan_episodes([method_spec("cl")], [0.0, 2.0], [0], episodes=2, seeds=[7])
    local = run_episodes(episodes, ScriptedSource(), tmp_path / "local", settings=settings, progress=False)

    marker_dir = tmp_path / "marker"
    marker_dir.mkdir()
    stats = RaySweepStats()
    killer = _Killer(marker_dir, stats)
    killer.start()
    source = _KillableScriptedSource(marker_dir=str(marker_dir))
    options = RayOptions(num_workers=2, max_retries=2)
    distributed = run_episodes_ray(
        episodes, source, tmp_path / "ray", settings=settings, options=options, progress=False, stats=stats
    )
    killer.join(timeout=5)

    assert killer.problem is None
    assert killer.killed in stats.worker_pids
    assert (stats.worker_deaths, stats.retries, stats.lost) == (1, 1, 0)
    wanted = {e.key for e in episodes}
    assert _keys_in_file(tmp_path / "ray") == Counter(wanted)  # each episode recorded exactly once
    assert [r["key"] for r in distributed] == [e.key for e in episodes]
    assert all(r["error"] is None for r in distributed)
    assert [_comparable(r) for r in distributed] == [_comparable(r) for r in local]

    # resume: nothing left to run, nothing appended, the same records come back
    again = run_episodes_ray(episodes, source, tmp_path / "ray", settings=settings, options=options)
    assert _keys_in_file(tmp_path / "ray") == Counter(wanted)
    assert again == distributed


# ---------------------------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_cli_backend_ray_writes_results_and_table(local_ray: Any, tmp_path: Path, capsys: Any) -> None:
    config = tmp_path / "short.yaml"
    config.write_text("env: {max_steps: 20}\n", encoding="utf-8")
    out = tmp_path / "run"
    argv = ["--policy", "scripted", "--methods", "cl", "--P", "0", "--tasks", "0", "--episodes", "1"]
    ray_flags = ["--backend", "ray", "--workers", "2", "--num-cpus-per-worker", "1", "--max-retries", "1"]
    assert main([*argv, *ray_flags, "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    records = read_results(out / RESULTS_FILE)
    assert [(r["method"], r["P"], r["task"], r["init"], r["steps"], r["error"]) for r in records] == [
        ("cl", 0.0, 0, 0, 20, None)
    ]
    assert "| cl |" in (out / "summary.md").read_text(encoding="utf-8")
    assert (out / "success_vs_P.png").is_file()
    assert "| cl |" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--address", "auto"], "--address: only used with --backend ray"),
        (["--num-gpus-per-worker", "1"], "--num-gpus-per-worker: only used with --backend ray"),
        (["--backend", "ray", "--num-gpus-per-worker", "-1"], "num_gpus_per_worker must be >= 0, got -1.0"),
        (["--backend", "ray", "--num-cpus-per-worker", "0"], "num_cpus_per_worker must be > 0, got 0.0"),
        (["--backend", "ray", "--max-retries", "-2"], "max_retries must be an int >= 0, got -2"),
        (["--backend", "dask"], "invalid choice: 'dask'"),
    ],
)
def test_cli_rejects_bad_backend_flags_before_any_episode(
    tmp_path: Path, capsys: Any, flags: list[str], message: str
) -> None:
    argv = ["--policy", "scripted", "--methods", "cl", "--P", "0", "--tasks", "0", "--episodes", "1"]
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, *flags, "--out", str(tmp_path / "run"), "--no-progress"])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_lost_episode_is_recorded_as_a_failure_with_the_runner_fields() -> None:
    (episode,) = plan_episodes([method_spec("cl")], [2.0], [3], episodes=1, seeds=[7])
    message = "the Ray worker running this episode died 3 time(s); last: ActorDiedError: gone"
    record = lost_record(episode, message)
    assert record["error"] == f"WorkerLostError: {message}"
    assert (record["key"], record["task"], record["P"], record["seed"]) == (episode.key, 3, 2.0, episode.seed)
    assert (record["success"], record["steps"], record["model_calls"], record["replans"]) == (False, 0, 0, 0)
    assert {"params", "init", "wall_s", "latency_p50_ms", "latency_p95_ms"} <= set(record)


def test_scheduler_with_two_items_per_actor_survives_a_killed_worker(local_ray: Any, tmp_path: Path) -> None:
    """Actors run two items at a time (threads); killing one loses both of its items, which run again."""
    stats = RaySweepStats()
    killer = _Killer(tmp_path, stats)
    killer.start()
    items = [(x, str(tmp_path)) for x in range(6)]
    options = RayOptions(num_workers=2, max_retries=2)
    out = list(
        schedule_on_ray(items, _new_state, _square_or_block, options, lost_result=_lost, stats=stats, concurrency=2)
    )
    killer.join(timeout=5)
    assert killer.problem is None and killer.killed in stats.worker_pids
    assert sorted(item for item, _ in out) == items  # every item exactly once
    assert {item[0]: square for item, (square, _) in out} == {x: x * x for x in range(6)}
    assert stats.worker_deaths == 1 and stats.lost == 0 and stats.completed == 6 and stats.retries >= 1


@pytest.mark.slow
def test_ray_actors_holding_two_envs_give_the_local_records(local_ray: Any, tmp_path: Path) -> None:
    settings = EnvSettings(max_steps=20)
    episodes = plan_episodes([method_spec("cl"), method_spec("ol")], [0.0, 2.0], [0], episodes=1, seeds=[7])
    local = run_episodes(episodes, ScriptedSource(), tmp_path / "local", settings=settings, progress=False)
    options = RayOptions(num_workers=2)
    distributed = run_episodes_ray(
        episodes, ScriptedSource(), tmp_path / "ray", settings=settings, options=options, progress=False,
        envs_per_worker=2,
    )
    assert _keys_in_file(tmp_path / "ray") == Counter(e.key for e in episodes)
    assert all(r.pop("envs_per_worker") == 2 for r in distributed)
    assert [_comparable(r) for r in distributed] == [_comparable(r) for r in local]
