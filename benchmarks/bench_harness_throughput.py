"""Harness overhead: control steps per second of the raw LIBERO env vs the sgac-eval harness.

Both sides run the same task and init state for ``--steps`` control steps after LIBERO's reset, init state and 10
wait steps. *raw*: ``ControlEnv.step`` with a constant no-op action in a bare loop. *harness*: one
:meth:`eval_libero.run.loop.EpisodeLoop.run_one` with the constant-action plugin policy through the closed-loop executor
(observation building, policy call and latency timing, executor, success check, record), at P = 0 and at
P = 3 cm/s (moving plate). Repeats alternate raw and harness to share CPU conditions; the best (fastest)
repeat of each is compared, which is robust to other processes stealing the CPU. Target: harness ≥ 90 % of the
raw step rate.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_harness_throughput.py --json runs/bench_harness.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from eval_libero.methods import method_spec
from eval_libero.policies import PluginSource
from eval_libero.run.loop import EpisodeLoop
from eval_libero.run.planning import EnvSettings, Episode
from eval_libero.sim.tasks import NOOP_ACTION, NUM_WAIT_STEPS


def make_raw_env(task: int):  # noqa: ANN201 - LIBERO's ControlEnv
    """A bare LIBERO ControlEnv for ``task`` without cameras (built once, outside the timed region)."""
    from libero.libero import get_libero_path
    from libero.libero.envs.env_wrapper import ControlEnv

    from eval_libero.sim.tasks import _suite

    info = _suite().get_task(task)
    bddl = os.path.join(get_libero_path("bddl_files"), info.problem_folder, info.bddl_file)
    return ControlEnv(bddl_file_name=bddl, use_camera_obs=False, has_renderer=False, has_offscreen_renderer=False)


def raw_rate(env, task: int, init: int, steps: int) -> float:  # noqa: ANN001
    """Steps per second of a bare ControlEnv loop (reset, init state and wait steps inside the timed region)."""
    from eval_libero.sim.env import _init_states

    start = time.perf_counter()
    env.seed(0)
    env.reset()
    env.set_init_state(_init_states(task)[init])
    for _ in range(NUM_WAIT_STEPS):
        env.step(NOOP_ACTION)
    for _ in range(steps):
        env.step(NOOP_ACTION)
    return steps / (time.perf_counter() - start)


def harness_rate(loop: EpisodeLoop, task: int, init: int, level: float) -> float:
    """Steps per second of one harness episode (a constant policy never succeeds: it runs max_steps). The loop
    keeps the task's environment between episodes, so only the first repeat builds it (the best repeat counts)."""
    episode = Episode(method=method_spec("cl"), P=level, task=task, init=init, seed=0)
    record = loop.run_one(episode)
    if record["error"] is not None:
        raise RuntimeError(record["error"])
    return record["steps"] / record["wall_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--steps", type=int, default=220)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=Path, default=Path("runs/bench_harness_throughput.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    source = PluginSource("eval_libero.constant_policy", "make_policy")
    loop = EpisodeLoop(source, EnvSettings(max_steps=args.steps))
    raw_env = make_raw_env(args.task)
    raw, static, moving = [], [], []
    for rep in range(args.repeats):
        raw.append(raw_rate(raw_env, args.task, rep, args.steps))
        static.append(harness_rate(loop, args.task, rep, 0.0))
        moving.append(harness_rate(loop, args.task, rep, 3.0))
    loop.close()
    raw_env.close()
    result = {
        "task": args.task,
        "steps": args.steps,
        "repeats": args.repeats,
        "raw_steps_per_s": max(raw),
        "harness_P0_steps_per_s": max(static),
        "harness_P3_steps_per_s": max(moving),
        "all_repeats": {"raw": raw, "harness_P0": static, "harness_P3": moving},
    }
    result["ratio_P0"] = result["harness_P0_steps_per_s"] / result["raw_steps_per_s"]
    result["ratio_P3"] = result["harness_P3_steps_per_s"] / result["raw_steps_per_s"]
    print(f"raw env           {result['raw_steps_per_s']:7.1f} steps/s")
    print(f"harness P=0       {result['harness_P0_steps_per_s']:7.1f} steps/s   ratio {result['ratio_P0']:.3f}")
    print(f"harness P=3 cm/s  {result['harness_P3_steps_per_s']:7.1f} steps/s   ratio {result['ratio_P3']:.3f}")
    print(f"target: ratio >= 0.90 -> {'met' if min(result['ratio_P0'], result['ratio_P3']) >= 0.9 else 'NOT met'}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
