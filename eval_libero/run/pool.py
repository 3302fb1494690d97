"""The local backend's workers: this process, or a pool of ``spawn``-ed processes.

Each worker keeps one :class:`~eval_libero.run.loop.EpisodeLoop` of ``n`` environments for its whole life: the model
is loaded once. Episodes are handed out in :func:`~eval_libero.run.loop.batch_order`, a worker taking the next one
whenever a slot is free, and each record reaches the parent (the only writer of ``results.jsonl``) the moment its
episode ends. A worker whose parent died stops at its next record.
Workers ignore SIGINT; when the parent stops (an error, SIGINT, SIGTERM: :mod:`eval_libero.run.shutdown`) it terminates
them, so none outlives the run.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import torch

from eval_libero.policies import PolicySource
from eval_libero.run.loop import EpisodeLoop, batch_order, run_loop
from eval_libero.run.planning import EnvSettings, Episode
from eval_libero.run.shutdown import ignore_sigint

__all__ = ["run_parallel", "run_serial"]


def run_serial(
    episodes: Iterable[Episode], source: PolicySource, settings: EnvSettings, n: int = 1, shared: Any = None
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` on one loop of ``n`` environments in this process; yields their records.
    ``shared``: the model the caller already loaded (``source.load_shared()``), else loaded here."""
    yield from run_loop(list(episodes), source, settings, n, **({} if shared is None else {"shared": shared}))


def _worker(source: PolicySource, settings: EnvSettings, n: int, tasks: Any, results: Any) -> None:
    ignore_sigint()  # a Ctrl-C reaches the whole process group; the parent terminates its workers
    torch.set_num_threads(1)
    parent = os.getppid()
    loop = EpisodeLoop(source, settings, n)
    try:
        for record in loop.run(iter(tasks.get, None)):
            if os.getppid() != parent:
                results.cancel_join_thread()  # a dead parent must not keep this process waiting to flush
                return
            results.put(("record", record))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        results.put(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        loop.close()
        results.put(("done", None))
        if os.getppid() == parent:  # flush before exiting: a message still in the feeder thread would be lost
            results.close()
            results.join_thread()


def run_parallel(
    episodes: Sequence[Episode], source: PolicySource, settings: EnvSettings, workers: int, n: int = 1
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` on ``workers`` spawned processes of ``n`` environments each; yields records as they end."""
    ctx = mp.get_context("spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    for episode in batch_order(episodes):
        tasks.put(episode)
    for _ in range(workers):
        tasks.put(None)
    args = (source, settings, n, tasks, results)
    procs = [ctx.Process(target=_worker, args=args, daemon=True) for _ in range(workers)]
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
                    raise RuntimeError(f"a worker process died (exit code {dead[0]})") from None
                if all(not p.is_alive() for p in procs):  # every worker exited and nothing is left to read
                    break
                continue
            if kind == "record":
                yield value
            elif kind == "error":
                raise RuntimeError(f"a worker failed: {value}")
            else:
                running -= 1
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
            proc.join(timeout=10)
