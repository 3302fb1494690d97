"""Run evaluation episodes: a resumable, append-only ``results.jsonl`` and optional worker processes.

An episode is identified by (method + parameters, P, task, init index, seed); :func:`episode_key` turns that into
the string stored with each result. :func:`run_episodes` skips keys already in ``results.jsonl`` and appends one
complete JSON line per finished episode (write, flush, fsync), so a run killed at any instant — SIGKILL included
— loses at most the episodes in flight, and rerunning with the same output folder finishes the rest; a
truncated last line left by the kill is ignored on reading and overwritten.

Every episode is deterministic given its identity: the environment is rebuilt from the init state (LIBERO's hard
reset creates a fresh MuJoCo model), the plate's heading and torch's RNG are seeded from the episode seed. So
results do not depend on the worker count or on which worker ran which episode. Workers are ``spawn``-ed
processes, each keeping one environment per task it has seen; the parent alone writes ``results.jsonl``.

One record (JSON object) per episode:

``key, method, params, P, task, init, seed, success, steps, model_calls, replans, wall_s, latency_p50_ms,
latency_p95_ms, error`` (``null`` or the exception text) and, for AC-based methods, ``trace`` with the per-step
``replanned`` flags and ``similarity`` values.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import closing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eval_libero.env import MAX_STEPS, NUM_WAIT_STEPS, LiberoSpatialEnv, check_task
from eval_libero.methods import MethodRun, MethodSpec, build_method
from eval_libero.moving_target import Bounds, MovingTarget, StartRule, heading_from_seed
from eval_libero.policies import EpisodePolicy, PolicySource

__all__ = [
    "RESULTS_FILE",
    "EnvSettings",
    "Episode",
    "episode_key",
    "episode_seed",
    "latency_percentiles",
    "plan_episodes",
    "read_results",
    "run_episode",
    "run_episodes",
]

RESULTS_FILE = "results.jsonl"
_TRACED_METHODS = frozenset({"ac", "sg+ac"})


@dataclass(frozen=True)
class EnvSettings:
    """Environment and perturbation settings shared by all episodes of a run."""

    max_steps: int = MAX_STEPS
    num_wait_steps: int = NUM_WAIT_STEPS
    image_size: int = 128
    start: StartRule = "first_step"
    bounds: Bounds = field(default_factory=Bounds)
    video_dir: str | None = None
    """Write an MP4 of the agentview camera per episode here (renders cameras even for low-dim policies)."""


@dataclass(frozen=True)
class Episode:
    """One episode to run: its identity fields."""

    method: MethodSpec
    P: float
    task: int
    init: int
    seed: int

    @property
    def key(self) -> str:
        return episode_key(self.method.label, self.P, self.task, self.init, self.seed)


def episode_key(method_label: str, P: float, task: int, init: int, seed: int) -> str:  # noqa: N803 - P is the paper's name
    """The identity string of an episode (stable across runs and processes)."""
    return json.dumps([method_label, float(P), int(task), int(init), int(seed)])


def episode_seed(base_seed: int, task: int, init: int) -> int:
    """The per-episode seed derived from a ``--seeds`` value: independent of run order and worker count."""
    return int(np.random.SeedSequence([int(base_seed), int(task), int(init)]).generate_state(1)[0])


def plan_episodes(
    methods: Sequence[MethodSpec],
    levels: Sequence[float],
    tasks: Sequence[int],
    episodes: int,
    seeds: Sequence[int],
) -> list[Episode]:
    """All episodes of a run, ordered task-major (workers then reuse their environments)."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes (init states per task) must be an int >= 1, got {episodes!r}")
    for level in levels:
        if isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level) or level < 0:
            raise ValueError(f"perturbation level P must be a finite number >= 0 (cm/s), got {level!r}")
    out = []
    for task in tasks:
        check_task(task)
        for init in range(episodes):
            for base in seeds:
                for level in levels:
                    for spec in methods:
                        seed = episode_seed(base, task, init)
                        out.append(Episode(method=spec, P=float(level), task=task, init=init, seed=seed))
    return out


def latency_percentiles(latencies_s: Sequence[float]) -> tuple[float, float]:
    """p50 and p95 of model-call latencies, in milliseconds (NaN when there were no calls)."""
    if not latencies_s:
        return math.nan, math.nan
    ms = np.asarray(latencies_s, dtype=np.float64) * 1000.0
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


class _TimedPolicy(EpisodePolicy):
    """Wraps a policy and records each call's wall time (model latency)."""

    def __init__(self, inner: EpisodePolicy) -> None:
        self.inner = inner
        self.model = inner.model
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


