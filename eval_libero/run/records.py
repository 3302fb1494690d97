"""``results.jsonl``: the run's append-only record file, its setup, and resume.

Writing. One JSON line per finished episode attempt, written whole, flushed and fsynced by one process (the
driver) alone, so a run killed at any instant — SIGKILL included — loses at most the episodes in flight.

Reading (:func:`read_history`, :func:`read_results`) survives any byte sequence: a line that is not a complete
record (a torn write, NUL bytes left by a crash, invalid UTF-8, JSON that is not a record, lacks a field or has a
field the record schema rejects) is skipped with a :class:`ResultsFileWarning` giving its line number; NUL bytes
and blanks around a record are ignored; a complete last record that only lacks its newline is kept (and the
newline is added before the next append, while a torn last line is cut off).

Records (one JSON object per line): ``key, method, params, P, task, init, seed, success, steps, model_calls,
replans, wall_s, latency_p50_ms, latency_p95_ms, error`` (``null`` or the exception text), ``traceback`` (with an
error), ``trace`` (AC methods: per-step ``replanned``, ``similarity``), ``video`` (with ``--video``), and, written
by :func:`record_episodes`: ``setup`` (the id of the run setup), ``platform`` (:func:`platform_id`: the CPU and the
numeric libraries that ran it), ``attempt`` (1, 2, …) and, on a retry, ``previous_errors``. Records written before
``setup``/``attempt`` (or ``platform``) existed still load. The fields' types and ranges are
:mod:`eval_libero.run.schema`'s (``success`` a JSON boolean, counts integers >= 0, ...): the writer refuses a record
it rejects, the reader skips one with a warning naming the file and line.

Setup. Everything that changes an episode's outcome and is not in its key — the policy's identity (for a
checkpoint the SHA-256 of its config, weights and processor files), the environment and perturbation settings,
the contents of weak checkpoints — is the run's *setup* (:func:`run_setup`), stored in ``setup.json`` beside the
records. Resuming into a folder whose records came from another setup raises :class:`SetupMismatchError` naming
every field that differs; records are never mixed.

Platform. The same setup on another CPU or with other torch / numpy / MuJoCo releases can take another
floating-point path, and a closed-loop episode amplifies the smallest difference: two such runs of one episode agree
in distribution, not bit for bit. The platform (:func:`platform_info`) is therefore recorded with every record (its
short id) and in ``run_config.json``, but it is not part of the setup: a study may resume on another machine, and
the page says which platforms its records came from.

Resume (:func:`record_episodes`). An episode whose latest record has no error is done and is not run again. An
episode whose latest record is an error is run again, up to ``max_attempts`` attempts in all; every attempt stays in
the file, and the new record lists the earlier errors in ``previous_errors``. An episode's *current* record is its
latest one.

Seeding (:func:`seed_records`). A committed, trimmed copy of a run's records (``docs/results/<study>/results.jsonl``)
can seed a fresh output folder: its current records of *this* run's setup and planned episodes are appended, so a
resume on a fresh clone skips the episodes the copy already holds instead of running them again.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import closing
from pathlib import Path
from typing import Any

import numpy as np

from eval_libero.benchmarks.base import get_benchmark
from eval_libero.policies import PolicySource, files_sha256
from eval_libero.run.lock import refuse_symlink, write_atomic
from eval_libero.run.planning import EnvSettings, Episode
from eval_libero.run.progress import Progress
from eval_libero.run.realtime import realtime_fields
from eval_libero.run.schema import check_record, record_problem
from eval_libero.sim.video import write_video
from sgac_vla.execution import ChunkDriver

__all__ = [
    "MAX_ATTEMPTS",
    "TRACE_DIGITS",
    "RESULTS_FILE",
    "SETUP_FILE",
    "ResultsFileWarning",
    "ResultsWriter",
    "base_record",
    "SetupMismatchError",
    "check_resume",
    "close_record",
    "error_record",
    "latency_percentiles",
    "platform_id",
    "platform_info",
    "parse_line",
    "read_history",
    "read_results",
    "record_episodes",
    "repair_tail",
    "run_setup",
    "seed_records",
    "setup_id",
    "trace_fields",
    "video_name",
]

RESULTS_FILE = "results.jsonl"
SETUP_FILE = "setup.json"
MAX_ATTEMPTS = 3
"""Attempts of an episode that keeps ending in an error (its first run and two retries on resume)."""

_STRIP = b"\x00 \t\r\n"


class ResultsFileWarning(UserWarning):
    """A line of ``results.jsonl`` was skipped (its line number and the reason are in the message)."""


class SetupMismatchError(ValueError):
    """The output folder holds records of another setup (the message names what differs)."""


# ---------------------------------------------------------------------------------------------- record fields
def video_name(episode: Episode) -> str:
    """File name of an episode's video: method, P, task, init, seed."""
    return f"{episode.method.name}_P{episode.P:g}_task{episode.task}_init{episode.init}_seed{episode.seed}.mp4"


