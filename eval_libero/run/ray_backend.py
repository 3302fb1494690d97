"""Distributed evaluation sweeps on Ray: ``sgac-eval --backend ray``.

The local backend (:func:`eval_libero.run.runner.run_episodes`) runs episodes in this process or in a pool of
``spawn``-ed processes. This backend only changes *where* episodes run: on Ray actors, each holding its own
:class:`~eval_libero.run.loop.SharedEpisodeLoop` (the model loaded once, ``envs_per_worker`` environments in
lockstep) for its whole life, with its own
resources (``num_cpus_per_worker``, ``num_gpus_per_worker``: a GPU worker gets that share of a GPU through
``CUDA_VISIBLE_DEVICES``, and checkpoint policies default to CUDA when one is visible). Everything else is
the runner's: the episode function, the episode identity and seeds, the ``results.jsonl`` writer (one
complete line per episode, flushed and fsynced by the driver alone), the setup check, resume and error retries
(:func:`eval_libero.run.records.record_episodes`), and the records' fields — so
per-episode results do not depend on the backend, the worker count or which actor ran which episode.

Worker deaths. An actor whose process dies mid-episode (killed, segfault, out of memory, its node lost)
returns nothing for that episode; the episode goes back to the head of the queue and runs again on another
actor, at most ``max_retries`` more times, and a replacement actor is started so the pool keeps its size.
Only the driver records, and only a *returned* result, so every episode is recorded exactly once. An
episode that kills its worker on every attempt gets the runner's error record (:func:`lost_record`, error
``WorkerLostError: …``); the sweep goes on, as it does for an episode that raises, and a resume retries it.

Cluster. ``address=None`` starts a private local Ray on the loopback interface (``num_workers ×
num_cpus_per_worker`` logical CPUs, no dashboard) and stops it afterwards; its workers get the driver's
``sys.path``, so ``py:module:factory`` plugins import as they do in the local backend. Any other address
(``"auto"``, ``"ray://head:10001"``, ``"10.0.0.1:6379"``) joins an existing cluster, whose nodes must have
``sgac-vla[libero,ray]`` (and any plugin) installed. Inside an already initialised Ray (a Ray job, a
notebook), that session is used and left running.

``ray`` is an optional extra (``pip install 'sgac-vla[ray]'``): it is imported only inside the functions
here.
"""

from __future__ import annotations

import functools
import math
import os
import sys
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from typing import Any

from eval_libero.policies import PolicySource
from eval_libero.run.loop import SharedEpisodeLoop, batch_order
from eval_libero.run.planning import EnvSettings, Episode
from eval_libero.run.records import MAX_ATTEMPTS, error_record, record_episodes, run_setup

__all__ = [
    "RayOptions",
    "RaySweepStats",
    "WorkerLostError",
    "lost_record",
    "ray_session",
    "run_episodes_ray",
    "schedule_on_ray",
]

_LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray reads this at import: ``0`` makes a local node use the loopback address instead of the host's IP."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ImportError(
            "the Ray backend needs the 'ray' package: pip install 'sgac-vla[ray]' (or use --backend local)"
        ) from exc
    return ray


class WorkerLostError(RuntimeError):
    """Every attempt at an episode ended with its Ray worker dead (the text says how often, and the last
    cause)."""


