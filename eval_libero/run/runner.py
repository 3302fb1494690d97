"""Run evaluation episodes: a resumable, append-only ``results.jsonl`` and optional worker processes.

:func:`run_episodes` is the local backend's entry point; the jobs it composes live in their own modules:

==========================  =====================================================================================
:mod:`eval_libero.run.planning`   the plan: :class:`EnvSettings`, :class:`Episode`, keys, seeds, deduplicated plans
:mod:`eval_libero.run.loop`       the episode loop: N ≥ 1 environments per worker in lockstep, the model loaded once,
                              one policy call per step for the rows that ask
:mod:`eval_libero.sim.video`      episode videos
:mod:`eval_libero.run.records`    ``results.jsonl``: robust reading, the fsynced writer, the run setup, resume and
                              error retries (:func:`record_episodes`, shared by every backend)
:mod:`eval_libero.run.pool`       this process or a pool of spawned worker processes
:mod:`eval_libero.run.progress`   the progress bar
==========================  =====================================================================================

Guarantees: a run killed at any instant — SIGKILL included — and rerun with the same output folder ends with one
current record per planned episode; a folder holding records of another setup is refused; episodes that ended in
an error are retried (at most ``max_attempts`` attempts); results do not depend on the worker count.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from eval_libero.policies import PolicySource
from eval_libero.run.planning import EnvSettings, Episode
from eval_libero.run.pool import run_parallel, run_serial
from eval_libero.run.records import MAX_ATTEMPTS, record_episodes, run_setup

__all__ = ["run_episodes"]


def run_episodes(
    episodes: Sequence[Episode],
    source: PolicySource,
    out_dir: str | os.PathLike[str],
    settings: EnvSettings | None = None,
    workers: int = 1,
    progress: bool = True,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    *,
    max_attempts: int = MAX_ATTEMPTS,
    setup: Mapping[str, Any] | None = None,
    shared: Any = None,
    envs_per_worker: int = 1,
) -> list[dict[str, Any]]:
    """Run the planned episodes not yet done in ``out_dir/results.jsonl``; returns their current records.

    Args:
        episodes: from :func:`plan_episodes`.
        source: the resolved ``--policy``.
        out_dir: output folder (created); ``results.jsonl`` in it is appended to.
        settings: environment/perturbation settings.
        workers: worker processes (``1``: run in this process).
        progress: show a progress bar.
        on_record: called with each new record after it is written.
        max_attempts: attempts in all of an episode that keeps ending in an error.
        setup: the run's setup (default: :func:`run_setup` of ``source``, ``settings`` and ``episodes``);
            a folder holding records of another setup raises :class:`SetupMismatchError`.
        shared: ``source.load_shared()`` when the caller loaded it already (used when this process runs the
            episodes, ``workers == 1``; worker processes load their own).
        envs_per_worker: environments each worker steps in lockstep, with one batched policy call per step
            (:mod:`eval_libero.run.loop`); ``1``: one environment.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if isinstance(envs_per_worker, bool) or not isinstance(envs_per_worker, int) or envs_per_worker < 1:
        raise ValueError(f"envs_per_worker must be an int >= 1, got {envs_per_worker!r}")
    settings = settings or EnvSettings()
    setup = setup if setup is not None else run_setup(source, settings, episodes, envs_per_worker)

    def run_todo(todo: Sequence[Episode]) -> Iterator[dict[str, Any]]:
        n = envs_per_worker
        if workers == 1 or len(todo) <= n:
            return run_serial(todo, source, settings, n, shared)
        return run_parallel(todo, source, settings, min(workers, -(-len(todo) // n)), n)

    return record_episodes(
        episodes, out_dir, run_todo, setup=setup, max_attempts=max_attempts, progress=progress, on_record=on_record
    )
