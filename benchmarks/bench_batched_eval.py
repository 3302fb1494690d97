"""Batched evaluation: episodes per hour of one worker at N environments in lockstep, side by side.

For each method (default ``cl``, ``sg+ac``, ``bid``) and each N (default 1, 4, 8) one
:class:`eval_libero.run.loop.EpisodeLoop` of N slots in this process runs the *same* episodes (tasks × init
states × P, seed 7) with the built-in policy (the shipped LeRobot DiffusionPolicy), and the table reports wall
time, episodes per hour, the speed-up against N = 1, the share of the wall time spent in policy calls, and the
success rate with its 95 % Wilson interval (same episodes, so the rates of two N should lie within each other's
intervals: records depend on N only through floating-point batching). N = 1 is the loop every backend runs.
Target (set with the benchmark, commit 0f160ef, 2026-12-15): ≥ 1.8× episodes per hour for ``sg+ac`` at the best N.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_batched_eval.py --episodes 4 --max-steps 100

``--policy camera`` (or ``moving``, or a checkpoint folder) runs another LeRobot checkpoint with its own env
settings (``sgac_env.json``: the camera policy's 64 px lowpoly cameras). For a π0 / π0.5 / SmolVLA checkpoint
``--per-row`` adds, for every unguided method at N > 1, the same N slots with one call per asking row (how these
rows ran before they were stacked): the ``x per-row`` column is the stacked loop's episodes per hour against it,
and ``call ms/row-step`` the policy time per environment step.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/bench_batched_eval.py --policy camera \
        --methods cl sg --ns 8 --episodes 1 --tasks 0 1 2 3 4 5 6 7 --P 1 --max-steps 60 --per-row

Other processes on the machine change absolute rates; the ratios come from runs made back to back in one process.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from eval_libero.methods import method_spec
from eval_libero.policies import FLOW_POLICY_TYPES, default_policy_source, resolve_policy
from eval_libero.reporting.summary import wilson_interval
from eval_libero.run.loop import EpisodeLoop, _Rows, batch_order
from eval_libero.run.planning import EnvSettings, plan_episodes


def settings_for(source, max_steps: int) -> EnvSettings:  # noqa: ANN001
    """The benchmark's env settings: the checkpoint's own cameras and render (``sgac_env.json``) and convention."""
    from eval_libero.cli import env_choice
    from eval_libero.config import render_settings

    size, render = env_choice({"image_size": None, "render": None}, source)
    return EnvSettings(max_steps=max_steps, image_size=size, render=render_settings(render),
                       convention=getattr(source, "convention", "lowdim"))


def run(method: str, n: int, args: argparse.Namespace, source, shared, per_row: bool = False) -> dict:  # noqa: ANN001
    """One method at N slots over the benchmark's episodes; returns timings and outcomes. ``per_row``: one call
    per asking row instead of the stacked call (unguided methods only)."""
    episodes = plan_episodes([method_spec(method)], args.P, args.tasks, args.episodes, [7], args.first_init)
    runner = EpisodeLoop(source, settings_for(source, args.max_steps), n, shared=shared)
    if per_row:
        runner._ensure_loaded()
        runner._rows = _Rows()
    start = time.perf_counter()
    try:
        records = list(runner.run(batch_order(episodes)))
    finally:
        wall = time.perf_counter() - start
        call_seconds, calls = runner.call_seconds, runner.calls
        runner.close()
    errors = [r["error"] for r in records if r["error"] is not None]
    if errors:
        raise RuntimeError(f"{method} N={n}: {len(errors)} episode(s) errored, first: {errors[0]}")
    successes = sum(bool(r["success"]) for r in records)
    low, high = wilson_interval(successes, len(records))
    steps = sum(r["steps"] for r in records)
    return {
        "method": method, "N": n, "rows": "per-row" if per_row else "stacked", "episodes": len(records), "wall_s": wall,
        "call_ms_per_row_step": 1000 * call_seconds / max(steps, 1),
        "episodes_per_hour": 3600 * len(records) / wall,
        "policy_calls": calls, "policy_share": call_seconds / wall, "successes": successes,
        "success_interval": [low, high], "steps": steps,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", nargs="+", default=["cl", "sg+ac", "bid"])
    parser.add_argument("--ns", nargs="+", type=int, default=[1, 4, 8], help="environments per worker")
    parser.add_argument("--tasks", nargs="+", type=int, default=[0])
    parser.add_argument("--episodes", type=int, default=4, help="init states per task")
    parser.add_argument("--first-init", type=int, default=0)
    parser.add_argument("--P", nargs="+", type=float, default=[0.0, 2.0], help="plate speeds, cm/s")
    parser.add_argument("--max-steps", type=int, default=100, help="control steps per episode")
    parser.add_argument("--policy", default="default", help="default, moving, camera or a LeRobot checkpoint folder")
    parser.add_argument("--per-row", action="store_true",
                        help="π0-family checkpoints: also run unguided methods at N > 1 with one call per asking row")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/bench_batched_eval.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.policy == "default":
        source = default_policy_source(device=args.device)
    else:
        source = resolve_policy(args.policy, device=args.device)
    shared = source.load_shared()
    flow = getattr(source, "policy_type", None) in FLOW_POLICY_TYPES
    rows = []
    for method in args.methods:
        for n in args.ns:
            rows.append(run(method, n, args, source, shared))
            print(f"  done {method} N={n}: {rows[-1]['wall_s']:.1f} s", flush=True)
            if args.per_row and flow and n > 1 and not method_spec(method).guided:
                rows.append(run(method, n, args, source, shared, per_row=True))
                print(f"  done {method} N={n} per-row: {rows[-1]['wall_s']:.1f} s", flush=True)
    print(f"\n{'method':<7} {'N':>2} {'rows':>8} {'eps':>4} {'wall s':>8} {'ep/h':>8} {'x N=1':>6} {'x per-row':>9} "
          f"{'policy %':>8} {'call ms/row-step':>16}  success")
    for row in rows:
        base = next(r for r in rows if r["method"] == row["method"] and r["N"] == min(args.ns))
        other = next((r for r in rows if r["method"] == row["method"] and r["N"] == row["N"]
                      and r["rows"] == "per-row"), None)
        versus = f"{row['episodes_per_hour'] / other['episodes_per_hour']:>9.2f}" if other else f"{'':>9}"
        lo, hi = row["success_interval"]
        print(
            f"{row['method']:<7} {row['N']:>2} {row['rows']:>8} {row['episodes']:>4} {row['wall_s']:>8.1f} "
            f"{row['episodes_per_hour']:>8.0f} {row['episodes_per_hour'] / base['episodes_per_hour']:>6.2f} {versus} "
            f"{100 * row['policy_share']:>8.0f} {row['call_ms_per_row_step']:>16.1f}  "
            f"{row['successes']}/{row['episodes']} [{100 * lo:.0f}, {100 * hi:.0f}] %"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2) + "\n", encoding="utf-8")
    print(f"\n{out}")


if __name__ == "__main__":
    main()
