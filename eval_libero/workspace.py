"""The episode loop and the per-worker workspace it runs in.

A :class:`Workspace` is what one worker (the main process, a pool process or a Ray actor) holds for a whole run:
the policy's model, **loaded once** (:meth:`~eval_libero.policies.PolicySource.load_shared`) and reused for every
task, one environment at a time (rebuilt when the task changes; only the environment and the policy's binding to
it change) and the method runs (executor, guidance handle) built on the bound policy. At most one guided method
is installed on the model at any time.

:func:`run_episode` runs one episode in a workspace and returns its record (see :mod:`eval_libero.records` for
the fields). It never raises: an exception — a policy crash, a diverged simulation, a workspace that could not be
built — becomes the record's ``error`` (``"Type: text"``) and ``traceback``. :func:`error_record` builds the same
record for an episode that never ran (the Ray backend's lost workers).

Determinism: the environment is rebuilt from the init state (LIBERO's hard reset creates a fresh MuJoCo model),
the plate's heading and torch's RNG are seeded from the episode seed, so a record depends only on the episode.

Real time (``settings.realtime``): the method's executor runs inside
:class:`~sgac_vla.realtime.RealtimeExecutor`, so the simulator keeps stepping while a call is in flight; the
record gains the ``realtime`` fields (:mod:`eval_libero.realtime`).
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eval_libero.env import LiberoSpatialEnv
from eval_libero.methods import MethodRun, build_method
from eval_libero.moving_target import MovingTarget, heading_from_seed
from eval_libero.planning import EnvSettings, Episode
from eval_libero.policies import EpisodePolicy, PolicySource
from eval_libero.realtime import RealtimeSettings, realtime_executor, realtime_fields
from eval_libero.video import video_name, write_video
from sgac_vla.executors import ChunkExecutor
from sgac_vla.realtime import RealtimeExecutor

__all__ = ["TRACED_METHODS", "TimedPolicy", "Workspace", "error_record", "latency_percentiles", "run_episode"]

TRACED_METHODS = frozenset({"ac", "sg+ac"})
"""Methods whose records carry the per-step ``trace`` (replanned flags, similarity)."""

_UNLOADED = object()


def latency_percentiles(latencies_s: Sequence[float]) -> tuple[float, float]:
    """p50 and p95 of model-call latencies, in milliseconds (NaN when there were no calls)."""
    if not latencies_s:
        return math.nan, math.nan
    ms = np.asarray(latencies_s, dtype=np.float64) * 1000.0
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


class TimedPolicy(EpisodePolicy):
    """Wraps a bound policy and records each call's wall time (model latency, seconds)."""

    def __init__(self, inner: EpisodePolicy) -> None:
        self.inner = inner
        self.model = inner.model
        self.weak_checkpoint = inner.weak_checkpoint
        self.action_stats = inner.action_stats
        self.latencies: list[float] = []

    def reset(self) -> None:
        self.latencies = []
        self.inner.reset()

    def observe(self, obs: Mapping[str, Any]) -> None:
        self.inner.observe(obs)

    def __call__(self, obs: Mapping[str, Any]) -> torch.Tensor:
        start = time.perf_counter()
        out = self.inner(obs)
        self.latencies.append(time.perf_counter() - start)
        return out

    def sample(self, obs: Mapping[str, Any], n: int) -> torch.Tensor:
        start = time.perf_counter()
        out = self.inner.sample(obs, n)
        self.latencies.append(time.perf_counter() - start)
        return out

    def chunk_rtc(
        self,
        obs: Mapping[str, Any],
        inference_delay: int,
        prev_chunk_left_over: torch.Tensor | None,
        options: Mapping[str, Any],
    ) -> torch.Tensor:
        start = time.perf_counter()
        out = self.inner.chunk_rtc(obs, inference_delay, prev_chunk_left_over, options)
        self.latencies.append(time.perf_counter() - start)
        return out

    def sample_with(self, model: Any, obs: Mapping[str, Any], n: int) -> torch.Tensor:
        # BID's weak samples belong to the same query as the strong ones: their time joins that query's
        start = time.perf_counter()
        out = self.inner.sample_with(model, obs, n)
        elapsed = time.perf_counter() - start
        if self.latencies:
            self.latencies[-1] += elapsed
        else:
            self.latencies.append(elapsed)
        return out


