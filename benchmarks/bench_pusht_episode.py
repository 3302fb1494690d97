"""CPU time of a Push-T episode per 100 control steps: the bare simulator against the harness's open loop.

Side by side in one process, on the same reset seeds (development states 0–9, P = 0 and the move perturbation
P = 1): *env*: :class:`~eval_libero.benchmarks.pusht.env.PushTEnv` stepped with a fixed target (pymunk physics,
coverage and DP's keypoint observation, nothing else); *harness OL*: one
:meth:`eval_libero.run.loop.EpisodeLoop.run_one` of the built-in Push-T policy (``--policy pusht``) with open loop
(h = 8) at DDIM-10 (the checkpoint's sampler) and at DDIM-30 (the paper's), the policy's calls, the executor and the
record included. CPU time is ``time.process_time`` (the process's own, so another job on the machine does not
count); the target is ≤ 1 s of CPU per 100 control steps for OL.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pusht_episode.py
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from eval_libero.benchmarks.pusht.env import PushTEnv
from eval_libero.methods import method_spec
from eval_libero.policies import resolve_policy
from eval_libero.run.loop import EpisodeLoop
from eval_libero.run.planning import EnvSettings, Episode

SEEDS = tuple(range(10))


def env_cpu(level: float) -> tuple[float, int]:
    """CPU seconds and control steps of the bare env, one episode per seed, towards a fixed target (300 / 400 steps)."""
    env = PushTEnv(perturbation=f"move:{level}" if level > 0 else None)
    steps = 0
    start = time.process_time()
    for seed in SEEDS:
        env.reset(seed)
        target = np.array([256.0, 256.0])
        while not env.done:
            env.step(target)
            steps += 1
    return time.process_time() - start, steps


def harness_cpu(ddim: int, level: float) -> tuple[float, int]:
    """CPU seconds and control steps of harness OL episodes of the built-in Push-T policy at DDIM-``ddim``."""
    source = resolve_policy("pusht", num_inference_steps=ddim)
    settings = EnvSettings(convention=source.convention, benchmark="pusht")
    loop = EpisodeLoop(source, settings, 1)
    spec = method_spec("ol", None, n_action_steps=source.n_action_steps())
    try:
        loop.run_one(Episode(spec, level, 0, 0, 1))  # load the model and build the env outside the timed region
        steps = 0
        start = time.process_time()
        for seed in SEEDS:
            record = loop.run_one(Episode(spec, level, 0, seed, 1000 + seed))
            assert record["error"] is None, record.get("traceback")
            steps += record["steps"]
        return time.process_time() - start, steps
    finally:
        loop.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_pusht_episode.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for level in (0.0, 1.0):
        cpu, steps = env_cpu(level)
        rows.append({"variant": "env (fixed target)", "P": level, "cpu_s": cpu, "steps": steps})
        for ddim in (10, 30):
            cpu, steps = harness_cpu(ddim, level)
            rows.append({"variant": f"harness OL h=8, DDIM-{ddim}", "P": level, "cpu_s": cpu, "steps": steps})
    print("| variant | P (px/step) | control steps | CPU s | CPU s per 100 steps | × env |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        row["cpu_s_per_100_steps"] = 100 * row["cpu_s"] / row["steps"]
        env = next(r for r in rows if r["P"] == row["P"] and r["variant"].startswith("env"))
        row["ratio_to_env"] = row["cpu_s_per_100_steps"] / env["cpu_s_per_100_steps"]
        print(f"| {row['variant']} | {row['P']:g} | {row['steps']} | {row['cpu_s']:.2f} | "
              f"{row['cpu_s_per_100_steps']:.3f} | {row['ratio_to_env']:.1f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"threads": args.threads, "seeds": list(SEEDS), "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