class _Workspace:
    """Per-process cache: one environment, bound policy and method runs per task."""

    def __init__(self, source: PolicySource, settings: EnvSettings) -> None:
        self.source = source
        self.settings = settings
        self._envs: dict[int, tuple[LiberoSpatialEnv, _TimedPolicy, dict[str, MethodRun]]] = {}

    def get(self, episode: Episode) -> tuple[LiberoSpatialEnv, _TimedPolicy, MethodRun]:
        if episode.task not in self._envs:
            for env, _, runs in self._envs.values():  # one environment at a time keeps memory flat
                for run in runs.values():
                    run.close()
                env.close()
            self._envs.clear()
            s = self.settings
            mode = "camera" if s.video_dir is not None else self.source.obs_mode
            env = LiberoSpatialEnv(episode.task, mode, s.image_size, s.max_steps, s.num_wait_steps)
            self._envs[episode.task] = (env, _TimedPolicy(self.source.bind(env)), {})
        env, policy, runs = self._envs[episode.task]
        label = episode.method.label
        # several guided methods patch the same model: only the current one may be installed, and it is
        # installed only after the others are removed (a model cannot be guided twice)
        for other, run in list(runs.items()):
            if other != label and run.handle is not None:
                run.close()
                del runs[other]
        if label not in runs:
            runs[label] = build_method(episode.method, policy)
        return env, policy, runs[label]

    def close(self) -> None:
        for env, _, runs in self._envs.values():
            for run in runs.values():
                run.close()
            env.close()
        self._envs.clear()


def video_name(episode: Episode) -> str:
    """File name of an episode's video: method, P, task, init, seed."""
    return f"{episode.method.name}_P{episode.P:g}_task{episode.task}_init{episode.init}_seed{episode.seed}.mp4"


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike[str], fps: int = 20) -> Path:
    """Encode ``(H, W, 3)`` uint8 frames as an H.264 MP4 at ``fps`` (PyAV)."""
    import av

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames[0].shape[:2]
    with av.open(str(out), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width - width % 2, height - height % 2, "yuv420p"
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image[: stream.height, : stream.width]))
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return out


def run_episode(episode: Episode, workspace: _Workspace) -> dict[str, Any]:
    """Run one episode; any exception (a policy crash, a diverged simulation) becomes a failed record."""
    start = time.perf_counter()
    frames: list[np.ndarray] | None = [] if workspace.settings.video_dir is not None else None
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
    policy: _TimedPolicy | None = None
    run: MethodRun | None = None
    try:
        env, policy, run = workspace.get(episode)
        torch.manual_seed(episode.seed)
        s = workspace.settings
        target = None
        if episode.P > 0:
            target = MovingTarget(episode.P, heading_from_seed(episode.seed), start=s.start, bounds=s.bounds)
        obs = env.reset(episode.init, seed=episode.seed % (2**31), target=target)
        policy.reset()
        run.reset()
        while True:
            policy.observe(obs)
            if frames is not None and "observation.images.agentview" in obs:
                frames.append(obs["observation.images.agentview"])
            action = run.executor.step(obs)
            result = env.step(action[0].detach().cpu().numpy())
            obs = result.obs
            if result.done:
                record["success"] = bool(result.success)
                break
    except Exception as exc:  # noqa: BLE001 - an episode's crash is data, the run goes on
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=5)
    finally:
        if run is not None:
            trace = run.executor.trace
            record["steps"] = len(trace)
            record["model_calls"] = run.executor.num_queries
            record["replans"] = int(sum(int(t.replanned[0]) for t in trace))
            if episode.method.name in _TRACED_METHODS:
                sims = [float(t.similarity[0]) for t in trace]
                record["trace"] = {
                    "replanned": [bool(t.replanned[0]) for t in trace],
                    "similarity": [None if math.isnan(v) else v for v in sims],
                }
        if frames:
            try:
                video = write_video(frames, Path(str(workspace.settings.video_dir)) / video_name(episode))
                record["video"] = str(video)
            except Exception as exc:  # noqa: BLE001 - a failed video must not lose the episode's result
                record["video_error"] = f"{type(exc).__name__}: {exc}"
    p50, p95 = latency_percentiles(policy.latencies if policy is not None else [])
    record["latency_p50_ms"] = None if math.isnan(p50) else p50
    record["latency_p95_ms"] = None if math.isnan(p95) else p95
    record["wall_s"] = time.perf_counter() - start
    return record