class Workspace:
    """One worker's state for a run: the model (loaded once), the current task's environment and method runs.

    Args:
        source: the resolved ``--policy``.
        settings: the run's environment settings.
        shared: what ``source.load_shared()`` returned, when the caller loaded it already (the CLI does, to check
            the checkpoint before the first episode); by default it is loaded on the first :meth:`get`.

    Attributes:
        loads: how often this workspace loaded the policy's model (1 for a whole run, whatever the tasks).
    """

    def __init__(self, source: PolicySource, settings: EnvSettings, shared: Any = _UNLOADED) -> None:
        self.source = source
        self.settings = settings
        self.loads = 0
        self._shared = shared
        self._task: int | None = None
        self._env: LiberoSpatialEnv | None = None
        self._policy: TimedPolicy | None = None
        self._runs: dict[str, MethodRun] = {}

    @property
    def loaded(self) -> bool:
        """Whether the model is loaded (given, or loaded by a :meth:`get`)."""
        return self._shared is not _UNLOADED

    @property
    def shared(self) -> Any:
        """What ``source.load_shared()`` returned (raises ``RuntimeError`` before it is loaded)."""
        if self._shared is _UNLOADED:
            raise RuntimeError("the workspace has not loaded its model yet")
        return self._shared

    def _close_task(self) -> None:
        for run in self._runs.values():
            run.close()
        self._runs.clear()
        if self._env is not None:
            self._env.close()  # one environment at a time keeps memory flat
        self._env, self._policy, self._task = None, None, None

    def get(self, episode: Episode) -> tuple[LiberoSpatialEnv, TimedPolicy, MethodRun]:
        """The environment, bound policy and method run for ``episode`` (built or reused)."""
        if self._shared is _UNLOADED:
            self._shared = self.source.load_shared()
            self.loads += 1
        if episode.task != self._task:
            self._close_task()
            s = self.settings
            mode = "camera" if s.video_dir is not None else self.source.obs_mode
            env = LiberoSpatialEnv(
                episode.task, mode, s.image_size, s.max_steps, s.num_wait_steps, convention=s.convention
            )
            self._env, self._task = env, episode.task
            self._policy = TimedPolicy(self.source.bind_shared(env, self._shared))
        assert self._env is not None and self._policy is not None
        label = episode.method.label
        # several guided methods patch the same model: only the current one may be installed, and it is
        # installed only after the others are removed (a model cannot be guided twice)
        for other, run in list(self._runs.items()):
            if other != label and run.handle is not None:
                run.close()
                del self._runs[other]
        if label not in self._runs:
            self._runs[label] = build_method(episode.method, self._policy)
        return self._env, self._policy, self._runs[label]

    def close(self) -> None:
        """Remove guidance, close the environment and drop the model."""
        self._close_task()
        self._shared = _UNLOADED


def _base_record(episode: Episode) -> dict[str, Any]:
    record: dict[str, Any] = {
        "key": episode.key,
        "method": episode.method.name,
        "params": dict(episode.method.params),
        "P": episode.P,
        "task": episode.task,
        "init": episode.init,
        "seed": episode.seed,
        "success": False,
        "steps": 0,
        "model_calls": 0,
        "replans": 0,
        "error": None,
    }
    if episode.realtime is not None:  # a real-time episode's tag (completed by realtime_fields when it ran)
        record["realtime"] = dict(episode.realtime)
    return record


