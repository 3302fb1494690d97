"""vla-eval's own runner against the harness's server and benchmark, on 127.0.0.1.

The model server (:class:`~eval_libero.vla_eval.server.SGACModelServer`) runs in this process on a free port
(vla-eval's ``serve_async`` in a thread); ``vla-eval run --no-docker -c <config>`` runs as a subprocess
(``python -m vla_eval.cli.main``, this checkout first on its path) and writes vla-eval's result JSON and step rows,
which the tests read. Episodes are short (``--benchmark-field max_steps=...``). What they pin:

* sync mode, the built-in LIBERO policy under ``sg+ac`` on two moving-LIBERO episodes: both run, their seeds are
  ``sgac-eval``'s, and the first one's per-step world (hand–bowl and bowl–plate distances, gripper) and AC's
  replans equal those of the same episode run by the harness's own episode loop;
* live mode (the simulator on the wall clock at 20 Hz): the episode runs to its step limit with real-time metrics;
* Push-T under ``sg+ac`` with the built-in Push-T policy: coverage metrics in the result;
* bad values refused before any episode, naming the key: the benchmark's ``params.*`` (through ``vla-eval run``)
  and the server's ``args.*``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from eval_libero.core import episode_seed
from eval_libero.vla_eval.benchmark import MovingTargetBenchmark
from eval_libero.vla_eval.server import SGACModelServer, _server_argv

REPO = Path(__file__).resolve().parents[1]
BENCHMARK = "eval_libero.vla_eval.benchmark:MovingTargetBenchmark"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Served:
    """A model server on 127.0.0.1 in a daemon thread (vla-eval's ``serve_async``), stopped by :meth:`stop`."""

    def __init__(self, server: SGACModelServer) -> None:
        import anyio
        from vla_eval.model_servers.serve import serve_async

        self.port = _free_port()
        self._stop = threading.Event()
        self._up = threading.Event()

        async def run() -> None:
            async with anyio.create_task_group() as tg:
                await tg.start(serve_async, server, "127.0.0.1", self.port)
                self._up.set()
                while not self._stop.is_set():
                    await anyio.sleep(0.05)
                tg.cancel_scope.cancel()

        self._thread = threading.Thread(target=anyio.run, args=(run,), daemon=True, name="vla-eval-server")
        self._thread.start()
        if not self._up.wait(60):
            raise RuntimeError("the model server did not start")

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(30)


@pytest.fixture(scope="module")
def libero_server() -> Iterator[_Served]:
    served = _Served(SGACModelServer(policy="default", method="sg+ac", w=1.0))
    yield served
    served.stop()


def _config(tmp: Path, url: str, entry: dict[str, Any]) -> Path:
    config = {
        "server": {"url": url, "timeout": 120.0},
        "output_dir": str(tmp / "results"),
        "render": "cpu",
        "benchmarks": [{"benchmark": BENCHMARK, **entry}],
    }
    path = tmp / "config.yaml"
    path.write_text(yaml.safe_dump(config), encoding="utf-8")
    return path


def _vla_eval_run(config: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    return subprocess.run(
        [sys.executable, "-m", "vla_eval.cli.main", "run", "--no-docker", "-c", str(config), *extra],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout, check=False,
    )


def _aggregate(tmp: Path) -> dict[str, Any]:
    (path,) = sorted((tmp / "results").glob("*_aggregate.json"))
    return json.loads(path.read_text(encoding="utf-8"))


def _episodes(aggregate: dict[str, Any]) -> list[dict[str, Any]]:
    return [e for task in aggregate["tasks"] for e in task["episodes"]]


def _steps(tmp: Path, name: str) -> list[dict[str, Any]]:
    (path,) = sorted((tmp / "results" / "episodes").rglob(name))
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


def _harness_record(steps: int) -> dict[str, Any]:
    """The same episode (sg+ac, P = 1, task 0, init 0, base seed 7) through the harness's own loop."""
    from eval_libero.methods import method_spec
    from eval_libero.policies import resolve_policy
    from eval_libero.run.loop import run_loop
    from eval_libero.run.planning import EnvSettings, plan_episodes

    source = resolve_policy("default", quiet=True)
    spec = method_spec("sg+ac", {"w": 1.0}, source.n_action_steps())
    (episode,) = plan_episodes([spec], [1.0], [0], 1, [7])
    (record,) = list(run_loop([episode], source, EnvSettings(max_steps=steps)))
    return record


def test_sync_sg_ac_moving_libero_agrees_with_the_harness(libero_server: _Served, tmp_path: Path) -> None:
    steps = 16
    config = _config(tmp_path, libero_server.url, {"episodes_per_task": 1, "max_tasks": 1,
                                                    "params": {"benchmark": "libero_spatial", "P": 0.0}})
    # vla-eval's overrides: two episodes, the step limit, the plate speed
    run = _vla_eval_run(config, "--benchmark-field", "episodes_per_task=2", "--benchmark-field",
                        f"max_steps={steps}", "--param", "P=1.0")
    assert run.returncode == 0, run.stderr[-3000:]
    aggregate = _aggregate(tmp_path)
    assert aggregate["mode"] == "sync" and aggregate["num_errors"] == 0
    assert aggregate["config"]["params"]["P"] == 1.0
    episodes = sorted(_episodes(aggregate), key=lambda e: e["episode_id"])
    assert [e["episode_id"] for e in episodes] == [0, 1]
    for e in episodes:
        metrics = e["metrics"]
        assert e["steps"] == steps
        assert metrics["init"] == e["episode_id"]
        assert metrics["seed"] == episode_seed(7, 0, metrics["init"])
        assert 1 <= metrics["model_calls"] <= steps  # AC's shipped rule asks every 2nd step
    assert "mean_model_calls" in aggregate

    rows = _steps(tmp_path, "task0000_ep0000_*.jsonl")
    record = _harness_record(steps)
    assert record["error"] is None
    trace = record["trace"]
    assert len(rows) == len(trace["hand_bowl_mm"]) == steps
    for field in ("hand_bowl_mm", "bowl_plate_mm", "gripper", "replanned"):
        assert [r[field] for r in rows] == trace[field], field
    assert episodes[0]["metrics"]["model_calls"] == record["model_calls"]


@pytest.mark.serial
def test_live_mode_runs_on_the_wall_clock(libero_server: _Served, tmp_path: Path) -> None:
    config = _config(tmp_path, libero_server.url, {
        "mode": "live", "hz": 20.0, "pace": 1.0, "episodes_per_task": 1, "max_tasks": 1, "max_steps": 20,
        "params": {"benchmark": "libero_spatial", "P": 1.0, "idle": "still"},
    })
    run = _vla_eval_run(config)
    assert run.returncode == 0, run.stderr[-3000:]
    aggregate = _aggregate(tmp_path)
    assert aggregate["mode"] == "live" and aggregate["num_errors"] == 0
    (episode,) = _episodes(aggregate)
    assert episode["steps"] == 20
    assert episode["metrics"]["model_calls"] >= 1
    assert "Episode done: 20 steps" in run.stderr  # vla-eval's live runner's summary line


def test_pusht_moving_block(tmp_path: Path) -> None:
    served = _Served(SGACModelServer(policy="pusht", method="sg+ac"))
    try:
        config = _config(tmp_path, served.url, {
            "episodes_per_task": 1, "max_steps": 12, "params": {"benchmark": "pusht", "P": 1.0, "first_init": 3},
        })
        run = _vla_eval_run(config)
    finally:
        served.stop()
    assert run.returncode == 0, run.stderr[-3000:]
    aggregate = _aggregate(tmp_path)
    (episode,) = _episodes(aggregate)
    metrics = episode["metrics"]
    assert aggregate["num_errors"] == 0 and episode["steps"] == 12
    assert metrics["init"] == 3 and metrics["seed"] == episode_seed(7, 0, 3)
    assert 0.0 <= metrics["final_coverage"] <= metrics["max_coverage"] <= 1.0
    assert "mean_max_coverage" in aggregate
    rows = _steps(tmp_path, "task0000_ep0000_*.jsonl")
    assert len(rows) == 12 and all(len(r["action"]) == 2 and "coverage" in r for r in rows)


def test_bad_benchmark_param_fails_the_run_naming_the_key(libero_server: _Served, tmp_path: Path) -> None:
    config = _config(tmp_path, libero_server.url, {"episodes_per_task": 1, "params": {"benchmark": "libero_spatial"}})
    run = _vla_eval_run(config, "--param", "P=-1.0")
    assert run.returncode != 0
    assert "params.P" in run.stderr and "-1.0" in run.stderr
    assert not list((tmp_path / "results").glob("*_aggregate.json"))  # no episode ran


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"benchmark": "robocasa"}, "params.benchmark"),
        ({"P": float("nan")}, "params.P"),
        ({"P": 1e6}, "params.P"),
        ({"seed": -1}, "params.seed"),
        ({"tasks": [10]}, "params.tasks"),
        ({"benchmark": "pusht", "idle": "still"}, "params.idle"),
        ({"obs_mode": "rgb"}, "params.obs_mode"),
        ({"max_steps": 0}, "params.max_steps"),
        ({"render": "shiny"}, "params.render"),
        ({"convention": "nope"}, "params: "),
    ],
)
def test_benchmark_refuses_bad_params(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        MovingTargetBenchmark(**kwargs)


def test_benchmark_refuses_init_states_past_the_last() -> None:
    bench = MovingTargetBenchmark(first_init=49)
    assert bench.get_metadata()["max_episodes_per_task"] == 1
    with pytest.raises(ValueError, match="init state 50"):
        bench.reset({"task_index": 0, "episode_idx": 1, "name": "libero_spatial/task_0"})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"policy": "no/such/dir"}, "args.policy"),
        ({"policy": "scripted"}, "args.policy 'scripted'"),
        ({"method": "greedy"}, "args.method"),
        ({"w": -1.0}, "args.w"),
        ({"kind": "sideways"}, "args.kind"),
        ({"method": "ol", "w": 1.0}, "args.w"),
        ({"params": {"tau": 2.0}}, "args.params.tau"),
        ({"params": {"bogus": 1}}, "args.params.bogus"),
        ({"w": 1.0, "params": {"w": 2.0}}, "args.w and args.params.w"),
        ({"max_batch_size": 4}, "args.max_batch_size"),
    ],
)
def test_server_refuses_bad_args(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        SGACModelServer(**kwargs)


def test_server_config_lifts_port_and_host_out_of_args(tmp_path: Path) -> None:
    argv = _server_argv(["--config", str(REPO / "configs/vla_eval/server_libero.yaml"), "--port", "9"], tmp_path)
    assert argv[:4] == ["--host", "127.0.0.1", "--port", "8000"] and argv[-2:] == ["--port", "9"]
    rewritten = yaml.safe_load(Path(argv[argv.index("--config") + 1]).read_text(encoding="utf-8"))
    assert "port" not in rewritten["args"] and rewritten["args"]["method"] == "sg+ac"
    server = SGACModelServer(**rewritten["args"])  # the shipped config is valid
    assert server.spec.name == "sg+ac" and server.get_observation_params()["convention"] == "lowdim"


def test_the_server_listens_on_loopback_unless_a_host_is_named(tmp_path: Path) -> None:
    assert _server_argv(["--port", "9"], tmp_path)[:2] == ["--host", "127.0.0.1"]  # vla-eval's own default: 0.0.0.0
    assert "127.0.0.1" not in _server_argv(["--host", "0.0.0.0", "--port", "9"], tmp_path)
    assert "127.0.0.1" not in _server_argv(["--address", "10.0.0.2:9"], tmp_path)