# ---------------------------------------------------------------------------------------------- results file
def read_results(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Complete records of ``results.jsonl`` (a truncated or corrupt line — an interrupted write — is skipped)."""
    file = Path(path)
    if not file.is_file():
        return []
    out = []
    with file.open("rb") as stream:
        for line in stream:
            if not line.endswith(b"\n"):
                break
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict) and "key" in record:
                out.append(record)
    return out


def _repair_tail(path: Path) -> None:
    """Cut a partial last line (left by a kill mid-write) so appends start on a fresh line."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with path.open("r+b") as stream:
            stream.truncate(data.rfind(b"\n") + 1)


class _ResultsWriter:
    def __init__(self, path: Path) -> None:
        _repair_tail(path)
        self._stream = path.open("ab")

    def write(self, record: Mapping[str, Any]) -> None:
        self._stream.write((json.dumps(record, allow_nan=False, default=_json_default) + "\n").encode())
        self._stream.flush()
        os.fsync(self._stream.fileno())

    def close(self) -> None:
        self._stream.close()


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to results.jsonl")


# ---------------------------------------------------------------------------------------------- workers
_WORKER: _Workspace | None = None


def _worker_init(source: PolicySource, settings: EnvSettings) -> None:
    global _WORKER
    torch.set_num_threads(1)
    _WORKER = _Workspace(source, settings)


def _worker_run(episode: Episode) -> dict[str, Any]:
    assert _WORKER is not None
    return run_episode(episode, _WORKER)


def _run_serial(episodes: Iterable[Episode], source: PolicySource, settings: EnvSettings) -> Iterator[dict[str, Any]]:
    workspace = _Workspace(source, settings)
    try:
        for episode in episodes:
            yield run_episode(episode, workspace)
    finally:
        workspace.close()


def _run_parallel(
    episodes: Sequence[Episode], source: PolicySource, settings: EnvSettings, workers: int
) -> Iterator[dict[str, Any]]:
    ctx = mp.get_context("spawn")
    # one episode per hand-out, so each record is written (and survives a kill) as soon as it finishes; handing
    # them out in task order keeps the workers on the same task, so environments are rarely rebuilt
    ordered = sorted(episodes, key=lambda e: e.task)
    with ctx.Pool(workers, initializer=_worker_init, initargs=(source, settings)) as pool:
        yield from pool.imap_unordered(_worker_run, ordered, chunksize=1)


def run_episodes(
    episodes: Sequence[Episode],
    source: PolicySource,
    out_dir: str | os.PathLike[str],
    settings: EnvSettings | None = None,
    workers: int = 1,
    progress: bool = True,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the episodes not yet in ``out_dir/results.jsonl``; returns every record of the requested episodes.

    Args:
        episodes: from :func:`plan_episodes`.
        source: the resolved ``--policy``.
        out_dir: output folder (created); ``results.jsonl`` in it is appended to.
        settings: environment/perturbation settings.
        workers: worker processes (``1``: run in this process).
        progress: show a tqdm progress bar.
        on_record: called with each new record after it is written.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    settings = settings or EnvSettings()

    def run_todo(todo: Sequence[Episode]) -> Iterator[dict[str, Any]]:
        if workers == 1 or len(todo) <= 1:
            return _run_serial(todo, source, settings)
        return _run_parallel(todo, source, settings, min(workers, len(todo)))

    return record_episodes(episodes, out_dir, run_todo, progress=progress, on_record=on_record)


def _default_postfix(record: Mapping[str, Any]) -> str:
    return f"{record['method']} P={record['P']:g} task={record['task']}"


def record_episodes(
    episodes: Sequence[Episode],
    out_dir: str | os.PathLike[str],
    run_todo: Callable[[Sequence[Episode]], Iterator[dict[str, Any]]],
    *,
    progress: bool = True,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    desc: str = "episodes",
    postfix: Callable[[Mapping[str, Any]], str] = _default_postfix,
) -> list[dict[str, Any]]:
    """Resume-safe recording shared by every backend: skip what ``results.jsonl`` holds, run the rest, append.

    Args:
        episodes: the requested episodes (duplicates by key are run once).
        out_dir: output folder (created); ``results.jsonl`` in it is appended to, one fsynced line per record.
        run_todo: the backend: given the episodes still to run, yields their records in any order; it is
            closed (``close()``) when recording stops, also on an error.
        progress: show a tqdm progress bar titled ``desc`` with ``postfix(record)`` after each record.
        on_record: called with each new record after it is written.

    Returns:
        Every record of the requested episodes (old and new), in the order of ``episodes``.
    """
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / RESULTS_FILE
    wanted = {e.key for e in episodes}
    done = {r["key"]: r for r in read_results(path) if r["key"] in wanted}
    todo = [e for e in dict((e.key, e) for e in episodes).values() if e.key not in done]
    writer = _ResultsWriter(path)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(wanted), initial=len(done), desc=desc, unit="ep", dynamic_ncols=True)
    try:
        with closing(run_todo(todo)) as stream:
            for record in stream:
                writer.write(record)
                done[record["key"]] = record
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(postfix(record))
                if on_record is not None:
                    on_record(record)
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    return [done[e.key] for e in episodes if e.key in done]


def settings_dict(settings: EnvSettings) -> dict[str, Any]:
    """``settings`` as plain data (for the run's ``config.json``)."""
    return asdict(settings)
