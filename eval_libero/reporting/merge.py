"""A study's records: read from its folder, merged across studies and from run folders, and paired.

* :func:`read_records` reads a results file (a study's or a run folder's) with the run folders' parser, one record
  per :func:`record_identity` (run setup and episode key; the last one wins), each checked against the record schema;
* :func:`load_study` reads a study folder (its plan, :mod:`eval_libero.reporting.study`; its records; its traces,
  :mod:`eval_libero.reporting.traces`) and refuses a record that matches two arms or a trace without its record;
* :func:`load_studies` reads every study under a folder and gives an arm with ``"from"`` its source study's records
  of that arm, marked with :data:`~eval_libero.reporting.study.FROM_STUDY` (in memory only);
* :func:`reference_study_of` finds the study that holds a reference arm (the study or its ``reference_study``);
* :func:`export_records` merges run folders' records into a study's ``results.jsonl``, trimmed to
  :data:`KEPT_FIELDS`, with their traces and platforms.

Invariant: a merge never drops a committed record; withdrawing one is an explicit edit of ``results.jsonl``. Every
file is replaced atomically, and nothing is written when any record read is malformed.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from eval_libero.reporting.study import FROM_STUDY, Arm, Study, read_plan
from eval_libero.reporting.traces import TRACE_FILE, read_traces, write_traces
from eval_libero.run.lock import write_atomic
from eval_libero.run.records import parse_line
from eval_libero.run.schema import RecordError, check_record

__all__ = [
    "KEPT_FIELDS", "PLATFORM_FILE", "RESULTS_DIR", "export_records", "load_studies", "load_study", "read_platforms",
    "read_records", "record_identity", "reference_study_of",
]

RESULTS_DIR = Path("docs/results")
"""Where the study folders live (the CLI's ``--results`` default)."""

KEPT_FIELDS = (
    "key", "method", "params", "P", "task", "init", "seed", "success", "error", "steps", "model_calls", "replans",
    "attempt", "setup", "realtime", "replan_rate", "age_mean", "age_max",
    "denoiser_evals", "platform", "noise", "max_coverage", "final_coverage",
)
"""Record fields kept in ``results.jsonl`` (the per-step ``trace`` goes to ``traces.jsonl.gz`` beside it,
:mod:`eval_libero.reporting.traces`; tracebacks and videos stay under runs/)."""


def record_identity(record: Mapping[str, Any]) -> str:
    """One record per episode key *and* run setup: two setups (e.g. two policies) may run the same episode keys."""
    return json.dumps([record.get("setup"), record["key"]])


def read_records(path: Path, *, torn_tail: bool = False) -> list[dict[str, Any]]:
    """The records of ``path`` (one per setup and key, the last one winning), each checked against the record
    schema (:mod:`eval_libero.run.schema`).

    Raises :class:`~eval_libero.run.schema.RecordError` (a ``ValueError``) naming ``path:line`` for a line that is not
    JSON, not valid UTF-8 or a record the schema rejects. ``torn_tail``: a last line without its newline that is
    not complete JSON (the record a running ``sgac-eval`` is writing) is skipped instead.
    """
    records: dict[Any, dict[str, Any]] = {}
    if not path.is_file():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    for number, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        record, reason = parse_line(raw)  # the run folders' parser: one reading of every results file
        if record is None:
            if torn_tail and number == len(lines) and reason.startswith("not a complete JSON"):
                continue  # no newline after it: still being written
            raise RecordError(reason, str(path), number)
        records[record_identity(record)] = record
    return list(records.values())


def load_study(folder: Path) -> Study:
    """Read ``folder/study.json`` (:func:`~eval_libero.reporting.study.read_plan`), ``folder/results.jsonl`` and
    ``folder/traces.jsonl.gz``.

    Raises:
        ValueError: a malformed plan (naming ``study.json``); a record the schema rejects (a
            :class:`~eval_libero.run.schema.RecordError`, naming ``results.jsonl`` and the line); a record that
            matches two arms; a trace without its record.
    """
    spec, arms = read_plan(folder)
    records = read_records(folder / "results.jsonl")
    for r in records:
        hits = [a.label for a in arms if a.matches(r)]
        if len(hits) > 1:
            raise ValueError(f"{folder / 'results.jsonl'}: record {r['key']} matches arms {hits}; list more params")
    traces = read_traces(folder / TRACE_FILE)
    orphans = sorted(set(traces) - {record_identity(r) for r in records})
    if orphans:
        raise ValueError(
            f"{folder / TRACE_FILE}: {len(orphans)} traces have no record in results.jsonl, e.g. {orphans[0]}"
        )
    return Study(folder.name, folder, spec, arms, records, traces)


def load_studies(results_dir: Path = RESULTS_DIR) -> dict[str, Study]:
    """Every study folder under ``results_dir`` (those with a ``study.json``), ordered by ``order`` then name."""
    folders = sorted(p.parent for p in results_dir.glob("*/study.json"))
    studies = [load_study(f) for f in folders]
    studies.sort(key=lambda s: (s.spec.get("order", 100), s.name))
    by_name = {s.name: s for s in studies}
    for study in studies:  # arms with "from": import the source study's records of that arm (in memory only)
        for arm in study.arms:
            if arm.source is None:
                continue
            if arm.source not in by_name or arm.source == study.name:
                raise ValueError(f"{study.folder / 'study.json'}: arm {arm.label!r} takes its records from "
                                 f"{arm.source!r}, which is no other study under {results_dir}")
            own = Arm(arm.label, arm.method, arm.params, arm.where)
            study.records += [{**r, FROM_STUDY: arm.source} for r in by_name[arm.source].records if own.matches(r)]
    return by_name


def reference_study_of(studies: Mapping[str, Study], study: Study, label: str) -> Study:
    """The study holding the reference arm ``label`` that ``study``'s arms are paired against: ``study`` itself, or
    the study its ``reference_study`` names; ``ValueError`` naming ``study.json`` when neither has that arm."""
    if any(a.label == label for a in study.arms):
        return study
    other = study.spec.get("reference_study")
    if other in studies and any(a.label == label for a in studies[other].arms):
        return studies[other]
    raise ValueError(f"{study.folder / 'study.json'}: reference {label!r} is no arm of it or of its reference_study")


PLATFORM_FILE = "platforms.json"
"""Beside a study's records: platform id → what it is (CPU, torch / numpy / MuJoCo releases), from the run folders'
``run_config.json`` (:func:`eval_libero.run.records.platform_info`)."""


def read_platforms(study_dir: Path) -> dict[str, dict[str, str]]:
    """A study folder's :data:`PLATFORM_FILE` (platform id → what it is), or ``{}`` when it has none."""
    path = study_dir / PLATFORM_FILE
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


def _run_platform(run_dir: Path) -> tuple[str, dict[str, str]] | None:
    """The platform a run folder's latest invocation recorded in its ``run_config.json``, or ``None``."""
    path = Path(run_dir) / "run_config.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8")).get("platform")
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(info, Mapping) or "id" not in info:
        return None
    return str(info["id"]), {k: str(v) for k, v in info.items() if k != "id"}


