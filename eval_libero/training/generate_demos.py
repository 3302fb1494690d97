"""One command that writes the scripted-expert training set for a built-in policy (all 10 tasks).

By default the plate stands still (P = 0, the static built-in policy's data); with ``--speed-range LOW HIGH`` each
episode's plate moves at a speed drawn from that range (cm/s, seeded per episode) and the expert tracks it (the
moving built-in policy's data).

The tasks are split over ``--workers`` processes; each records its share with
:func:`eval_libero.training.recorder.record_demos` into its own LeRobotDataset, and the shares are then merged with
LeRobot's ``aggregate_datasets`` into the single dataset at ``--out`` (the shares are deleted afterwards)::

    python -m eval_libero.training.generate_demos --out runs/demos/libero_spatial_expert --per-task 40 --workers 2
    python -m eval_libero.training.generate_demos --out runs/demos/moving --per-task 40 --sampled --speed-range 0 2

Only successful expert episodes are kept, so a task can contribute fewer than ``--per-task`` episodes; the
printed summary says how many were kept and attempted.
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from eval_libero.sim.tasks import check_task
from eval_libero.training.recorder import RecordingSummary, check_init_range, check_speed_range, record_demos

__all__ = ["generate_demos", "main", "split_tasks"]

REPO_ID = "local/libero_spatial_expert"


def split_tasks(tasks: Sequence[int], workers: int) -> list[list[int]]:
    """Deal ``tasks`` round-robin into at most ``workers`` non-empty groups (task order kept in each group)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if not tasks:
        raise ValueError("tasks must not be empty")
    groups = [list(tasks[k::workers]) for k in range(workers)]
    return [group for group in groups if group]


def _record_share(args: tuple[str, list[int], int, int, int, bool, tuple[float, float] | None]) -> RecordingSummary:
    root, tasks, per_task, seed, first_init, sampled, speed_range = args
    return record_demos(
        root,
        tasks,
        per_task,
        levels=(0.0,),
        seed=seed,
        repo_id=f"{REPO_ID}_{Path(root).name}",
        first_init=first_init,
        sampled=sampled,
        speed_range=speed_range,
    )


def generate_demos(
    out: str | Path,
    per_task: int,
    tasks: Sequence[int] = tuple(range(10)),
    workers: int = 1,
    seed: int = 0,
    first_init: int = 0,
    sampled: bool = False,
    speed_range: tuple[float, float] | None = None,
) -> RecordingSummary:
    """Record ``per_task`` expert episodes (init states ``first_init … first_init+per_task−1``) of each task at
    P = 0 into ``out``.

    Args:
        out: dataset folder to create (must not exist).
        per_task: init states per task, in [1, 50].
        tasks: LIBERO-Spatial task indices.
        workers: recording processes (each gets a round-robin share of the tasks).
        seed: base episode seed (as in :func:`eval_libero.core.episode_seed`).
        first_init: first init state (``first_init + per_task`` must not exceed 50); with ``sampled``, the first
            sampled placement index.
        sampled: sample object placements (seeded) instead of LIBERO's fixed init states, which then all stay held
            out; ``per_task`` may exceed 50.
        speed_range: ``(low, high)`` cm/s: each episode's plate moves at a speed drawn from it (seeded per
            episode); ``None`` records the static scene (P = 0).

    Returns:
        the merged dataset's summary (kept/attempted episodes and frames over all shares).
    """
    out = Path(out)
    if out.exists():
        raise ValueError(f"out {str(out)!r} already exists; choose a new dataset folder")
    for task in tasks:
        check_task(task)
    if not sampled:
        check_init_range(per_task, first_init, "per_task")
    elif isinstance(per_task, bool) or not isinstance(per_task, int) or per_task < 1 or first_init < 0:
        raise ValueError(f"per_task must be an int >= 1 and first_init >= 0, got {per_task!r}, {first_init!r}")
    if speed_range is not None:
        check_speed_range(speed_range)
    groups = split_tasks(list(tasks), workers)
    parts_dir = out.parent / f"{out.name}.parts"
    if parts_dir.exists():
        shutil.rmtree(parts_dir)
    parts_dir.mkdir(parents=True)
    jobs = [
        (str(parts_dir / f"part-{k}"), group, per_task, seed, first_init, sampled, speed_range)
        for k, group in enumerate(groups)
    ]
    if len(jobs) == 1:
        summaries = [_record_share(jobs[0])]
    else:
        with multiprocessing.get_context("spawn").Pool(len(jobs)) as pool:
            summaries = pool.map(_record_share, jobs)
    _merge([summary.root for summary in summaries], out)
    shutil.rmtree(parts_dir)
    return RecordingSummary(
        root=out,
        kept=sum(s.kept for s in summaries),
        attempted=sum(s.attempted for s in summaries),
        frames=sum(s.frames for s in summaries),
    )


def _merge(roots: list[Path], out: Path) -> None:
    if len(roots) == 1:
        shutil.move(str(roots[0]), str(out))
        return
    from lerobot.datasets.aggregate import aggregate_datasets

    repo_ids = [f"{REPO_ID}_{root.name}" for root in roots]
    aggregate_datasets(repo_ids, REPO_ID, roots=roots, aggr_root=out)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m eval_libero.training.generate_demos --out DIR --per-task N [--workers K]``."""
    parser = argparse.ArgumentParser(
        prog="python -m eval_libero.training.generate_demos", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", required=True, help="dataset folder to create")
    parser.add_argument("--per-task", type=int, default=50, help="init states per task (1-50)")
    parser.add_argument("--tasks", nargs="+", type=int, default=list(range(10)))
    parser.add_argument("--workers", type=int, default=2, help="recording processes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--first-init", type=int, default=0, help="first init state (to extend a dataset)")
    parser.add_argument(
        "--sampled",
        action="store_true",
        help="sample seeded object placements instead of LIBERO's 50 fixed init states (which then stay held out)",
    )
    parser.add_argument(
        "--speed-range",
        nargs=2,
        type=float,
        metavar=("LOW", "HIGH"),
        default=None,
        help="plate speed range in cm/s: each episode's speed is drawn from it (default: static plate, P = 0)",
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        summary = generate_demos(
            args.out,
            args.per_task,
            args.tasks,
            args.workers,
            args.seed,
            args.first_init,
            args.sampled,
            None if args.speed_range is None else tuple(args.speed_range),
        )
    except ValueError as exc:
        parser.error(str(exc))
    minutes = (time.perf_counter() - start) / 60
    print(
        f"kept {summary.kept}/{summary.attempted} episodes ({summary.frames} frames) in {summary.root} "
        f"[{minutes:.1f} min]",
        file=sys.stdout,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
