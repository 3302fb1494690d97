#!/usr/bin/env python
"""Do ``vla-eval run`` and ``sgac-eval`` give the same outcomes? The same policy, methods and init states, both.

For each method, ``sgac-eval`` runs the development init states ``0 … episodes−1`` of one task at plate speed P
(one worker, the paused world), and ``vla-eval run --no-docker`` runs the same episodes in sync mode against
:class:`eval_libero.vla_eval.server.SGACModelServer` (started here on a free 127.0.0.1 port, one per method) with
:class:`eval_libero.vla_eval.benchmark.MovingTargetBenchmark`. Episodes are matched by (method, init); an episode
*agrees* when its success and its step count are the same on both sides. Prints one Markdown table (per method:
episodes, agreeing episodes, success on each side, wall time of each side) and the episodes that differ::

    .venv/bin/python scripts/vla_eval_agreement.py --methods ol sg+ac --P 1 --task 0 --episodes 5 --out runs/agree

Both sides run in subprocesses of this checkout (``PYTHONPATH`` = the repository), one after the other (per
method: sgac-eval, then vla-eval), with
``OMP_NUM_THREADS=1``. Wall times include each side's start-up (``sgac-eval``: its process; vla-eval: the model
server's start and the ``vla-eval run`` process).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DEV_INITS = 10
"""The development init states 0-9 (the reporting ranges are never used here)."""


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
            "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_sgac_eval(args: argparse.Namespace, method: str, out: Path) -> tuple[dict[int, dict[str, Any]], float]:
    """sgac-eval's records of ``method`` by init, and its wall time (s)."""
    cmd = [sys.executable, "-m", "eval_libero.cli", "--policy", args.policy, "--methods", method,
           "--P", str(args.P), "--tasks", str(args.task), "--episodes", str(args.episodes), "--first-init", "0",
           "--seeds", str(args.seed), "--workers", "1", "--out", str(out)]
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with (out.parent / f"{out.name}.log").open("wb") as log:
        subprocess.run(cmd, cwd=REPO, env=_env(), check=True, stdout=log, stderr=log)
    wall = time.perf_counter() - start
    records = {}
    for line in (out / "results.jsonl").read_text(encoding="utf-8").splitlines():
        r = json.loads(line)
        records[int(r["init"])] = r
    return records, wall


def _wait_healthy(port: int, server: subprocess.Popen[bytes], timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the model server exited with {server.returncode} before it was ready")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as reply:
                if reply.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise RuntimeError(f"the model server on port {port} was not ready after {timeout:g} s")


def run_vla_eval(args: argparse.Namespace, method: str, out: Path) -> tuple[dict[int, dict[str, Any]], float]:
    """vla-eval's episodes of ``method`` by init, and the wall time (s) of its server start and run."""
    import yaml

    out.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    config = {
        "server": {"url": f"ws://127.0.0.1:{port}", "timeout": 300.0},
        "output_dir": str(out),
        "render": "cpu",
        "benchmarks": [{
            "benchmark": "eval_libero.vla_eval.benchmark:MovingTargetBenchmark",
            "subname": method.replace("+", "_"),
            "episodes_per_task": args.episodes,
            "params": {"benchmark": "libero_spatial", "P": float(args.P), "seed": args.seed, "first_init": 0,
                       "tasks": [args.task]},
        }],
    }
    path = out / "config.yaml"
    path.write_text(yaml.safe_dump(config), encoding="utf-8")
    start = time.perf_counter()
    with (out / "server.log").open("wb") as log:
        server = subprocess.Popen(
            [sys.executable, "-m", "eval_libero.vla_eval.server", "--host", "127.0.0.1", "--port", str(port),
             "--args.policy", args.policy, "--args.method", method], cwd=REPO, env=_env(), stdout=log, stderr=log)
        try:
            _wait_healthy(port, server)
            with (out / "run.log").open("wb") as run_log:
                subprocess.run([sys.executable, "-m", "vla_eval.cli.main", "run", "--no-docker", "-c", str(path)],
                               cwd=REPO, env=_env(), check=True, stdout=run_log, stderr=run_log)
        finally:
            server.terminate()
            server.wait(30)
    wall = time.perf_counter() - start
    (aggregate,) = sorted(out.glob("*_aggregate.json"))
    body = json.loads(aggregate.read_text(encoding="utf-8"))
    episodes = {}
    for task in body["tasks"]:
        for e in task["episodes"]:
            metrics = e.get("metrics") or {}
            episodes[int(metrics.get("init", e["episode_id"]))] = e
    return episodes, wall


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=["ol", "sg+ac"], help="methods (default: ol sg+ac)")
    parser.add_argument("--P", type=float, default=1.0, help="plate speed, cm/s (default 1)")
    parser.add_argument("--task", type=int, default=0, help="LIBERO-Spatial task (default 0)")
    parser.add_argument("--episodes", type=int, default=5, help=f"init states 0 … episodes−1 (<= {DEV_INITS})")
    parser.add_argument("--seed", type=int, default=7, help="base seed (default 7)")
    parser.add_argument("--policy", default="default", help="built-in policy or checkpoint (default: default)")
    parser.add_argument("--out", default="runs/vla_eval_agreement", help="output folder")
    args = parser.parse_args(argv)
    if not 1 <= args.episodes <= DEV_INITS:
        parser.error(f"--episodes: the development init states are 0-{DEV_INITS - 1}; give 1-{DEV_INITS}, "
                     f"got {args.episodes}")
    out = Path(args.out).resolve()
    if out.exists() and any(out.iterdir()):
        parser.error(f"--out {out}: not empty (each run needs a fresh folder)")

    rows, differ = [], []
    for method in args.methods:
        folder = method.replace("+", "_")
        records, sgac_wall = run_sgac_eval(args, method, out / "sgac_eval" / folder)
        episodes, vla_wall = run_vla_eval(args, method, out / "vla_eval" / folder)
        agree, s_succ, v_succ = 0, 0, 0
        for init in range(args.episodes):
            r, e = records[init], episodes.get(init)
            s_ok = bool(r["success"]) and r.get("error") is None
            v_ok = e is not None and bool((e.get("metrics") or {}).get("success")) and not e.get("failure_reason")
            s_succ += s_ok
            v_succ += v_ok
            same = e is not None and s_ok == v_ok and int(r["steps"]) == int(e["steps"])
            agree += same
            if not same:
                differ.append(f"{method} init {init}: sgac-eval success={s_ok} steps={r['steps']} error={r['error']}; "
                              f"vla-eval " + ("missing" if e is None else
                                              f"success={v_ok} steps={e['steps']} "
                                              f"failure={e.get('failure_reason')}"))
        rows.append((method, args.episodes, agree, s_succ, v_succ, sgac_wall, vla_wall))
    print(f"task {args.task}, P = {args.P:g} cm/s, init states 0-{args.episodes - 1}, base seed {args.seed}, "
          f"policy {args.policy}")
    print()
    print("| method | episodes | agree | success sgac-eval | success vla-eval | wall sgac-eval (s) "
          "| wall vla-eval (s) |")
    print("|---|---|---|---|---|---|---|")
    for method, n, agree, s, v, s_wall, v_wall in rows:
        print(f"| {method} | {n} | {agree} | {s}/{n} | {v}/{n} | {s_wall:.0f} | {v_wall:.0f} |")
    print()
    print("episodes that differ: " + ("none" if not differ else ""))
    for line in differ:
        print(f"  {line}")
    return 0 if not differ else 1


if __name__ == "__main__":
    sys.exit(main())
