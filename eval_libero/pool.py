"""The local backend's workers: this process, or a pool of ``spawn``-ed processes.

Each worker keeps one :class:`~eval_libero.workspace.Workspace` for its whole life (the model loaded once). The
pool hands out one episode at a time, in task order, so each record reaches the parent (the only writer of
``results.jsonl``) the moment its episode ends and the workers seldom rebuild an environment.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import torch

from eval_libero.planning import EnvSettings, Episode
from eval_libero.policies import PolicySource
from eval_libero.workspace import Workspace, run_episode

__all__ = ["run_parallel", "run_serial"]

_WORKER: Workspace | None = None


def _worker_init(source: PolicySource, settings: EnvSettings) -> None:
    global _WORKER
    torch.set_num_threads(1)
    _WORKER = Workspace(source, settings)


def _worker_run(episode: Episode) -> dict[str, Any]:
    assert _WORKER is not None
    return run_episode(episode, _WORKER)


def run_serial(
    episodes: Iterable[Episode], source: PolicySource, settings: EnvSettings, workspace: Workspace | None = None
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` one after the other in this process; yields their records. ``workspace`` (e.g. one
    whose model the caller already loaded) is used and closed; by default a new one."""
    workspace = workspace or Workspace(source, settings)
    try:
        for episode in episodes:
            yield run_episode(episode, workspace)
    finally:
        workspace.close()


def run_parallel(
    episodes: Sequence[Episode], source: PolicySource, settings: EnvSettings, workers: int
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` on ``workers`` spawned processes; yields records in completion order."""
    ctx = mp.get_context("spawn")
    ordered = sorted(episodes, key=lambda e: e.task)
    with ctx.Pool(workers, initializer=_worker_init, initargs=(source, settings)) as pool:
        yield from pool.imap_unordered(_worker_run, ordered, chunksize=1)