def export_records(run_dirs: Sequence[Path], study_dir: Path) -> int:
    """Merge the runs' records into ``study_dir/results.jsonl`` trimmed to :data:`KEPT_FIELDS`; returns the number
    of records the file then holds.

    The file keeps every record it already had (a fresh clone's run folders hold only what ran there, and committed
    episodes must never be lost); a run's record replaces the file's record of the same run setup and key. The
    current one per run setup and key is written, sorted, so the file diffs cleanly as it grows. Withdrawing
    records is therefore an explicit edit of the file, never a side effect of an export.

    Every record read (the study file's and the runs') and written is checked against the record schema
    (:mod:`eval_libero.run.schema`): a malformed one raises :class:`~eval_libero.run.schema.RecordError` naming its file
    and line and nothing is written; only a run's torn last line (a record still being written) is skipped. The
    file is replaced atomically.
    """
    target = study_dir / "results.jsonl"
    latest = {record_identity(r): {k: r[k] for k in KEPT_FIELDS if k in r} for r in read_records(target)}
    traces = read_traces(study_dir / TRACE_FILE)
    platforms = read_platforms(study_dir)
    for run_dir in run_dirs:
        source = Path(run_dir) / "results.jsonl"
        if not source.is_file():
            raise ValueError(f"--from: no results.jsonl in {str(run_dir)!r}")
        known = _run_platform(Path(run_dir))
        if known is not None:
            platforms[known[0]] = known[1]
        for record in read_records(source, torn_tail=True):  # a malformed record refuses the whole export
            ident = record_identity(record)
            trimmed = {k: record[k] for k in KEPT_FIELDS if k in record}
            if record.get("trace") is not None:
                traces[ident] = record["trace"]
            elif latest.get(ident) != trimmed:  # another run of the episode, without a trace: the old one is stale
                traces.pop(ident, None)  # (a run seeded from the committed records holds them without traces)
            latest[ident] = trimmed
    for record in latest.values():  # the trimmed records must still be records
        check_record(record, str(target), None)
    lines = [json.dumps(latest[k], sort_keys=True, allow_nan=False) for k in sorted(latest)]
    write_atomic(target, "".join(line + "\n" for line in lines))
    write_traces(study_dir / TRACE_FILE, {k: v for k, v in traces.items() if k in latest})
    used = {r["platform"] for r in latest.values() if r.get("platform")}
    if used:
        kept = {k: platforms.get(k, {}) for k in sorted(used)}
        write_atomic(study_dir / PLATFORM_FILE, json.dumps(kept, indent=1, sort_keys=True) + "\n")
    return len(lines)