def latency_percentiles(latencies_s: Sequence[float]) -> tuple[float, float]:
    """p50 and p95 of model-call latencies, in milliseconds (NaN when there were no calls)."""
    if not latencies_s:
        return math.nan, math.nan
    ms = np.asarray(latencies_s, dtype=np.float64) * 1000.0
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def base_record(episode: Episode) -> dict[str, Any]:
    """The fields every record has before its episode runs (identity, and a not-yet-successful outcome)."""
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
    if episode.noise:  # the noise perturbation's strength σ (absent: none, as every record before it existed)
        record["noise"] = episode.noise
    return record


def error_record(episode: Episode, error: str) -> dict[str, Any]:
    """The record of an episode that could not run: every field of a finished one, ``error`` = ``error``."""
    record = base_record(episode)
    record.update(error=error, latency_p50_ms=None, latency_p95_ms=None, wall_s=0.0)
    return record


TRACE_DIGITS = 3
"""Decimals of the similarities in a record's trace."""


def trace_fields(trace: Sequence[Any], world: Sequence[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """A record's compact per-step ``trace`` and its per-episode summaries, from the driver's trace (one row) and
    the per-step world fields of the benchmark (:meth:`~eval_libero.benchmarks.base.BenchmarkEnv.world`, observed
    before each action ran).

    ``trace``: ``replanned`` (bools), ``similarity`` (AC's, rounded; ``None`` where not measured), ``age`` (the
    executed action's age in control steps, ``None`` for the idle action), and when the world was recorded one
    array per world field, in the benchmark's order (LIBERO: ``gripper`` (±1), ``hand_bowl_mm`` and
    ``bowl_plate_mm``; Push-T: ``coverage``). Summaries: ``replan_rate`` (replans per step),
    ``age_mean`` and ``age_max`` (over the steps that ran a planned action; ``None`` without one).
    """
    sims = [float(t.similarity[0]) for t in trace]
    ages = [None if t.age is None or math.isnan(float(t.age[0])) else int(t.age[0]) for t in trace]
    out: dict[str, Any] = {
        "replanned": [bool(t.replanned[0]) for t in trace],
        "similarity": [None if math.isnan(v) else round(v, TRACE_DIGITS) for v in sims],
        "age": ages,
    }
    if world:
        for name in world[0]:
            out[name] = [w[name] for w in world]
    known = [a for a in ages if a is not None]
    return {
        "trace": out,
        "replan_rate": round(sum(out["replanned"]) / len(trace), 4) if trace else 0.0,
        "age_mean": round(sum(known) / len(known), 3) if known else None,
        "age_max": max(known) if known else None,
    }


def close_record(
    record: dict[str, Any],
    episode: Episode,
    driver: ChunkDriver | None,
    settings: EnvSettings,
    frames: list[np.ndarray] | None,
    latencies: Sequence[float],
    start: float,
    world: Sequence[Mapping[str, Any]] = (),
    outcome: Mapping[str, Any] | None = None,
) -> None:
    """Fill in what an episode's driver, video and timing give its record.

    ``driver``: the episode's driver (``None`` when the episode failed before building it); ``frames``: the video
    frames (written to ``settings.video_dir``); ``latencies``: model-call wall times in seconds; ``start``: the
    episode's ``time.perf_counter()`` start; ``world``: per step, the benchmark's world fields (for the trace);
    ``outcome``: the benchmark's outcome fields (e.g. Push-T's coverage), added to the record.
    """
    if outcome:
        record.update(outcome)
    if driver is not None:
        trace = driver.trace
        record["steps"] = len(trace)
        record["model_calls"] = driver.num_queries
        record["replans"] = int(sum(int(t.replanned[0]) for t in trace))
        record.update(trace_fields(trace, world))
        if settings.realtime is not None:
            period_ms = 1000.0 / get_benchmark(settings.benchmark).control_hz
            record.update(realtime_fields(driver, settings.realtime, episode.method.name, period_ms=period_ms))
    if frames:
        try:
            fps = get_benchmark(settings.benchmark).control_hz  # real time: one frame per control step
            video = write_video(frames, Path(str(settings.video_dir)) / video_name(episode), fps=fps)
            record["video"] = str(video)
        except Exception as exc:  # noqa: BLE001 - a failed video must not lose the episode's result
            record["video_error"] = f"{type(exc).__name__}: {exc}"
    p50, p95 = latency_percentiles(latencies)
    record["latency_p50_ms"] = None if math.isnan(p50) else p50
    record["latency_p95_ms"] = None if math.isnan(p95) else p95
    record["wall_s"] = time.perf_counter() - start



# ---------------------------------------------------------------------------------------------- reading
def parse_line(line: bytes) -> tuple[dict[str, Any] | None, str]:
    """``(record, "")`` or ``(None, reason)`` for one raw line of a results file: the one parser of every reader
    (a run folder's, which skips bad lines, and a study's, :mod:`eval_libero.reporting.merge`, which refuses them).

    A line is UTF-8 JSON (a byte-order mark before it is allowed and ignored, as JSON's RFC 8259 permits a
    parser to) holding one record the schema accepts; NUL bytes and surrounding whitespace are stripped first."""
    text = line.strip(_STRIP)
    if text.startswith(b"\xef\xbb\xbf"):
        text = text[3:]
    try:
        value = json.loads(text)
    except UnicodeDecodeError:
        return None, "not UTF-8"
    except (ValueError, RecursionError):
        return None, "not a complete JSON value" + (" (NUL bytes)" if b"\x00" in line else "")
    problem = record_problem(value)  # the one record schema (eval_libero.run.schema)
    if problem is not None:
        return None, problem
    return value, ""


def read_history(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every record in the file, in file order (several per episode when it was retried).

    Unreadable lines are skipped with a :class:`ResultsFileWarning` naming the file and line number.
    """
    file = Path(path)
    if not file.is_file():
        return []
    out = []
    for number, line in enumerate(file.read_bytes().split(b"\n"), start=1):
        if not line.strip(b" \t\r"):
            continue
        record, reason = parse_line(line)
        if record is None:
            warnings.warn(f"{file}:{number}: skipped a line that is {reason}", ResultsFileWarning, stacklevel=2)
            continue
        out.append(record)
    return out


def _current(history: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    """Records per key, in the order keys first appear (the last of each list is the key's current record)."""
    by_key: dict[str, list[Mapping[str, Any]]] = {}
    for record in history:
        by_key.setdefault(record["key"], []).append(record)
    return by_key


def read_results(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The current (latest) record of every episode in the file, in the order episodes first appear.

    Survives any content; unreadable lines are skipped with a :class:`ResultsFileWarning`.
    """
    return [dict(records[-1]) for records in _current(read_history(path)).values()]


def repair_tail(path: str | os.PathLike[str]) -> None:
    """Make the file end with a newline before appending: a complete last record lacking only its newline gets
    one; a torn last line (a kill mid-write) is cut off."""
    file = Path(path)
    if not file.is_file():
        return
    data = file.read_bytes()
    if not data or data.endswith(b"\n"):
        return
    cut = data.rfind(b"\n") + 1
    record, _ = parse_line(data[cut:])
    with file.open("r+b") as stream:
        if record is not None:
            stream.seek(0, os.SEEK_END)
            stream.write(b"\n")
        else:
            stream.truncate(cut)
        stream.flush()
        os.fsync(stream.fileno())


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to results.jsonl")


class ResultsWriter:
    """Appends records to ``path``, one complete line each (written, flushed and fsynced before returning)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        refuse_symlink(path)  # a linked results file would append to (and repair_tail cut) whatever it points to
        repair_tail(path)
        self.path = Path(path)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o666)
        self._stream = os.fdopen(fd, "ab")  # noqa: SIM115 - closed by close()

    def write(self, record: Mapping[str, Any]) -> None:
        """Append ``record`` as one line; a record the schema (:mod:`eval_libero.run.schema`) rejects once written as
        JSON raises :class:`~eval_libero.run.schema.RecordError` naming the field, and nothing is written."""
        line = json.dumps(record, allow_nan=False, default=_json_default) + "\n"
        check_record(json.loads(line), path=str(self.path))
        self._stream.write(line.encode())
        self._stream.flush()
        os.fsync(self._stream.fileno())

    def close(self) -> None:
        self._stream.close()


# ---------------------------------------------------------------------------------------------- setup
def run_setup(
    source: PolicySource, settings: EnvSettings, episodes: Sequence[Episode] = (), envs_per_worker: int = 1
) -> dict[str, Any]:
    """The run's setup: policy identity, environment settings, the weak checkpoints ``episodes`` use and, when
    batched, the environments per worker (a batched call rounds differently from a call of one row).

    Returns ``{"policy": ..., "env": ..., "weak_checkpoints": {path: sha256}}`` plus ``"run": {"envs_per_worker":
    N}`` for N > 1 (plain JSON data; absent at N = 1, so setups recorded before batching existed still match), with
    ``"rows": "stacked"`` when a π0-family checkpoint's rows share one call (before that, each row had its own).
    """
    weak: dict[str, str] = {}
    for episode in episodes:
        path = episode.method.weak_checkpoint_param
        if path is not None and str(path) not in weak:
            weak[str(path)] = files_sha256(str(path))
    setup: dict[str, Any] = {"policy": source.identity(), "env": settings.outcome_fields(), "weak_checkpoints": weak}
    if envs_per_worker > 1:
        setup["run"] = {"envs_per_worker": int(envs_per_worker)}
        if source.row_family == "velocity":
            setup["run"]["rows"] = "stacked"  # π0-family rows share one call (each row's noise its own generator's)
    return setup


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def platform_info() -> dict[str, str]:
    """What ran the episodes besides the setup: ``python``, ``machine``, ``cpu`` (model name), the ``torch`` /
    ``numpy`` / ``mujoco`` releases and ``cuda`` (the first GPU's name, ``none`` without one)."""
    import importlib.metadata
    import platform

    import torch

    info = {"python": platform.python_version(), "machine": platform.machine(), "cpu": _cpu_model()}
    for name in ("torch", "numpy", "mujoco"):
        try:
            info[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            info[name] = "absent"
    info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return info


def platform_id(info: Mapping[str, str] | None = None) -> str:
    """Short stable id (8 hex digits) of :func:`platform_info` (this machine's when ``info`` is ``None``)."""
    info = platform_info() if info is None else info
    return hashlib.sha256(json.dumps(dict(info), sort_keys=True).encode()).hexdigest()[:8]


LOCATION_FIELDS = ("path",)
"""Policy identity fields that say where a checkpoint lies, not what it is (its files' SHA-256 says that): they stay
out of :func:`setup_id` and of the resume check, so the same checkpoint in another checkout (a fresh clone, a
snapshot a long run works from) is the same setup. Records written before this rule carry ids that included the
path; they still load and pair on the page, but a resume from another location runs their episodes again."""


def _located(policy: Any) -> Any:
    if isinstance(policy, Mapping) and "files_sha256" in policy:  # a checkpoint: its files identify it
        return {k: v for k, v in policy.items() if k not in LOCATION_FIELDS}
    return policy


def setup_id(setup: Mapping[str, Any]) -> str:
    """Short stable id of a setup's policy and environment (written into each record as ``setup``); a checkpoint's
    location (:data:`LOCATION_FIELDS`) is not part of it."""
    core = {"policy": _located(setup["policy"]), "env": setup["env"]}
    if setup.get("run"):
        core["run"] = setup["run"]
    return hashlib.sha256(json.dumps(core, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _flat(value: Any, prefix: str) -> dict[str, Any]:
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(_flat(item, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: value}


def _differences(old: Mapping[str, Any], new: Mapping[str, Any], weak_paths: bool) -> list[str]:
    a, b = _flat(old, ""), _flat(new, "")
    out = []
    for key in dict.fromkeys([*a, *b]):
        if key.startswith("weak_checkpoints.") and not (key in a and key in b) and not weak_paths:
            continue  # a weak checkpoint only one side uses is not a difference
        if a.get(key, "(absent)") != b.get(key, "(absent)"):
            out.append(f"{key}: {a.get(key, '(absent)')!r} -> {b.get(key, '(absent)')!r}")
    return out


def check_resume(out_dir: str | os.PathLike[str], setup: Mapping[str, Any]) -> None:
    """Refuse to add records of ``setup`` to a folder whose records come from another setup; else record it.

    Raises :class:`SetupMismatchError` naming each differing field (recorded -> now). On success ``setup.json``
    holds the setup (the union of the weak checkpoints seen), written atomically (unique temporary file and
    ``os.replace``). Check-then-write is safe only under the folder's lock (:class:`eval_libero.run.lock.OutputLock`),
    which ``sgac-eval`` holds around this call and the whole run.
    """
    folder = Path(out_dir)
    setup_file, results = folder / SETUP_FILE, folder / RESULTS_FILE
    stored: dict[str, Any] | None = None
    if setup_file.is_file():
        try:
            stored = json.loads(setup_file.read_bytes())
            if not isinstance(stored, dict) or not {"policy", "env"} <= set(stored):
                raise ValueError("not a setup")
        except (ValueError, RecursionError):
            raise SetupMismatchError(
                f"{setup_file} is unreadable, so the records in {folder} cannot be checked against this run's "
                "setup; use another output folder, or remove that folder's results.jsonl and setup.json"
            ) from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResultsFileWarning)  # reported when the records are read for the run
        history = read_history(results)
    current = setup_id(setup)
    if stored is not None:
        diffs = _differences(
            {**stored, "policy": _located(stored["policy"])}, {**setup, "policy": _located(setup["policy"])},
            weak_paths=False,
        )
        if diffs:
            raise SetupMismatchError(
                f"{folder} holds records of another setup; what differs (recorded -> now): {'; '.join(diffs)}. "
                "Use another output folder (records of two setups are never mixed)"
            )
    unknown = [r for r in history if r.get("setup") != current]
    if unknown:
        legacy = sum(1 for r in unknown if "setup" not in r)
        why = (
            f"{legacy} record(s) written without a setup (an older sgac-eval), so they cannot be checked against "
            "this run's policy and settings"
            if legacy
            else f"{len(unknown)} record(s) of setup {unknown[0]['setup']!r}, this run's is {current!r}"
        )
        raise SetupMismatchError(
            f"{folder} holds {why}. Use another output folder (the old records stay readable with read_results)"
        )
    merged = dict(setup)
    if stored is not None:
        merged["weak_checkpoints"] = {**stored.get("weak_checkpoints", {}), **setup.get("weak_checkpoints", {})}
    if merged != stored:
        folder.mkdir(parents=True, exist_ok=True)  # a unique temporary name: simultaneous writers never share one
        write_atomic(setup_file, json.dumps(merged, indent=2, sort_keys=True, default=str) + "\n")


# ---------------------------------------------------------------------------------------------- resume
def seed_records(
    out_dir: str | os.PathLike[str], source: str | os.PathLike[str], setup: Mapping[str, Any], keys: Sequence[str]
) -> int:
    """Append to ``out_dir/results.jsonl`` the current records of ``source`` (e.g. a study's committed, trimmed
    records) that belong to ``setup`` (same :func:`setup_id`) and to one of ``keys``, skipping keys the folder
    already has; returns how many were appended.

    Call it after :func:`check_resume` accepted the folder: a seeded record then resumes exactly like one the run
    wrote itself (an error is retried, anything else is done). Records of other setups are ignored, never mixed.

    Raises:
        ValueError: ``source`` is not a file.
    """
    file = Path(source)
    if not file.is_file():
        raise ValueError(f"no records file {str(file)!r} to seed {str(out_dir)!r} from")
    sid, wanted = setup_id(setup), set(keys)
    path = Path(out_dir) / RESULTS_FILE
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResultsFileWarning)
        have = set(_current(read_history(path)))
    ours = _current([r for r in read_history(file) if r.get("setup") == sid])  # a file may hold several setups
    new = [dict(v[-1]) for k, v in ours.items() if k in wanted and k not in have]
    if new:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        writer = ResultsWriter(path)
        try:
            for record in new:
                writer.write(record)
        finally:
            writer.close()
    return len(new)


def _default_postfix(record: Mapping[str, Any]) -> str:
    return f"{record['method']} P={record['P']:g} task={record['task']}"


def record_episodes(
    episodes: Sequence[Episode],
    out_dir: str | os.PathLike[str],
    run_todo: Callable[[Sequence[Episode]], Iterator[dict[str, Any]]],
    *,
    setup: Mapping[str, Any] | None = None,
    max_attempts: int = MAX_ATTEMPTS,
    progress: bool = True,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    desc: str = "episodes",
    postfix: Callable[[Mapping[str, Any]], str] = _default_postfix,
) -> list[dict[str, Any]]:
    """Resume-safe recording shared by every backend: skip what is done, run the rest, append their records.

    Args:
        episodes: the requested episodes (duplicates by key are run once).
        out_dir: output folder (created); ``results.jsonl`` in it is appended to, one fsynced line per record.
        run_todo: the backend: given the episodes still to run, yields one record per episode in any order; it
            is closed (``close()``) when recording stops, also on an error.
        setup: the run's setup (:func:`run_setup`): checked against the folder (:func:`check_resume`) and its id
            written into each record; ``None`` skips the check.
        max_attempts: attempts in all of an episode whose records are errors (>= 1).
        progress: show a progress bar titled ``desc`` with ``postfix(record)`` after each record.
        on_record: called with each new record after it is written.

    Returns:
        The current record of every requested episode (old and new), in the order of ``episodes``.
    """
    if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 1:
        raise ValueError(f"max_attempts must be an int >= 1, got {max_attempts!r}")
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / RESULTS_FILE
    sid = pid = None
    if setup is not None:
        check_resume(folder, setup)
        sid, pid = setup_id(setup), platform_id()
    unique = list({e.key: e for e in episodes}.values())
    wanted = {e.key for e in unique}
    history = {k: v for k, v in _current(read_history(path)).items() if k in wanted}

    def finished(key: str) -> bool:
        attempts = history.get(key)
        return bool(attempts) and (attempts[-1].get("error") is None or len(attempts) >= max_attempts)

    done = {k: dict(v[-1]) for k, v in history.items() if finished(k)}
    todo = [e for e in unique if e.key not in done]
    writer = ResultsWriter(path)
    bar = Progress(total=len(wanted), initial=len(done), desc=desc, enabled=progress)
    try:
        with closing(run_todo(todo)) as stream:
            for record in stream:
                earlier = history.get(record["key"], [])
                record = {**record, "attempt": len(earlier) + 1}
                if sid is not None:
                    record["setup"], record["platform"] = sid, pid
                if earlier:
                    record["previous_errors"] = [str(r.get("error")) for r in earlier]
                writer.write(record)
                done[record["key"]] = record
                bar.update(postfix(record))
                if on_record is not None:
                    on_record(record)
    finally:
        writer.close()
        bar.close()
    return [done[e.key] for e in unique if e.key in done]