def error_record(episode: Episode, error: str) -> dict[str, Any]:
    """The record of an episode that could not run: every field of :func:`run_episode`'s, ``error`` = ``error``."""
    record = _base_record(episode)
    record.update(error=error, latency_p50_ms=None, latency_p95_ms=None, wall_s=0.0)
    return record


def run_episode(episode: Episode, workspace: Workspace) -> dict[str, Any]:
    """Run one episode; any exception (a policy crash, a diverged simulation) becomes the record's ``error``."""
    start = time.perf_counter()
    frames: list[np.ndarray] | None = [] if workspace.settings.video_dir is not None else None
    record = _base_record(episode)
    policy: TimedPolicy | None = None
    run: MethodRun | None = None
    executor: ChunkExecutor | RealtimeExecutor | None = None
    try:
        env, policy, run = workspace.get(episode)
        executor = run.executor
        torch.manual_seed(episode.seed)
        s = workspace.settings
        target = None
        if episode.P > 0:
            target = MovingTarget(episode.P, heading_from_seed(episode.seed), start=s.start, bounds=s.bounds)
        obs = env.reset(episode.init, seed=episode.seed % (2**31), target=target)
        policy.reset()
        run.reset()
        if s.realtime is not None:  # the world keeps moving while the policy computes (eval_libero.realtime)
            executor = realtime_executor(
                run.executor, s.realtime, episode.method.name, prefetch=bool(episode.method.params.get("prefetch"))
            )
        elif episode.method.name == "rtc":  # real-time chunking with no delay in the paused world
            executor = realtime_executor(run.executor, RealtimeSettings(), "rtc")
        while True:
            policy.observe(obs)
            if frames is not None:
                frame = env.video_frame()  # upright agentview, whatever the observation convention
                if frame is not None:
                    frames.append(frame)
            action = executor.step(obs)
            result = env.step(action[0].detach().cpu().numpy())
            obs = result.obs
            if result.done:
                record["success"] = bool(result.success)
                break
    except Exception as exc:  # noqa: BLE001 - an episode's crash is data, the run goes on
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=5)
    finally:
        close_record(
            record, episode, executor, workspace.settings, frames, policy.latencies if policy is not None else [], start
        )
    return record


def close_record(
    record: dict[str, Any],
    episode: Episode,
    executor: Any,
    settings: EnvSettings,
    frames: list[np.ndarray] | None,
    latencies: Sequence[float],
    start: float,
) -> None:
    """Fill in what an episode's executor, video and timing give its record (both episode loops end with this).

    ``executor``: the episode's executor (``None`` when the episode failed before building it); ``frames``: the
    video frames (written to ``settings.video_dir``); ``latencies``: model-call wall times in seconds; ``start``:
    the episode's ``time.perf_counter()`` start.
    """
    if executor is not None:
        trace = executor.trace
        record["steps"] = len(trace)
        record["model_calls"] = executor.num_queries
        record["replans"] = int(sum(int(t.replanned[0]) for t in trace))
        if episode.method.name in TRACED_METHODS:
            sims = [float(t.similarity[0]) for t in trace]
            record["trace"] = {
                "replanned": [bool(t.replanned[0]) for t in trace],
                "similarity": [None if math.isnan(v) else v for v in sims],
            }
        if isinstance(executor, RealtimeExecutor) and settings.realtime is not None:
            record.update(realtime_fields(executor, settings.realtime, episode.method.name))
    if frames:
        try:
            video = write_video(frames, Path(str(settings.video_dir)) / video_name(episode))
            record["video"] = str(video)
        except Exception as exc:  # noqa: BLE001 - a failed video must not lose the episode's result
            record["video_error"] = f"{type(exc).__name__}: {exc}"
    p50, p95 = latency_percentiles(latencies)
    record["latency_p50_ms"] = None if math.isnan(p50) else p50
    record["latency_p95_ms"] = None if math.isnan(p95) else p95
    record["wall_s"] = time.perf_counter() - start
