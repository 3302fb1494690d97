"""Camera rendering cost: control steps per second of LIBERO-Spatial with both cameras, by render setting.

The camera policy (docs/camera_policy.md) needs camera episodes that this CPU can afford. Each variant runs the same
task and init state for ``--steps`` control steps with a constant no-op action after a reset, in one process,
alternating variants ``--repeats`` times (the best repeat of each counts: other processes only slow a repeat down).
The variants change the MuJoCo model's visual options of the scene the offscreen renderer draws (``env.render`` in a
run's config, :mod:`eval_libero.sim.render`; ``fast`` is ``env.render: fast``):

==============  =======================================================================================
``lowdim``      no cameras at all (the physics and observation cost alone)
``default``     both 128 px cameras as LIBERO configures them (LeRobot parity)
``no_msaa``     ``model.vis.quality.offsamples = 0`` (no multisample anti-aliasing)
``no_shadow``   ``model.vis.quality.shadowsize = 0`` (no shadow maps)
``no_reflect``  every material's ``reflectance = 0`` (no reflection pass of the floor and table)
``fast``        all three off
``lowpoly``     ``fast`` and the visual meshes simplified on a 32-cell grid (``mesh_cells = 32``, the
                renderer's copy only: physics and low-dim observations stay bit-identical)
==============  =======================================================================================

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/bench_camera_render.py --steps 40 --repeats 3

Prints steps/s per variant and the ratio to ``default``; writes JSON (``--out``).

Measured on this 2-core machine (MuJoCo renders through Mesa's llvmpipe: software OpenGL), 128 px, best of 2,
``LP_NUM_THREADS=2`` (``=1`` is 10–15 % slower): lowdim 30.0 steps/s; default 2.66; no_msaa 2.71; no_shadow 2.78;
no_reflect 4.40 (1.65×); fast 4.53 (1.70×). MSAA and shadows cost nothing measurable; the reflection pass draws the
scene twice. What is left is the visual meshes: hiding geom group 1 (the 82 visual geoms) with reflections off
gives 21 steps/s, so the cost is per triangle, not per pixel — which is why the rate hardly depends on the
resolution.

Commit 2ee1e9e (2026-12-18), the same command with ``--repeats 2 --variants lowdim default fast lowpoly`` while a
study ran on the other core: lowdim 28.9 steps/s; default 2.36; fast 3.90 (1.65×); **lowpoly 9.35 (3.95×)**.
``lowpoly`` keeps 17 % of the visual triangles (293 104 → ~49 000). What remains of a lowpoly step: ~35 ms of physics
and observables, and per camera ~50 ms split between ``mjr_render`` (scene submission) and ``mjr_readPixels`` (where
llvmpipe rasterises); a hard reset costs ~5 s with cameras (1.8 s of it creating the render context, which uploads the
full meshes).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.render import FAST, LOWPOLY, PARITY, RenderSettings
from eval_libero.sim.tasks import NOOP_ACTION

VARIANTS = ("lowdim", "default", "no_msaa", "no_shadow", "no_reflect", "fast", "lowpoly")


SETTINGS = {
    "default": PARITY,
    "no_msaa": RenderSettings(msaa=False),
    "no_shadow": RenderSettings(shadows=False),
    "no_reflect": RenderSettings(reflections=False),
    "fast": FAST,
    "lowpoly": LOWPOLY,
}
"""Each camera variant's :class:`~eval_libero.sim.render.RenderSettings` (what ``env.render`` sets in a run)."""


def rate(variant: str, task: int, steps: int, size: int) -> float:
    """Control steps per second of one episode of ``steps`` no-op steps (the env built outside the timed part)."""
    mode = "lowdim" if variant == "lowdim" else "camera"
    env = LiberoSpatialEnv(task, mode, size, steps + 5, render=SETTINGS.get(variant, PARITY))
    try:
        env.reset(0)
        start = time.perf_counter()
        for _ in range(steps):
            env.step(NOOP_ACTION)
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--size", type=int, default=128, help="camera height = width, pixels")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_camera_render.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    runs: dict[str, list[float]] = {v: [] for v in args.variants}
    for _ in range(args.repeats):
        for variant in args.variants:
            runs[variant].append(rate(variant, args.task, args.steps, args.size))
    best = {v: max(r) for v, r in runs.items()}
    base = best.get("default")
    print(f"{'variant':<12} {'steps/s':>8}  ratio to default")
    print(f"({args.size} px cameras, {args.steps} steps, best of {args.repeats})")
    for variant, value in best.items():
        ratio = f"{value / base:6.2f}" if base else "   n/a"
        print(f"{variant:<12} {value:8.2f}  {ratio}")
    result: dict[str, Any] = {"size": args.size, "steps": args.steps, "task": args.task, "best_steps_per_s": best,
                              "all_repeats": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