# ---------------------------------------------------------------------------------------------- options
def _check_count(value: Any, what: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{what} must be an int >= {minimum}, got {value!r}")
    return value


def _check_amount(value: Any, what: str, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    if value < 0 or (positive and value == 0):
        raise ValueError(f"{what} must be {'> 0' if positive else '>= 0'}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class RayOptions:
    """Where and how the Ray backend runs episodes; every field is validated on construction.

    Attributes:
        address: an existing cluster (``"auto"``, ``"ray://host:10001"``, ``"host:6379"``), or ``None`` for a
            private local Ray on loopback.
        num_workers: actors (each holds its environment and policy); at most the cluster's capacity.
        num_cpus_per_worker: logical CPUs reserved per actor (> 0; Ray sets ``OMP_NUM_THREADS`` from it).
        num_gpus_per_worker: GPUs reserved per actor (>= 0; fractions share a GPU between actors).
        max_retries: further attempts of an episode after the worker running it died (>= 0).
    """

    address: str | None = None
    num_workers: int = 2
    num_cpus_per_worker: float = 1.0
    num_gpus_per_worker: float = 0.0
    max_retries: int = 2

    def __post_init__(self) -> None:
        if self.address is not None and (not isinstance(self.address, str) or not self.address.strip()):
            raise ValueError(
                f"address must be a Ray cluster address or None (local Ray), got {self.address!r}"
            )
        _check_count(self.num_workers, "num_workers", 1)
        _check_amount(self.num_cpus_per_worker, "num_cpus_per_worker", positive=True)
        _check_amount(self.num_gpus_per_worker, "num_gpus_per_worker", positive=False)
        _check_count(self.max_retries, "max_retries", 0)


@dataclass
class RaySweepStats:
    """What happened to the workers during one :func:`schedule_on_ray` call (filled in while it runs).

    Attributes:
        worker_pids: process ids of every actor that started, in start order (replacements appended).
        completed: items whose result came back.
        worker_deaths: actors that died while running an item.
        retries: items put back in the queue after their worker died.
        lost: items given up after ``1 + max_retries`` attempts, each of which killed its worker.
    """

    worker_pids: list[int] = field(default_factory=list)
    completed: int = 0
    worker_deaths: int = 0
    retries: int = 0
    lost: int = 0


# ---------------------------------------------------------------------------------------------- session
def _local_worker_env() -> dict[str, str]:
    """Environment variables a local Ray's workers need beyond what they inherit: the driver's import path
    (its ``sys.path`` entries outside the interpreter's prefix, e.g. a plugin's folder or a test folder)."""
    prefixes = {os.path.realpath(sys.prefix), os.path.realpath(sys.base_prefix)}
    paths = []
    for entry in sys.path:
        path = os.path.realpath(entry or os.curdir)
        inside = any(os.path.commonpath([path, prefix]) == prefix for prefix in prefixes)
        if os.path.isdir(path) and not inside:
            paths.append(path)
    inherited = os.environ.get("PYTHONPATH", "")
    return {
        "PYTHONPATH": os.pathsep.join(dict.fromkeys([*paths, *filter(None, inherited.split(os.pathsep))]))
    }


@contextmanager
def ray_session(options: RayOptions) -> Iterator[Any]:
    """Connect to Ray for one sweep; yields the ``ray`` module.

    Reuses an initialised Ray and leaves it running; otherwise joins ``options.address`` or starts a private
    local Ray on loopback (``num_workers × num_cpus_per_worker`` CPUs, GPUs detected, no dashboard), and shuts
    down what it started on exit.
    """
    started = False
    if "ray" not in sys.modules and options.address is None:
        os.environ.setdefault(_LOOPBACK_ENV, "0")
    ray = _import_ray()
    if not ray.is_initialized():
        import logging

        if options.address is not None:
            ray.init(address=options.address, logging_level=logging.WARNING)
        else:
            ray.init(
                num_cpus=math.ceil(options.num_workers * options.num_cpus_per_worker),
                include_dashboard=False,
                logging_level=logging.WARNING,
                runtime_env={"env_vars": _local_worker_env()},
            )
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _worker_capacity(ray: Any, options: RayOptions) -> int:
    """How many actors of ``options``' size the cluster can hold now; raises when not even one fits."""
    total = ray.cluster_resources()
    cpus, gpus = float(total.get("CPU", 0.0)), float(total.get("GPU", 0.0))
    eps = 1e-9
    if options.num_gpus_per_worker > gpus + eps:
        raise ValueError(
            f"num_gpus_per_worker={options.num_gpus_per_worker:g} but the Ray cluster has {gpus:g} GPU(s)"
        )
    if options.num_cpus_per_worker > cpus + eps:
        raise ValueError(
            f"num_cpus_per_worker={options.num_cpus_per_worker:g} but the Ray cluster has {cpus:g} CPU(s)"
        )
    capacity = math.floor(cpus / options.num_cpus_per_worker + eps)
    if options.num_gpus_per_worker > 0:
        capacity = min(capacity, math.floor(gpus / options.num_gpus_per_worker + eps))
    return capacity


# ---------------------------------------------------------------------------------------------- scheduling
class _ActorBody:
    """What runs inside each Ray actor: the state, built once at actor start, and items run against it.

    ``hide_gpus`` (a worker that reserved no GPU) empties ``CUDA_VISIBLE_DEVICES`` before the state is built:
    Ray 2.61 leaves that variable alone for zero-GPU actors, so they would otherwise see — and, with
    policies that default to CUDA, use — every GPU of their node, outside the scheduler's accounting.
    """

    def __init__(
        self, make_state: Callable[[], Any], run_item: Callable[[Any, Any], Any], hide_gpus: bool
    ) -> None:
        if hide_gpus:
            os.environ["CUDA_VISIBLE_DEVICES"] = ""
        self._state = make_state()
        self._run_item = run_item

    def pid(self) -> int:
        """The actor's process id; answering it means the state is built and the actor is ready for items."""
        return os.getpid()

    def run(self, item: Any) -> Any:
        return self._run_item(self._state, item)


@dataclass
class _Attempt[ItemT]:
    item: ItemT
    failures: int = 0


_LOST_ERRORS = ("RayActorError", "WorkerCrashedError", "OutOfMemoryError", "NodeDiedError")
"""Ray exceptions meaning the process running an item is gone (``RayActorError`` covers ``ActorDiedError``
and ``ActorUnavailableError``). Any other error of an item (``RayTaskError``: ``run_item`` raised) is
re-raised."""


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def schedule_on_ray[ItemT, StateT, ResultT](
    items: Sequence[ItemT],
    make_state: Callable[[], StateT],
    run_item: Callable[[StateT, ItemT], ResultT],
    options: RayOptions,
    lost_result: Callable[[ItemT, str], ResultT],
    stats: RaySweepStats | None = None,
    concurrency: int = 1,
) -> Iterator[tuple[ItemT, ResultT]]:
    """Run ``items`` on a pool of Ray actors; yields ``(item, result)`` in completion order, once per item.

    Each actor calls ``make_state()`` once and then ``run_item(state, item)`` for the items given to it, up to
    ``concurrency`` at a time (on that many threads of the actor: ``run_item`` must then be thread-safe, as a
    :class:`~eval_libero.run.loop.SharedEpisodeLoop` is). ``make_state`` and ``run_item`` must be picklable
    (module-level functions, ``functools.partial``). The actors are killed when the generator finishes or is
    closed. When an actor dies, every item it was running goes back to the queue (one death counted).

    Args:
        items: the work, dispatched in order (a retried item goes back to the head of the queue).
        make_state: builds an actor's state (environments, policy) in the actor's process.
        run_item: runs one item; an exception it raises is re-raised here (after the actors are stopped).
        options: cluster, pool size, per-actor resources and retries.
        lost_result: result for an item whose ``1 + max_retries`` attempts all died with their worker; called
            in this process with the item and a description of the deaths.
        stats: filled in as the sweep goes (pids, deaths, retries).

    Raises:
        ValueError: the cluster cannot hold one actor of the requested size.
        RuntimeError: no actor is left while items remain, because new actors keep failing in ``make_state``
            (more than ``max_retries`` failed starts); results already yielded stay valid.
    """
    stats = stats if stats is not None else RaySweepStats()
    if not items:
        return
    with ray_session(options) as ray:
        lost_errors = tuple(getattr(ray.exceptions, name) for name in _LOST_ERRORS)
        capacity = _worker_capacity(ray, options)
        size = min(options.num_workers, len(items), capacity)
        if size < min(options.num_workers, len(items)):
            print(
                f"sgac-eval: the Ray cluster holds {capacity} worker(s) of {options.num_cpus_per_worker:g} "
                f"CPU / {options.num_gpus_per_worker:g} GPU; using {size} instead of {options.num_workers}",
                file=sys.stderr,
            )
        if isinstance(concurrency, bool) or not isinstance(concurrency, int) or concurrency < 1:
            raise ValueError(f"concurrency (items per actor) must be an int >= 1, got {concurrency!r}")
        extra = {"max_concurrency": concurrency} if concurrency > 1 else {}
        actor_class = ray.remote(_ActorBody).options(
            num_cpus=options.num_cpus_per_worker,
            num_gpus=options.num_gpus_per_worker,
            max_restarts=0,
            max_task_retries=0,
            **extra,
        )
        queue: deque[_Attempt[ItemT]] = deque(_Attempt(item) for item in items)
        starting: dict[Any, int] = {}  # ref of the actor's pid() → index of the actor being built
        running: dict[Any, tuple[int, _Attempt[ItemT]]] = {}  # ref of the item's result → (actor, attempt)
        idle: list[int] = []  # one entry per free item place of a live actor
        actors: list[Any] = []
        dead: set[int] = set()
        failed_starts: list[str] = []

        def start_actor() -> None:
            actors.append(actor_class.remote(make_state, run_item, options.num_gpus_per_worker == 0))
            starting[actors[-1].pid.remote()] = len(actors) - 1

        for _ in range(size):
            start_actor()
        try:
            while queue or running:
                while queue and idle:
                    index, attempt = idle.pop(), queue.popleft()
                    running[actors[index].run.remote(attempt.item)] = (index, attempt)
                if not running and not starting:
                    raise RuntimeError(
                        f"no Ray worker left with {len(queue)} item(s) to run: {len(failed_starts)} "
                        f"worker(s) failed to start; the last: {failed_starts[-1] if failed_starts else '?'}"
                    )
                (ref,), _ = ray.wait([*starting, *running], num_returns=1)
                if ref in starting:
                    index = starting.pop(ref)
                    try:
                        stats.worker_pids.append(int(ray.get(ref)))
                    except lost_errors as exc:
                        failed_starts.append(str(exc))
                        if len(failed_starts) <= options.max_retries:
                            start_actor()
                        continue
                    idle.extend([index] * concurrency)
                    continue
                index, attempt = running.pop(ref)
                try:
                    result = ray.get(ref)
                except lost_errors as exc:
                    first = index not in dead
                    if first:
                        dead.add(index)
                        ray.kill(actors[index], no_restart=True)  # unreachable is not always dead: never answer
                        stats.worker_deaths += 1
                        idle[:] = [i for i in idle if i != index]
                    attempt.failures += 1
                    if attempt.failures <= options.max_retries:
                        stats.retries += 1
                        queue.appendleft(attempt)
                    else:
                        stats.lost += 1
                        message = (
                            f"the Ray worker running this episode died {attempt.failures} time(s); "
                            f"last: {_first_line(exc)}"
                        )
                        yield attempt.item, lost_result(attempt.item, message)
                    if first and (queue or any(i == index for i, _ in running.values())):
                        start_actor()  # keep the pool's size while work remains (its other items return)
                    continue
                stats.completed += 1
                idle.append(index)
                yield attempt.item, result
        finally:
            for actor in actors:
                ray.kill(actor, no_restart=True)


# ---------------------------------------------------------------------------------------------- harness
def _run_in_loop(loop: SharedEpisodeLoop, episode: Episode) -> dict[str, Any]:
    """Actor side: the episode joins the actor's episode loop."""
    return loop.run_episode(episode)


def lost_record(episode: Episode, message: str) -> dict[str, Any]:
    """The record of an episode whose every attempt killed its worker: the runner's error record, with the
    error ``WorkerLostError: message`` (retried on resume like any error)."""
    return error_record(episode, f"{WorkerLostError.__name__}: {message}")


def run_episodes_ray(
    episodes: Sequence[Episode],
    source: PolicySource,
    out_dir: str | os.PathLike[str],
    settings: EnvSettings | None = None,
    options: RayOptions | None = None,
    progress: bool = True,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    stats: RaySweepStats | None = None,
    *,
    max_attempts: int = MAX_ATTEMPTS,
    setup: Mapping[str, Any] | None = None,
    envs_per_worker: int = 1,
) -> list[dict[str, Any]]:
    """:func:`eval_libero.run.runner.run_episodes` with the episodes run on Ray actors.

    Same contract: episodes already in ``out_dir/results.jsonl`` are skipped, each new record is appended (one
    complete, fsynced line) as it arrives, and every record of the requested episodes is returned, in their
    order.

    Args:
        episodes: from :func:`eval_libero.run.planning.plan_episodes`.
        source: the resolved ``--policy`` (pickled to the actors, which bind it to their own environments).
        out_dir: output folder (created).
        settings: environment/perturbation settings.
        options: the Ray cluster, pool and per-worker resources (default: 2 local workers of 1 CPU).
        progress: show a tqdm progress bar (worker deaths and retries in its postfix).
        on_record: called with each new record after it is written.
        stats: filled in with the workers' pids, deaths and retries.
        max_attempts: attempts in all (over resumes) of an episode that keeps ending in an error.
        setup: the run's setup (default: :func:`eval_libero.run.records.run_setup`); see
            :func:`eval_libero.run.records.check_resume`.
        envs_per_worker: environments each actor steps in lockstep (a
            :class:`~eval_libero.run.loop.SharedEpisodeLoop`, ``envs_per_worker`` episodes in flight per actor).
    """
    settings = settings or EnvSettings()
    setup = setup if setup is not None else run_setup(source, settings, episodes, envs_per_worker)
    options = options or RayOptions()
    stats = stats if stats is not None else RaySweepStats()

    def run_todo(todo: Sequence[Episode]) -> Iterator[dict[str, Any]]:
        make_state = functools.partial(SharedEpisodeLoop, source, settings, envs_per_worker)
        stream = schedule_on_ray(
            batch_order(todo),
            make_state,
            _run_in_loop,
            options,
            lost_result=lost_record,
            stats=stats,
            concurrency=envs_per_worker,
        )
        with closing(stream):  # stops the actors (and a private Ray) even if writing fails
            for _, record in stream:
                yield record

    def postfix(record: Mapping[str, Any]) -> str:
        return (
            f"{record['method']} P={record['P']:g} task={record['task']} "
            f"worker deaths={stats.worker_deaths} retries={stats.retries}"
        )

    return record_episodes(
        episodes,
        out_dir,
        run_todo,
        setup=setup,
        max_attempts=max_attempts,
        progress=progress,
        on_record=on_record,
        desc="episodes (ray)",
        postfix=postfix,
    )
