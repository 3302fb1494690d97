"""What the executed actions look like on Push-T under the moving block: closed loop against self-guidance.

A diagnostic on the **development** states (reset seeds 0–99; by default 0–15), never on the reporting ones. It runs
the built-in Push-T policy through the harness's own episode loop (``EpisodeLoop``, the study's settings: DDIM-30,
8 environments per worker, the plan's seeds), once per arm, and logs at every control step the executed action (the
absolute agent target, px), the agent's position and the block's pose. Per episode it reports:

- ``target_jump``: mean ‖a_t − a_{t−1}‖ over the episode, px per step (how much consecutive targets disagree);
- ``lead``: mean ‖a_t − agent_t‖, px (how far ahead of the agent the target lies; the PD controller's drive);
- ``outside``: the fraction of targets outside the 512 × 512 arena;
- ``path``: the agent's path length over the episode, px;
- ``pushed``: the block's displacement not explained by the drift, summed over the episode, px (how much the
  agent actually moved the block);
- ``max_coverage`` (over the reset state and every step) and ``final_coverage``, as the records.

Arms: ``cl`` and ``sg`` at w ∈ {0.5, 1, 2.23} (closed loop, Δt = 1), at P = 1 by default. Output: one JSON with the
per-episode rows and per-arm means::

    OMP_NUM_THREADS=1 python scripts/pusht_action_diagnostic.py --seeds 0-15 --P 1 \
        --out docs/results/pusht_policy/action_diagnostic_dev_0-15.json
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eval_libero.benchmarks.pusht import benchmark as pusht_benchmark
from eval_libero.benchmarks.pusht.policy import parse_seeds
from eval_libero.methods import method_spec
from eval_libero.policies import resolve_policy
from eval_libero.run.loop import EpisodeLoop
from eval_libero.run.planning import EnvSettings, plan_episodes

ARMS: dict[str, tuple[str, dict[str, Any]]] = {
    "cl": ("cl", {}),
    "sg w=0.5": ("sg", {"w": 0.5}),
    "sg w=1": ("sg", {"w": 1.0}),
    "sg w=2.23": ("sg", {"w": 2.23}),
}
ARENA_PX = 512.0


class _Log:
    """Per-environment step logs, keyed by the benchmark env object; a reset starts a new episode."""

    def __init__(self) -> None:
        self.current: dict[int, list[dict[str, Any]]] = {}
        self.done: list[list[dict[str, Any]]] = []

    def install(self) -> None:
        cls = pusht_benchmark.PushTBenchmarkEnv
        reset, step = cls.reset, cls.step
        log = self

        def logged_reset(env: Any, init: int, seed: int, P: float) -> Any:  # noqa: N803
            if id(env) in log.current and log.current[id(env)]:
                log.done.append(log.current[id(env)])
            out = reset(env, init, seed, P)
            log.current[id(env)] = [
                {
                    "init": int(init),
                    "block": np.array(env._env.block_pose, dtype=float),
                    "coverage": float(env._env.coverage),
                }
            ]
            return out

        def logged_step(env: Any, action: np.ndarray) -> Any:
            agent = env._env.agent_pos.copy()
            out = step(env, action)
            log.current[id(env)].append(
                {
                    "action": np.asarray(action, dtype=float).reshape(2),
                    "agent": agent,
                    "block": np.array(env._env.block_pose, dtype=float),
                    "coverage": float(env._env.coverage),
                }
            )
            return out

        cls.reset, cls.step = logged_reset, logged_step  # type: ignore[method-assign]

    def flush(self) -> list[list[dict[str, Any]]]:
        episodes = self.done + [steps for steps in self.current.values() if len(steps) > 1]
        self.done, self.current = [], {}
        return episodes


def _metrics(steps: list[dict[str, Any]], drift: float) -> dict[str, Any]:
    head, rows = steps[0], steps[1:]
    actions = np.stack([r["action"] for r in rows])
    agents = np.stack([r["agent"] for r in rows])
    blocks = np.stack([head["block"]] + [r["block"] for r in rows])
    moved = np.diff(blocks[:, :2], axis=0) - drift
    return {
        "init": head["init"],
        "steps": len(rows),
        "target_jump": float(np.linalg.norm(np.diff(actions, axis=0), axis=1).mean()),
        "lead": float(np.linalg.norm(actions - agents, axis=1).mean()),
        "outside": float(np.mean(np.any((actions < 0) | (actions > ARENA_PX), axis=1))),
        "path": float(np.linalg.norm(np.diff(agents, axis=0), axis=1).sum()),
        "pushed": float(np.linalg.norm(moved, axis=1).sum()),
        "max_coverage": float(max(r["coverage"] for r in steps)),  # the reset's too, as the records
        "final_coverage": float(rows[-1]["coverage"]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-15", help="development reset seeds within 0-99, e.g. 0-15 or 0-7,20")
    parser.add_argument("--P", type=float, default=1.0, help="move level, px per control step")
    parser.add_argument("--ddim", type=int, default=30)
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError:
        parser.error(f"--seeds: expected e.g. 0-15 or 0-7,20, got {args.seeds!r}")
    if not seeds or min(seeds) < 0 or max(seeds) > 99:
        parser.error(f"--seeds: development states are reset seeds 0-99, got {args.seeds!r}")
    torch.set_num_threads(1)
    log = _Log()
    log.install()
    source = resolve_policy("pusht", num_inference_steps=args.ddim)
    settings = EnvSettings(convention=source.convention, benchmark="pusht")
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    start = time.process_time()
    for label in args.arms:
        name, params = ARMS[label]
        spec = method_spec(name, params, n_action_steps=source.n_action_steps())
        episodes = plan_episodes([spec], [args.P], [0], len(seeds), [0], first_init=seeds[0], benchmark="pusht")
        loop = EpisodeLoop(source, settings, 8)
        try:
            records = {r["init"]: r for r in loop.run(episodes)}
        finally:
            loop.close()
        for steps in log.flush():
            m = _metrics(steps, args.P)
            assert abs(m["max_coverage"] - records[m["init"]]["max_coverage"]) < 1e-3, (label, m["init"])
            rows[label].append(m)
        rows[label].sort(key=lambda m: m["init"])
        print(
            label,
            {k: round(float(np.mean([m[k] for m in rows[label]])), 3) for k in rows[label][0] if k != "init"},
            flush=True,
        )
    keys = [k for k in next(iter(rows.values()))[0] if k not in ("init", "steps")]
    summary = {label: {k: float(np.mean([m[k] for m in ms])) for k in keys} for label, ms in rows.items()}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    out = {
        "what": __doc__.splitlines()[0],
        "set": "development",
        "seeds": seeds,
        "P": args.P,
        "ddim": args.ddim,
        "envs_per_worker": 8,
        "base_seed": 0,
        "commit": commit,
        "date": time.strftime("%Y-%m-%d"),
        "platform": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "cpu_s": round(time.process_time() - start, 1),
        "summary": summary,
        "episodes": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
