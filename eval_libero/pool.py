"""The local backend's workers: this process, or a pool of ``spawn``-ed processes.

Each worker keeps one :class:`~eval_libero.workspace.Workspace` (or, with several environments per worker, one
:class:`~eval_libero.batched.BatchedRunner`) for its whole life: the model is loaded once. Episodes are handed
out one at a time — in task order, or for batched workers in :func:`~eval_libero.batched.batch_order`, a worker
taking the next one whenever a slot is free — and each record reaches the parent (the only writer of
``results.jsonl``) the moment its episode ends. A batched worker whose parent died stops at its next record.
Workers ignore SIGINT; when the parent stops (an error, SIGINT, SIGTERM: :mod:`eval_libero.shutdown`) the pool's
exit terminates them, so none outlives the run.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import torch

from eval_libero.planning import EnvSettings, Episode
from eval_libero.policies import PolicySource
from eval_libero.shutdown import ignore_sigint
from eval_libero.workspace import Workspace, run_episode

__all__ = ["run_parallel", "run_parallel_batched", "run_serial"]

_WORKER: Workspace | None = None


def _worker_init(source: PolicySource, settings: EnvSettings) -> None:
    global _WORKER
    ignore_sigint()  # a Ctrl-C reaches the whole process group; the parent terminates its workers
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


def _batched_worker(source: PolicySource, settings: EnvSettings, n: int, tasks: Any, results: Any) -> None:
    from eval_libero.batched import BatchedRunner

    ignore_sigint()  # a Ctrl-C reaches the whole process group; the parent terminates its workers
    torch.set_num_threads(1)
    parent = os.getppid()
    results.cancel_join_thread()  # a dead parent must not keep this process waiting to flush
    runner = BatchedRunner(source, settings, n)
    try:
        for record in runner.run(iter(tasks.get, None)):
            if os.getppid() != parent:
                return
            results.put(("record", record))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        results.put(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        runner.close()
        results.put(("done", None))


def run_parallel_batched(
    episodes: Sequence[Episode], source: PolicySource, settings: EnvSettings, workers: int, n: int
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` on ``workers`` spawned processes of ``n`` environments each; yields records as they end."""
    from eval_libero.batched import batch_order

    ctx = mp.get_context("spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    for episode in batch_order(episodes):
        tasks.put(episode)
    for _ in range(workers):
        tasks.put(None)
    procs = [
        ctx.Process(target=_batched_worker, args=(source, settings, n, tasks, results), daemon=True)
        for _ in range(workers)
    ]
    for proc in procs:
        proc.start()
    try:
        running = workers
        while running:
            try:
                kind, value = results.get(timeout=5.0)
            except queue.Empty:
                dead = [p.exitcode for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"a batched worker process died (exit code {dead[0]})") from None
                continue
            if kind == "record":
                yield value
            elif kind == "error":
                raise RuntimeError(f"a batched worker failed: {value}")
            else:
                running -= 1
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
            proc.join(timeout=10)
