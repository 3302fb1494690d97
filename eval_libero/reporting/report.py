"""docs/RESULTS.md, generated from the committed records of every study under docs/results/.

A *study* is a folder ``docs/results/<name>/`` with

* ``study.json`` — what was planned: ``title``, ``purpose``, ``kind`` (``"table"``: arms × P; ``"sweep"``: groups of
  arms that vary one parameter), ``arms`` (``label``, ``method``, ``params`` — a record belongs to the arm whose
  method equals and whose listed params all equal the record's, and optionally ``where``: dotted record paths and
  their values, e.g. ``{"realtime.latency_ms": 100}``; a record matching two arms is an error),
  ``P``, ``tasks``, ``inits``, ``seeds``, ``references`` (arm labels every arm is paired against, e.g. OL and CL;
  they may live in the study named by ``reference_study``), ``commands`` (a list of ``sgac-eval`` argument lists,
  one per run, that produce the records; ``run`` below uses them), and for sweeps ``groups`` (``title``,
  ``param``, ``arms``) and optionally ``overlay: true`` (one plot, one line per group, against ``param``);
  an arm may take its records from another study (``"from": "main"``: that study's records of the arm's method and
  params, e.g. real time at L = 0 from the paused main table) and give its plot position as ``x``;
  ``matrix`` (rows × columns of arms ``"<row> <column>"``, each row paired with a ``reference`` row in the same
  column, e.g. every method against OL at the same latency); and ``check_against`` (``{"study": ...,
  "where": {...}}``) compares this study's records selected by ``where`` with the other study's records of the
  same method, params and episode (outcome and step count), e.g. to show that ``--realtime --latency-ms 0``
  reproduces the paused harness;
* ``results.jsonl`` — the records, trimmed to the fields a page needs (:data:`KEPT_FIELDS`);
* ``traces.jsonl.gz`` — their per-step traces, compact (:mod:`eval_libero.reporting.traces`).

``python -m eval_libero.reporting.report`` rewrites docs/RESULTS.md (and the plots next to each study's records) from
those files alone; no number in the page is typed by hand. ``--check`` exits 1 when the committed page differs from what
the data gives (a test runs it). ``run STUDY`` runs (or resumes) the study's ``sgac-eval`` commands into
``runs/studies/STUDY/<k>`` (seeded with the committed records of the same setup, ``sgac-eval --resume-from``, so a
fresh clone does not rerun them) and merges their records into the study folder; ``export STUDY --from DIR ...`` only
merges. A merge never drops a committed record; withdrawing one is an explicit edit of ``results.jsonl``.

Every comparison is paired (same task, init state, seed and P): :mod:`eval_libero.reporting.stats`. A cell is
*complete* when every planned episode has an outcome; the page says which cells are not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eval_libero.reporting.stats import (
    PairedComparison,
    PairedMean,
    mean_interval,
    paired_comparison,
    paired_mean_difference,
)
from eval_libero.reporting.summary import wilson_interval
from eval_libero.reporting.traces import PHASES, TRACE_FILE, phase_stats, plot_phases, read_traces, write_traces
from eval_libero.run.lock import write_atomic
from eval_libero.run.records import parse_line
from eval_libero.run.schema import RecordError, check_record

__all__ = ["KEPT_FIELDS", "Study", "export_records", "load_study", "main", "render_page"]

RESULTS_DIR = Path("docs/results")
PAGE = Path("docs/RESULTS.md")
KEPT_FIELDS = (
    "key", "method", "params", "P", "task", "init", "seed", "success", "error", "steps", "model_calls", "replans",
    "attempt", "setup", "realtime", "replan_rate", "age_mean", "age_max",
    "denoiser_evals", "platform", "noise", "max_coverage", "final_coverage",
)
"""Record fields kept in ``results.jsonl`` (the per-step ``trace`` goes to ``traces.jsonl.gz`` beside it,
:mod:`eval_libero.reporting.traces`; tracebacks and videos stay under runs/)."""

PAPER_TABLE1 = {  # So et al., Table 1 (Push-T, mean ± s.d. over 3 seeds × 100 episodes), quoted for comparison
    "Vanilla": (0.496, 0.322, 0.231, 0.204),
    "EMA": (0.456, 0.306, 0.229, 0.204),
    "BID": (0.652, 0.454, 0.236, 0.200),
    "SG + AC (ours)": (0.819, 0.718, 0.413, 0.261),
}

PAPER_LIBERO = {  # So et al., the LIBERO table (pi0 and OpenVLA-OFT on moving-target LIBERO; P = 1 and 5), quoted
    "open loop": (0.820, 0.122),
    "closed loop": (0.734, 0.144),
    "SG + AC (ours)": (0.838, 0.199),
}


@dataclass(frozen=True)
class Arm:
    """One evaluated variant: a harness method with (some of) its parameters fixed."""

    label: str
    method: str
    params: Mapping[str, Any]
    where: Mapping[str, Any] = field(default_factory=dict)
    source: str | None = None
    """The study whose records this arm uses (``None``: its own study's)."""
    x: Any = None
    """The arm's position in a sweep plot (``None``: its value of the group's param)."""
    inits: tuple[int, ...] | None = None
    """The init states this arm is planned on, when fewer than the study's (e.g. an n = 50 arm beside n = 100
    ones); ``None``: the study's."""

    def matches(self, record: Mapping[str, Any]) -> bool:
        """From the arm's source study, the same method, the listed params equal, and each ``where`` entry (a
        dotted path into the record, e.g. ``"realtime.latency_ms"``) equal."""
        if record.get(_FROM) != self.source:
            return False
        params = record.get("params") or {}
        if record.get("method") != self.method or any(params.get(k) != v for k, v in self.params.items()):
            return False
        return all(_lookup(record, path) == value for path, value in self.where.items())


_FROM = "_from_study"
"""In-memory field of a record imported from another study (:func:`load_studies`); never written to a file."""


def _lookup(record: Mapping[str, Any], path: str) -> Any:
    value: Any = record
    for part in path.split("."):
        value = value.get(part) if isinstance(value, Mapping) else None
    return value


@dataclass
class Study:
    """A study folder: its plan (``study.json``) and its records (``results.jsonl``), one per episode key."""

    name: str
    folder: Path
    spec: dict[str, Any]
    arms: list[Arm]
    records: list[dict[str, Any]]
    traces: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Identity → per-step trace (``traces.jsonl.gz``), for this study's own records."""

    @property
    def planned_per_cell(self) -> int:
        return len(self.spec["tasks"]) * len(self.spec["inits"]) * len(self.spec["seeds"])

    def planned(self, label: str) -> int:
        """Episodes planned per cell for arm ``label`` (its own ``inits`` when it has them)."""
        inits = self.arm(label).inits
        if inits is None:
            return self.planned_per_cell
        return len(self.spec["tasks"]) * len(inits) * len(self.spec["seeds"])

    def outcomes(self, label: str, level: float) -> dict[tuple[Any, ...], bool]:
        """Episode id (task, init, seed, P) → success for an arm at P, over episodes that reached an outcome."""
        arm = self.arm(label)
        return {
            episode_id(r): bool(r["success"])
            for r in self.records
            if arm.matches(r) and float(r["P"]) == float(level) and r.get("error") is None
        }

    def values(self, label: str, level: float, metric: str) -> dict[tuple[Any, ...], float]:
        """Episode id → the record's ``metric`` (e.g. ``max_coverage``) for an arm at P, over episodes that reached
        an outcome and carry it."""
        arm = self.arm(label)
        return {
            episode_id(r): float(r[metric])
            for r in self.records
            if arm.matches(r) and float(r["P"]) == float(level) and r.get("error") is None and metric in r
        }

    @property
    def metric(self) -> str | None:
        """The study's continuous outcome besides success (``"max_coverage"`` for Push-T), or ``None``."""
        return self.spec.get("metric")

    @property
    def move_unit(self) -> str:
        """The unit of the study's P: its benchmark's (LIBERO's cm/s unless ``benchmark`` says otherwise)."""
        from eval_libero.benchmarks.base import DEFAULT_BENCHMARK, get_benchmark

        return get_benchmark(self.spec.get("benchmark", DEFAULT_BENCHMARK)).move_unit

    def errors(self, label: str, level: float) -> int:
        arm = self.arm(label)
        return sum(1 for r in self.records if arm.matches(r) and float(r["P"]) == level and r.get("error") is not None)

    def arm(self, label: str) -> Arm:
        for arm in self.arms:
            if arm.label == label:
                return arm
        raise KeyError(f"study {self.name!r} has no arm {label!r}")


def episode_id(record: Mapping[str, Any]) -> tuple[Any, ...]:
    """What pairs two methods' records: the same task, init state, episode seed and P."""
    return (int(record["task"]), int(record["init"]), int(record["seed"]), float(record["P"]))


def _identity(record: Mapping[str, Any]) -> str:
    """One record per episode key *and* run setup: two setups (e.g. two policies) may run the same episode keys."""
    return json.dumps([record.get("setup"), record["key"]])


def _read_jsonl(path: Path, *, torn_tail: bool = False) -> list[dict[str, Any]]:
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
        records[_identity(record)] = record
    return list(records.values())


def _arm_inits(spec_path: Path, arm: Mapping[str, Any], inits: Sequence[int]) -> tuple[int, ...] | None:
    """An arm's own ``inits`` (a non-empty subset of the study's), or ``None``."""
    own = arm.get("inits")
    if own is None:
        return None
    if not isinstance(own, list) or not own or not set(own) <= set(inits):
        raise ValueError(f"{spec_path}: arm {arm.get('label')!r}: inits must be a non-empty list of the study's "
                         f"init states {list(inits)}, got {own!r}")
    return tuple(int(i) for i in own)


def load_study(folder: Path) -> Study:
    """Read ``folder/study.json`` and ``folder/results.jsonl``; a malformed plan raises ``ValueError`` naming it."""
    spec_path = folder / "study.json"
    try:
        spec = json.loads(spec_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{spec_path}: cannot read the study plan ({exc})") from exc
    for key in ("title", "kind", "arms", "P", "tasks", "inits", "seeds", "commands"):
        if key not in spec:
            raise ValueError(f"{spec_path}: missing key {key!r}")
    if spec["kind"] not in ("table", "sweep"):
        raise ValueError(f"{spec_path}: kind must be 'table' or 'sweep', got {spec['kind']!r}")
    arms = [
        Arm(a["label"], a["method"], dict(a.get("params", {})), dict(a.get("where", {})), a.get("from"), a.get("x"),
            _arm_inits(spec_path, a, spec["inits"]))
        for a in spec["arms"]
    ]
    records = _read_jsonl(folder / "results.jsonl")
    for r in records:
        hits = [a.label for a in arms if a.matches(r)]
        if len(hits) > 1:
            raise ValueError(f"{folder / 'results.jsonl'}: record {r['key']} matches arms {hits}; list more params")
    traces = read_traces(folder / TRACE_FILE)
    orphans = sorted(set(traces) - {_identity(r) for r in records})
    if orphans:
        raise ValueError(
            f"{folder / TRACE_FILE}: {len(orphans)} traces have no record in results.jsonl, e.g. {orphans[0]}"
        )
    return Study(folder.name, folder, spec, arms, records, traces)


PLATFORM_FILE = "platforms.json"
"""Beside a study's records: platform id → what it is (CPU, torch / numpy / MuJoCo releases), from the run folders'
``run_config.json`` (:func:`eval_libero.run.records.platform_info`)."""


def _read_platforms(study_dir: Path) -> dict[str, dict[str, str]]:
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
    latest = {_identity(r): {k: r[k] for k in KEPT_FIELDS if k in r} for r in _read_jsonl(target)}
    traces = read_traces(study_dir / TRACE_FILE)
    platforms = _read_platforms(study_dir)
    for run_dir in run_dirs:
        source = Path(run_dir) / "results.jsonl"
        if not source.is_file():
            raise ValueError(f"--from: no results.jsonl in {str(run_dir)!r}")
        known = _run_platform(Path(run_dir))
        if known is not None:
            platforms[known[0]] = known[1]
        for record in _read_jsonl(source, torn_tail=True):  # a malformed record refuses the whole export
            ident = _identity(record)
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


# ---------------------------------------------------------------------------------------------------- rendering
def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.0f} %"


def _cell(successes: int, n: int) -> str:
    if n == 0:
        return "–"
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] ({successes}/{n})"


def _delta(c: PairedComparison) -> str:
    """``"+5 [-3, +12]"``: the paired difference and its 95 % interval, percentage points."""
    lo, hi = c.interval
    return f"{100 * c.delta:+.0f} [{100 * lo:+.0f}, {100 * hi:+.0f}]"


def _diff(c: PairedComparison) -> str:
    return "–" if c.n == 0 else f"{_delta(c)} p={c.p_value:.2g} (n={c.n})"


def _verdict(c: PairedComparison) -> str:
    lo, hi = c.interval
    if c.n == 0:
        return "not measured"
    if lo > 0:
        return "better"
    if hi < 0:
        return "worse"
    return "no detectable difference"


def _reference(studies: Mapping[str, Study], study: Study, label: str) -> Study:
    if any(a.label == label for a in study.arms):
        return study
    other = study.spec.get("reference_study")
    if other in studies and any(a.label == label for a in studies[other].arms):
        return studies[other]
    raise ValueError(f"{study.folder / 'study.json'}: reference {label!r} is no arm of it or of its reference_study")


def _kb(path: Path) -> float:
    return path.stat().st_size / 1000 if path.is_file() else 0.0


def _sizes(study: Study) -> str:
    """What the study commits: records, ``results.jsonl`` and ``traces.jsonl.gz`` sizes (kB)."""
    own = sum(1 for r in study.records if r.get(_FROM) is None)
    text = f"Committed: {own} records, results.jsonl {_kb(study.folder / 'results.jsonl'):.1f} kB"
    if study.traces:
        text += f", {len(study.traces)} traces in {TRACE_FILE} {_kb(study.folder / TRACE_FILE):.1f} kB"
    return text + "."


def _platforms(study: Study) -> str:
    """Which platforms the study's own records ran on (their ``platform`` id), with what each is."""
    counts: dict[str | None, int] = {}
    for r in study.records:
        if r.get(_FROM) is None:
            counts[r.get("platform")] = counts.get(r.get("platform"), 0) + 1
    if not any(k is not None for k in counts):
        return ""
    known = _read_platforms(study.folder)
    parts = []
    for pid in sorted(k for k in counts if k is not None):
        info = known.get(pid, {})
        what = ", ".join([info["cpu"]] * ("cpu" in info) + [f"{k} {info[k]}" for k in ("torch", "numpy", "mujoco")
                                                             if k in info]) or "not described"
        parts.append(f"`{pid}` ({what}): {counts[pid]}")
    if None in counts:
        parts.append(f"not recorded (written before records carried it): {counts[None]}")
    return "  Records by platform: " + "; ".join(parts) + "."


def _completeness(study: Study) -> list[str]:
    partial, empty, complete = [], 0, 0
    total = done = 0
    for arm in study.arms:
        planned = study.planned(arm.label)
        for level in study.spec["P"]:
            n = len(study.outcomes(arm.label, float(level)))
            total += planned
            done += min(n, planned)
            if n >= planned:
                complete += 1
            elif n == 0:
                empty += 1
            else:
                partial.append(f"{arm.label} @ P={level:g}: {n}/{planned}")
    cells = len(study.arms) * len(study.spec["P"])
    state = "complete" if complete == cells else "**incomplete**"
    lines = [
        f"- `{study.name}`: {done} of {total} planned episodes have an outcome ({state}); "
        f"{complete} of {cells} cells complete, {len(partial)} partly run, {empty} not started. "
        f"{_sizes(study)}"
    ]
    if partial:
        lines.append(f"  Partly run: {'; '.join(partial)}.")
    platforms = _platforms(study)
    if platforms:
        lines.append(platforms)
    return lines


def _span(inits: list[int]) -> str:
    return f"{min(inits)}–{max(inits)}" if inits == list(range(min(inits), max(inits) + 1)) else str(inits)


def _plan_line(study: Study) -> str:
    s = study.spec
    span = _span(s["inits"])
    return (
        f"Plan: tasks {s['tasks'] if len(s['tasks']) < 10 else 'all 10'}, init states {span}, seeds {s['seeds']}, "
        f"P ∈ {{{', '.join(f'{p:g}' for p in s['P'])}}} {study.move_unit}; {study.planned_per_cell} episodes per cell"
        + "".join(f"; {arm.label}: init states {_span(list(arm.inits))}, {study.planned(arm.label)} per cell"
                  for arm in study.arms if arm.inits is not None)
        + ". "
        f"Reproduce: `python -m eval_libero.reporting.report run {study.name}`, which runs "
        + _commands_text(s["commands"])
        + "."
    )


def _commands_text(commands: Sequence[Sequence[str]], shown: int = 8) -> str:
    """The study's ``sgac-eval`` commands; beyond ``shown`` of them the first two and how many follow."""
    text = [f"`sgac-eval {' '.join(args)}`" for args in commands]
    if len(text) <= shown:
        return "; ".join(text)
    return "; ".join(text[:2]) + f"; and {len(text) - 2} more of the same shape (in order, in study.json)"


def _words(verdicts: Mapping[str, Sequence[str]]) -> str:
    """``"better: a (+5); no detectable difference: b (-1)"``: each verdict with its arms, empty ones left out."""
    return "; ".join(f"{k}: {', '.join(v)}" for k, v in verdicts.items() if v)


def _findings(studies: Mapping[str, Study], study: Study, labels: Sequence[str], level: float) -> list[str]:
    """One generated line per reference: which of ``labels`` are better / worse than it at ``level`` (the paired
    95 % interval excludes 0) and which show no detectable difference; episodes paired as in the tables."""
    lines = []
    for ref in study.spec.get("references", []):
        ref_outcomes = _reference(studies, study, ref).outcomes(ref, level)
        verdicts: dict[str, list[str]] = {"better": [], "worse": [], "no detectable difference": []}
        for label in labels:
            if label == ref:
                continue
            c = paired_comparison(study.outcomes(label, level), ref_outcomes)
            if c.n:
                verdicts[_verdict(c)].append(f"{label} ({100 * c.delta:+.0f})")
        if any(verdicts.values()):
            lines.append(
                f"- P={level:g}, against {ref}: "
                + _words(verdicts)
                + "."
            )
    return lines


def _mean_cell(values: Sequence[float]) -> str:
    mean, low, high = mean_interval(list(values))
    if not values:
        return "–"
    if math.isnan(low):
        return f"{mean:.3f} (n={len(values)})"
    return f"{mean:.3f} [{low:.3f}, {high:.3f}] (n={len(values)})"


def _mean_diff(c: PairedMean) -> str:
    if c.n == 0:
        return "–"
    lo, hi = c.interval
    if math.isnan(lo):
        return f"{c.delta:+.3f} (n={c.n})"
    return f"{c.delta:+.3f} [{lo:+.3f}, {hi:+.3f}] p={c.p_value:.2g} (n={c.n})"


def _metric_section(studies: Mapping[str, Study], study: Study, levels: Sequence[float]) -> list[str]:
    """A continuous outcome (``metric``): each arm's mean with its t interval, the published numbers quoted beside
    them (``published``: ``source`` and ``rows``, label → one value per P or null), and the paired differences to
    each reference with their t intervals."""
    metric = study.metric
    assert metric is not None
    name = metric.replace("_", " ")
    out = [f"Mean {name} (of each episode; Push-T's success is coverage ≥ 0.95), 95 % t interval, episodes:", ""]
    out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
    out.append("|---|" + "---|" * len(levels))
    for arm in study.arms:
        row = [_mean_cell(list(study.values(arm.label, p, metric).values())) for p in levels]
        out.append(f"| {arm.label} | " + " | ".join(row) + " |")
    published = study.spec.get("published")
    if published:
        for label, values in published["rows"].items():
            row = ["–" if v is None else f"{v:.3f}" for v in values]
            out.append(f"| *{label}* | " + " | ".join(row) + " |")
        out += ["", f"Rows in italics are quoted, not measured here: {published['source']}."]
    if metric == "max_coverage":  # what Diffusion Policy's and BID's runners print as the score
        out += ["", "The score Diffusion Policy's and BID's runners print, mean of min(1, max coverage / 0.95):", ""]
        out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
        out.append("|---|" + "---|" * len(levels))
        for arm in study.arms:
            row = []
            for p in levels:
                values = list(study.values(arm.label, p, metric).values())
                row.append(f"{sum(min(1.0, v / 0.95) for v in values) / len(values):.3f}" if values else "–")
            out.append(f"| {arm.label} | " + " | ".join(row) + " |")
    for ref in study.spec.get("references", []):
        ref_study = _reference(studies, study, ref)
        out += ["", f"Paired difference in {name} to **{ref}** on the same episodes, 95 % t interval, paired t p:", ""]
        out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
        out.append("|---|" + "---|" * len(levels))
        for arm in study.arms:
            if arm.label == ref:
                continue
            row = [
                _mean_diff(paired_mean_difference(study.values(arm.label, p, metric), ref_study.values(ref, p, metric)))
                for p in levels
            ]
            out.append(f"| {arm.label} | " + " | ".join(row) + " |")
    lines = []
    for ref in study.spec.get("references", []):
        ref_study = _reference(studies, study, ref)
        for p in levels:
            verdicts: dict[str, list[str]] = {"better": [], "worse": [], "no detectable difference": []}
            for arm in study.arms:
                if arm.label == ref:
                    continue
                c = paired_mean_difference(study.values(arm.label, p, metric), ref_study.values(ref, p, metric))
                if c.n < 2:
                    continue
                lo, hi = c.interval
                verdict = "better" if lo > 0 else "worse" if hi < 0 else "no detectable difference"
                verdicts[verdict].append(f"{arm.label} ({c.delta:+.3f})")
            if any(verdicts.values()):
                lines.append(f"- P={p:g}, against {ref}: " + _words(verdicts) + ".")
    if lines:
        out += ["", f"In words (generated from the paired differences in {name} above):", ""] + lines
    return out + [""]


def _table_section(studies: Mapping[str, Study], study: Study) -> list[str]:
    levels = [float(p) for p in study.spec["P"]]
    out = [f"## {study.spec['title']}", "", study.spec.get("purpose", ""), "", _plan_line(study), ""]
    out += _check_lines(studies, study)
    if study.metric is not None:
        out += _metric_section(studies, study, levels)
    out += ["Success rate, 95 % Wilson interval, successes/episodes:", ""]
    out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
    out.append("|---|" + "---|" * len(levels))
    for arm in study.arms:
        cells = []
        for p in levels:
            o = study.outcomes(arm.label, p)
            err = study.errors(arm.label, p)
            cells.append(_cell(sum(o.values()), len(o)) + (f", {err} err" if err else ""))
        out.append(f"| {arm.label} | " + " | ".join(cells) + " |")
    for ref in study.spec.get("references", []):
        ref_study = _reference(studies, study, ref)
        out += ["", f"Paired difference to **{ref}** on the same episodes, percentage points, 95 % Newcombe interval, "
                "exact McNemar p:", ""]
        out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
        out.append("|---|" + "---|" * len(levels))
        for arm in study.arms:
            if arm.label == ref:
                continue
            row = [_diff(paired_comparison(study.outcomes(arm.label, p), ref_study.outcomes(ref, p))) for p in levels]
            out.append(f"| {arm.label} | " + " | ".join(row) + " |")
    found = [line for p in levels for line in _findings(studies, study, [a.label for a in study.arms], p)]
    if found:
        out += ["", "In words (generated from the paired differences above; differences in percentage points):", ""]
        out += found
    out.append("")
    return out


def _check_lines(studies: Mapping[str, Study], study: Study) -> list[str]:
    """``check_against``: this study's records selected by ``where`` beside the other study's records of the same
    method, params and episode; how many agree in outcome and in step count."""
    check = study.spec.get("check_against")
    if not check:
        return []
    other = studies.get(check["study"])
    if other is None:
        raise ValueError(f"{study.folder / 'study.json'}: check_against names no study {check['study']!r}")
    where = Arm("check", "", {}, dict(check.get("where", {})))

    def ident(r: Mapping[str, Any]) -> str:
        return json.dumps([r["method"], r.get("params") or {}, *episode_id(r)], sort_keys=True)

    theirs = {ident(r): r for r in other.records if r.get(_FROM) is None and r.get("error") is None}
    pairs = [
        (r, theirs[ident(r)])
        for r in study.records
        if r.get(_FROM) is None and r.get("error") is None
        and all(_lookup(r, k) == v for k, v in where.where.items()) and ident(r) in theirs
    ]
    same = sum(a["success"] == b["success"] for a, b in pairs)
    steps = sum(a.get("steps") == b.get("steps") for a, b in pairs)
    text = check.get("text", f"records where {where.where} against `{other.name}`")
    if not pairs:
        return [f"Check — {text}: no episode is in both yet.", ""]
    return [f"Check — {text}: {len(pairs)} episodes are in both; {same} have the same outcome and {steps} the same "
            "number of control steps.", ""]


def _matrix_section(studies: Mapping[str, Study], study: Study) -> list[str]:
    """``matrix`` (``{"title", "rows", "columns", "reference", "text"}``): one table of arm ``"<row> <column>"``
    (e.g. ``"sg+ac L=100"``) per row and column at the study's first P, then each row's paired difference to
    ``"<reference> <column>"``, the reference *in the same column* (e.g. OL at the same latency), with generated
    lines per column."""
    spec = study.spec.get("matrix")
    if not spec:
        return []
    rows, columns, ref = list(spec["rows"]), list(spec["columns"]), spec["reference"]
    labels = {a.label for a in study.arms}
    missing = [f"{r} {c}" for r in [*rows, ref] for c in columns if f"{r} {c}" not in labels]
    if missing:
        raise ValueError(f"{study.folder / 'study.json'}: matrix names arms it does not have: {missing}")
    level = float(study.spec["P"][0])
    header = "| method | " + " | ".join(columns) + " |"
    rule = "|---|" + "---|" * len(columns)
    out = [f"### {spec['title']}", "", spec.get("text", ""), "", "Success rate, 95 % Wilson interval:", "", header,
           rule]
    for row in rows:
        cells = []
        for c in columns:
            o = study.outcomes(f"{row} {c}", level)
            cells.append(_cell(sum(o.values()), len(o)))
        out.append(f"| {row} | " + " | ".join(cells) + " |")
    out += ["", f"Paired difference to **{ref} in the same column** on the same episodes, percentage points, 95 % "
            "Newcombe interval, exact McNemar p:", "", header, rule]
    verdicts: dict[str, dict[str, list[str]]] = {c: {} for c in columns}
    for row in rows:
        if row == ref:
            continue
        cells = []
        for c in columns:
            comp = paired_comparison(study.outcomes(f"{row} {c}", level), study.outcomes(f"{ref} {c}", level))
            cells.append(_diff(comp))
            if comp.n:
                verdicts[c].setdefault(_verdict(comp), []).append(f"{row} ({100 * comp.delta:+.0f})")
        out.append(f"| {row} | " + " | ".join(cells) + " |")
    found = [
        f"- {c}, against {ref} {c}: {_words(found_c)}."
        for c, found_c in verdicts.items() if found_c
    ]
    if found:
        out += ["", "In words (generated; differences in percentage points):", "", *found]
    return [*out, ""]


def _sweep_section(studies: Mapping[str, Study], study: Study, plots: list[str]) -> list[str]:
    out = [f"## {study.spec['title']}", "", study.spec.get("purpose", ""), "", _plan_line(study), ""]
    out += _check_lines(studies, study)
    out += _matrix_section(studies, study)
    refs = study.spec.get("references", [])
    for group in study.spec.get("groups", []):
        out += [f"### {group['title']}", ""]
        out.append("| arm | P | success | " + " | ".join(f"Δ to {r}" for r in refs) + " |")
        out.append("|---|---|---|" + "---|" * len(refs))
        for label in group["arms"]:
            for p in (float(v) for v in study.spec["P"]):
                o = study.outcomes(label, p)
                diffs = [
                    _diff(paired_comparison(o, _reference(studies, study, r).outcomes(r, p))) for r in refs
                ]
                out.append(f"| {label} | {p:g} | {_cell(sum(o.values()), len(o))} | " + " | ".join(diffs) + " |")
        found = [line for p in (float(v) for v in study.spec["P"]) for line in
                 _findings(studies, study, group["arms"], p)]
        out += ([""] + found) if found else []
        out.append("")
    if plots:
        out += [f"![{study.name}]({p})" for p in plots] + [""]
    return out


def _arm_traces(study: Study, label: str, level: float) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The committed traces of an arm's own episodes at ``level`` (imported records have theirs in their study):
    ``(successes, failures)``."""
    arm = study.arm(label)
    wins, losses = [], []
    for r in study.records:
        if r.get(_FROM) is None and arm.matches(r) and float(r["P"]) == level and r.get("error") is None:
            trace = study.traces.get(_identity(r))
            if trace is not None:
                (wins if r["success"] else losses).append(trace)
    return wins, losses


def _num(x: float, digits: int = 2) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def _traces_section(study: Study, plots: bool, page_dir: Path) -> list[str]:
    """Per arm and P with committed traces: replans per step by outcome and by phase, the executed actions' mean
    age and AC's mean similarity by phase (:mod:`eval_libero.reporting.traces`), and the phase plot."""
    if not study.traces:
        return []
    if study.spec.get("benchmark", "libero_spatial") != "libero_spatial":
        return _plain_traces_section(study)
    rows, plotted = [], []
    for arm in study.arms:
        for level in (float(p) for p in study.spec["P"]):
            wins, losses = _arm_traces(study, arm.label, level)
            if not wins and not losses:
                continue
            both = phase_stats([*wins, *losses])
            rate = [phase_stats(t) for t in (wins, losses)]
            overall = [sum(st.replans.values()) / max(1, sum(st.steps.values())) if t else math.nan
                       for st, t in zip(rate, (wins, losses), strict=True)]
            rows.append(
                f"| {arm.label} | {level:g} | {len(wins)}/{len(losses)} | {_num(overall[0])} / {_num(overall[1])} | "
                + " / ".join(_num(both.replan_rate(p)) for p in PHASES) + " | "
                + " / ".join(_num(both.age(p), 1) for p in PHASES) + " | "
                + " / ".join(_num(both.similarity(p), 3) for p in PHASES) + " |"
            )
            if level == float(study.spec["P"][0]):
                plotted.append((arm.label, wins, losses))
    if not rows:
        return []
    name = "phases.png"
    if plots:
        plot_phases(plotted, study.folder / name, f"{study.name}: replans, age and similarity by phase, "
                    f"P={float(study.spec['P'][0]):g}")
    phase_names = " / ".join(PHASES)
    return [
        "### Inside the episodes: replans, freshness and similarity by phase",
        "",
        "From the committed per-step traces (`traces.jsonl.gz`). Phases: *reach* until the gripper first closes, "
        "*carry* while the bowl is held more than 8 cm from the plate, *place* after (`eval_libero/reporting/"
        "traces.py`). A replan with a similarity is the rule rejecting its plan; one without is its schedule. Age: "
        "control steps between the observation an executed action was predicted from and its execution.",
        "",
        f"| arm | P | traced successes/failures | replans per step (success / failure) | replans per step "
        f"({phase_names}) | age ({phase_names}) | similarity ({phase_names}) |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"![{study.name} phases]({os.path.relpath(study.folder / name, page_dir)})",
        "",
    ]


def _plain_traces_section(study: Study) -> list[str]:
    """For a benchmark without LIBERO's grasp phases: per arm and P, replans per step (by outcome), the executed
    actions' mean and largest age, and the mean similarity the rule measured, from the committed traces."""
    rows = []
    for arm in study.arms:
        for level in (float(p) for p in study.spec["P"]):
            wins, losses = _arm_traces(study, arm.label, level)
            traces = [*wins, *losses]
            if not traces:
                continue

            def rate(group: list[dict[str, Any]]) -> float:
                steps = sum(len(t["replanned"]) for t in group)
                return sum(sum(t["replanned"]) for t in group) / steps if steps else math.nan

            ages = [a for t in traces for a in t["age"] if a is not None]
            sims = [v for t in traces for v in t["similarity"] if v is not None]
            rows.append(
                f"| {arm.label} | {level:g} | {len(wins)}/{len(losses)} | {_num(rate(wins))} / {_num(rate(losses))} | "
                f"{_num(sum(ages) / len(ages) if ages else math.nan, 1)} | {max(ages) if ages else '–'} | "
                f"{_num(sum(sims) / len(sims) if sims else math.nan, 3)} |"
            )
    if not rows:
        return []
    return [
        "### Inside the episodes: replans, freshness and similarity",
        "",
        "From the committed per-step traces (`traces.jsonl.gz`). A replan with a similarity is the rule rejecting its "
        "plan; one without is its schedule. Age: control steps between the observation an executed action was "
        "predicted from and its execution.",
        "",
        "| arm | P | traced successes/failures | replans per step (success / failure) | mean age | largest age | "
        "mean similarity |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def _compute_section(study: Study) -> list[str]:
    """Per arm and P, the model compute per control step: denoiser evaluations (rows × denoising steps, counted by
    the harness, ``denoiser_evals``) over control steps, and its ratio to closed loop's (``cl`` of the study)."""
    levels = [float(p) for p in study.spec["P"]]
    per: dict[tuple[str, float], tuple[int, int, int]] = {}
    for arm in study.arms:
        for level in levels:
            counted = [
                r for r in study.records
                if arm.matches(r) and float(r["P"]) == level and r.get("error") is None and "denoiser_evals" in r
            ]
            if counted:
                evals = sum(int(r["denoiser_evals"]) for r in counted)
                per[(arm.label, level)] = (len(counted), evals, sum(int(r["steps"]) for r in counted))
    if not per:
        return []
    out = [
        "### Model compute per control step",
        "",
        "Denoiser evaluations (one per row and denoising step; a guided call's current and past rows count twice, "
        "BID's weak samples count) per control step, over the episodes that counted them; `× CL` is the ratio to "
        "closed loop's at the same P (10 per step for the built-in LIBERO policy's DDIM-10).",
        "",
        "| arm | P | episodes | evaluations per step | × CL |",
        "|---|---|---|---|---|",
    ]
    labels = {a.label for a in study.arms}
    for (label, level), (n, evals, steps) in per.items():
        rate = evals / max(1, steps)
        ref = per.get(("cl", level)) if "cl" in labels else None
        ratio = "–" if ref is None else f"{rate / (ref[1] / max(1, ref[2])):.2f}"
        out.append(f"| {label} | {level:g} | {n} | {rate:.2f} | {ratio} |")
    return [*out, ""]


def _claims_table(main: Study, claims: Sequence[tuple[str, str, str]], levels: Sequence[float]) -> list[str]:
    labels = {a.label for a in main.arms}
    out = ["| claim | " + " | ".join(f"P={p:g}" for p in levels) + " |", "|---|" + "---|" * len(levels)]
    for a, r, text in claims:
        if a not in labels or r not in labels:
            continue
        row = []
        for p in levels:
            c = paired_comparison(main.outcomes(a, p), main.outcomes(r, p))
            row.append(f"{_verdict(c)} ({_delta(c)})" if c.n else _verdict(c))
        out.append(f"| {text} ({a} vs {r}) | " + " | ".join(row) + " |")
    return out


def _sensitivity_lines(studies: Mapping[str, Study]) -> list[str]:
    """The paper's sensitivity claim (EMA's λ matters, AC's τ does not), from every study with ``sensitivity``:
    per named set of arms, the spread of success over the arms and the paired difference of its two extremes."""
    out = []
    for study in studies.values():
        for entry in study.spec.get("sensitivity", []):
            for p in (float(v) for v in study.spec["P"]):
                rates = []
                for label in entry["arms"]:
                    o = study.outcomes(label, p)
                    if o:
                        rates.append((sum(o.values()) / len(o), label, len(o)))
                if len(rates) < 2:
                    out.append(f"- {entry['label']} at P={p:g}: fewer than two of its arms have records yet.")
                    continue
                lo, hi = min(rates), max(rates)
                c = paired_comparison(study.outcomes(hi[1], p), study.outcomes(lo[1], p))
                n_lo, n_hi = min(r[2] for r in rates), max(r[2] for r in rates)
                sizes = f"{n_lo}" if n_lo == n_hi else f"{n_lo}–{n_hi}"
                out.append(
                    f"- {entry['label']} at P={p:g} ({len(rates)} arms, n = {sizes} each): success spans "
                    f"{_pct(lo[0])} ({lo[1]}) to {_pct(hi[0])} "
                    f"({hi[1]}); best minus worst on the same episodes {_diff(c)} — the extremes are picked after "
                    "the fact, so this interval is optimistic."
                )
    return out


def _paper_section(studies: Mapping[str, Study]) -> list[str]:
    main = next((s for s in studies.values() if s.spec["kind"] == "table" and s.spec.get("main")), None)
    out = ["## Against the paper", ""]
    out.append(
        "The paper's Table 1 (Push-T, a moving T-block, mean ± s.d. over 3 × 100 episodes), quoted: "
        + "; ".join(f"{k} {', '.join(f'{v:.3f}' for v in vals)} at P = 0, 1, 2, 3" for k, vals in PAPER_TABLE1.items())
        + ". Its claims, checked on this harness's paired episodes (\"better\"/\"worse\": the 95 % interval of the "
        "paired difference excludes 0; in brackets the difference and its interval, percentage points):"
    )
    out.append("")
    if main is None:
        return out + ["No main study has records yet.", ""]
    levels = [float(p) for p in main.spec["P"]]
    out += _claims_table(main, [("sg+ac", "ol", "SG + AC beats vanilla"), ("bid", "ol", "BID beats vanilla"),
                                ("ema", "ol", "EMA is not better than vanilla"), ("sg+ac", "bid", "SG + AC beats BID")],
                         levels)
    out += ["", (
        "The paper's LIBERO table (π0 and OpenVLA-OFT on moving-target LIBERO, quoted; the paper prints the same "
        "numbers for both models): " + "; ".join(
            f"{k} {100 * a:.1f} % at P = 1, {100 * b:.1f} % at P = 5" for k, (a, b) in PAPER_LIBERO.items())
        + ". Its claims, checked here with the built-in DiffusionPolicy (another policy; P is this harness's plate "
        "speed in cm/s, and the paper's LIBERO scale may differ):"
    ), ""]
    out += _claims_table(main, [("cl", "ol", "closed loop is worse than open loop"),
                                ("sg+ac", "ol", "SG + AC beats open loop"),
                                ("sg+ac", "cl", "SG + AC beats closed loop")], levels)
    sens = _sensitivity_lines(studies)
    if sens:
        out += ["", "The paper's sensitivity claim (its sensitivity figure: EMA's best λ varies, AC is robust to "
                "τ), on the investigation's episodes:", "", *sens]
    return out + [""]


def _plot_table(study: Study, page_dir: Path) -> list[str]:
    from eval_libero.reporting.summary import _pyplot, _save, _success_axes

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
    levels = [float(p) for p in study.spec["P"]]
    for arm in study.arms:
        xs, ys, lo, hi = [], [], [], []
        for p in levels:
            o = study.outcomes(arm.label, p)
            if not o:
                continue
            k, n = sum(o.values()), len(o)
            a, b = wilson_interval(k, n)
            xs.append(p), ys.append(k / n), lo.append(k / n - a), hi.append(b - k / n)
        if xs:
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=arm.label)
    ax.set_xlabel("P (plate speed, cm/s)")
    _success_axes(ax)
    return [os.path.relpath(_save(plt, fig, study.folder / "success_vs_P.png"), page_dir)]


def coverage_curves(study: Study, label: str, level: float) -> tuple[list[float], int]:
    """The arm's mean coverage after each control step at P, over its episodes with a committed ``coverage`` trace
    (an episode that ended early — success — keeps its last coverage to the longest episode's end); and how many
    episodes that is."""
    arm = study.arm(label)
    curves = []
    for r in study.records:
        if arm.matches(r) and float(r["P"]) == float(level) and r.get("error") is None:
            trace = study.traces.get(_identity(r)) or {}
            if trace.get("coverage"):
                curves.append([float(v) for v in trace["coverage"]])
    if not curves:
        return [], 0
    length = max(len(c) for c in curves)
    padded = [c + [c[-1]] * (length - len(c)) for c in curves]
    return [sum(col) / len(padded) for col in zip(*padded, strict=True)], len(curves)


def _plot_coverage(study: Study, page_dir: Path) -> list[str]:
    """One panel per P: each arm's mean coverage curve over the control steps (from the committed traces)."""
    from eval_libero.reporting.summary import _pyplot, _save

    levels = [float(p) for p in study.spec["P"]]
    panels = [(p, [(a.label, *coverage_curves(study, a.label, p)) for a in study.arms]) for p in levels]
    panels = [(p, [c for c in curves if c[2]]) for p, curves in panels]
    panels = [(p, curves) for p, curves in panels if curves]
    if not panels:
        return []
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), dpi=110, squeeze=False)
    for ax, (p, curves) in zip(axes[0], panels, strict=True):
        for label, curve, n in curves:
            ax.plot(range(len(curve)), curve, label=f"{label} (n={n})", linewidth=1.2)
        ax.set_title(f"P = {p:g} {study.move_unit}", fontsize=9)
        ax.set_xlabel("control step")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean coverage of the goal")
    axes[0][-1].legend(fontsize=6, loc="lower right")
    return [os.path.relpath(_save(plt, fig, study.folder / "coverage_curves.png"), page_dir)]


def _reference_bands(studies: Mapping[str, Study], study: Study) -> list[tuple[str, float, float, float, str]]:
    """(label, rate, Wilson low, Wilson high, colour) of each of the study's ``references`` at each P, over the
    episodes the study's arms ran only (a reference from another study, e.g. main's OL, is cut to those episodes)."""
    levels = [float(v) for v in study.spec["P"]]
    bands = []
    for p in levels:
        ran = {e for arm in study.arms for e in study.outcomes(arm.label, p)}
        for j, ref in enumerate(study.spec.get("references", [])):
            o = [v for e, v in _reference(studies, study, ref).outcomes(ref, p).items() if e in ran]
            if o:
                k, n = sum(o), len(o)
                name = f"{ref}{f' P={p:g}' if len(levels) > 1 else ''}, same episodes (n={n})"
                bands.append((name, k / n, *wilson_interval(k, n), f"C{j + 1}"))
    return bands


def _plot_sweep(study: Study, page_dir: Path, studies: Mapping[str, Study]) -> list[str]:
    """One panel per group (x: the group's param as text, a line per P), or with ``overlay`` one panel with a line
    per group against the numeric param (e.g. success against latency, one line per method). With
    ``reference_lines`` in study.json each panel also draws the study's references (e.g. OL and CL) as dashed lines
    with their Wilson bands, over the same episodes."""
    from eval_libero.reporting.summary import _pyplot, _save, _success_axes

    groups = study.spec.get("groups", [])
    if not groups:
        return []
    overlay = bool(study.spec.get("overlay"))
    plt = _pyplot()
    panels = 1 if overlay else len(groups)
    fig, axes = plt.subplots(1, panels, figsize=(6.4 if overlay else 4.2 * panels, 3.8), dpi=110, squeeze=False)
    ticks: set[float] = set()
    dodge = float(study.spec.get("overlay_dodge", 0.0))
    bands = _reference_bands(studies, study) if study.spec.get("reference_lines") and not overlay else []
    for g, group in enumerate(groups):
        ax = axes[0][0 if overlay else g]
        values = []  # each arm's x: its explicit ``x``, else its value of the group's param
        for label in group["arms"]:
            arm, param = study.arm(label), group["param"]
            values.append(arm.x if arm.x is not None else arm.params.get(param, arm.where.get(param, label)))
        drawn = False
        for p in (float(v) for v in study.spec["P"]):
            xs, ys, lo, hi = [], [], [], []
            for i, label in enumerate(group["arms"]):
                o = study.outcomes(label, p)
                if not o:
                    continue
                k, n = sum(o.values()), len(o)
                a, b = wilson_interval(k, n)
                xs.append(values[i] if overlay else i)  # a panel: one tick per planned arm, in the group's order
                ys.append(k / n), lo.append(k / n - a), hi.append(b - k / n)
            if xs:
                name = group.get("label", group["title"]) if overlay else f"P={p:g}"
                if overlay:  # dodge the lines sideways so their intervals stay apart; ticks at the true values
                    ticks.update(xs)
                    xs = [x + dodge * (g - (len(groups) - 1) / 2) for x in xs]
                ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=name)
                drawn = True
        for name, rate, a, b, color in bands:  # the same references in every panel
            ax.axhline(rate, color=color, linestyle="--", linewidth=1, label=name)
            ax.axhspan(a, b, color=color, alpha=0.08, linewidth=0)
        if not overlay:
            ax.set_xticks(range(len(values)), [str(v) for v in values])  # arms without records keep their tick
            ax.set_xlim(-0.5, len(values) - 0.5)
            if not drawn:
                ax.text(0.5, 0.5, "no records yet", transform=ax.transAxes, ha="center", va="center", color="gray")
            ax.set_xlabel(group["title"])
            _success_axes(ax)
    if overlay:
        axes[0][0].set_xlabel(study.spec.get("overlay_xlabel", groups[0]["param"]))
        axes[0][0].set_xticks(sorted(ticks))
        _success_axes(axes[0][0])
    return [os.path.relpath(_save(plt, fig, study.folder / "sweeps.png"), page_dir)]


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
            study.records += [{**r, _FROM: arm.source} for r in by_name[arm.source].records if own.matches(r)]
    return by_name


def render_page(studies: Mapping[str, Study], page_dir: Path = PAGE.parent, plots: bool = True) -> str:
    """The whole of docs/RESULTS.md for ``studies``; plots are (re)written when ``plots`` and linked relative to
    ``page_dir`` (the page's folder). The text does not depend on ``plots``."""
    out = [
        "# Results",
        "",
        "<!-- Generated by `python -m eval_libero.reporting.report` from docs/results/*/results.jsonl; "
        "do not edit by hand. -->",
        "",
        "Every number below is computed from the committed records under `docs/results/` by "
        "`python -m eval_libero.reporting.report`; `tests/test_eval_report.py` fails when this page and the records "
        "disagree. "
        "Init states 0–9 are the development set (tuning, sweeps, debugging); the studies here report init states "
        "10–19, on which no setting was chosen. Methods run on the same (task, init state, seed, P) episodes and are "
        "compared pair by pair (`eval_libero/reporting/stats.py`: Newcombe's interval of the paired difference, exact "
        "McNemar "
        "test), next to each method's own Wilson interval. Records that ended in an error are counted apart, never "
        "as failures.",
        "",
        "## Completeness",
        "",
    ]
    if not studies:
        out += ["No study has committed records yet.", ""]
    for study in studies.values():
        out += _completeness(study)
    total = sum(_kb(s.folder / "results.jsonl") + _kb(s.folder / TRACE_FILE) for s in studies.values())
    if studies:
        out.append(f"- All committed records and traces: {total / 1000:.2f} MB.")
    out.append("")
    for study in studies.values():
        if study.spec["kind"] == "table":
            out += _table_section(studies, study)
            if study.records:
                if plots:
                    _plot_table(study, page_dir)
                out += [f"![{study.name}]({os.path.relpath(study.folder / 'success_vs_P.png', page_dir)})", ""]
                if study.metric == "max_coverage" and any(t.get("coverage") for t in study.traces.values()):
                    if plots:
                        _plot_coverage(study, page_dir)
                    curve = os.path.relpath(study.folder / "coverage_curves.png", page_dir)
                    out += ["Mean coverage over the control steps (each arm's episodes with a committed trace; an "
                            "episode that succeeded keeps its final coverage):", "",
                            f"![{study.name} coverage]({curve})", ""]
        else:
            if plots and study.records:
                _plot_sweep(study, page_dir, studies)
            links = [os.path.relpath(study.folder / "sweeps.png", page_dir)] if study.records else []
            out += _sweep_section(studies, study, links)
        out += _compute_section(study)
        out += _traces_section(study, plots, page_dir)
    out += _paper_section(studies)
    return "\n".join(out).rstrip() + "\n"


def _reference_records(study: Study, results_dir: Path) -> Path | None:
    ref = study.spec.get("reference_study")
    return results_dir / ref / "results.jsonl" if ref else None


def _inside(path: Path, folder: Path) -> bool:
    return path.resolve().is_relative_to(folder.resolve())


def check_study_is_safe(name: str, results_dir: Path, *, allow_code: bool = False, allow_outside: bool = False) -> None:
    """Refuse, before any command runs, a study that would execute code or read outside ``results_dir``.

    A study's ``study.json`` is data; ``report run`` turns it into processes. So, unless the user says otherwise:
    the study and its ``reference_study`` must be folders inside ``results_dir`` (``--allow-outside``), and no
    command may load a ``py:module:factory`` policy, which imports and runs that module (``--allow-code``).

    Raises:
        ValueError: naming the study file, the offending value and the flag that allows it.
    """
    folder = results_dir / name
    if not allow_outside and not _inside(folder, results_dir):
        raise ValueError(f"study {name!r} resolves outside {str(results_dir)!r}; refused (pass --allow-outside)")
    spec_path = folder / "study.json"
    spec = json.loads(spec_path.read_text(encoding="utf-8")) if spec_path.is_file() else {}
    ref = spec.get("reference_study")
    if ref is not None and not allow_outside and (
        not isinstance(ref, str) or not _inside(results_dir / ref, results_dir)
    ):
        raise ValueError(
            f"{spec_path}: reference_study {ref!r} lies outside {str(results_dir)!r}; refused (pass --allow-outside)"
        )
    for k, command in enumerate(spec.get("commands", [])):
        for i, arg in enumerate(command):
            value = arg.split("=", 1)[1] if isinstance(arg, str) and arg.startswith("--policy=") else None
            if value is None and arg == "--policy" and i + 1 < len(command):
                value = command[i + 1]
            if isinstance(value, str) and value.startswith("py:") and not allow_code:
                raise ValueError(
                    f"{spec_path}: command {k} loads the policy {value!r}, which imports and runs that module; "
                    "refused (pass --allow-code to run it)"
                )


def _run_study(
    name: str, workers: int | None, results_dir: Path, *, allow_code: bool = False, allow_outside: bool = False
) -> int:
    check_study_is_safe(name, results_dir, allow_code=allow_code, allow_outside=allow_outside)
    study = load_study(results_dir / name)
    committed = study.folder / "results.jsonl"
    code, outs = 0, []
    for k, command in enumerate(study.spec["commands"]):
        out = Path("runs/studies") / name / str(k)
        args = [sys.executable, "-m", "eval_libero.cli", *command, "--out", str(out)]
        # a fresh clone resumes from the committed records instead of rerunning them; a study that pairs with a
        # reference study also takes that study's records of the very same episodes (e.g. the investigation's
        # default-valued arms are the main table's P = 1 episodes 10–14)
        seeds = [f for f in (committed, _reference_records(study, results_dir)) if f is not None and f.is_file()]
        if seeds:
            args += ["--resume-from", *map(str, seeds)]
        if workers is not None:
            args += ["--workers", str(workers)]
        rc = subprocess.call(args)  # every command runs, also after one that failed (e.g. a method's errors)
        if rc:
            print(f"command {k} of study {name!r} exited {rc}: {' '.join(args)}", file=sys.stderr)
        code = code or rc
        outs += [out] if (out / "results.jsonl").is_file() else []
        if outs:  # export after every command, so the committed file grows as the study runs
            print(f"exported {export_records(outs, study.folder)} records into {study.folder / 'results.jsonl'}")
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m eval_libero.reporting.report [--check] | run STUDY [--workers N] | export STUDY --from DIR``."""
    parser = argparse.ArgumentParser(prog="python -m eval_libero.reporting.report", description=__doc__.splitlines()[0])
    parser.add_argument("--results", default=str(RESULTS_DIR), help="folder of study folders")
    parser.add_argument("--page", default=str(PAGE), help="page to write")
    parser.add_argument("--check", action="store_true", help="exit 1 when the page differs from what the data gives")
    sub = parser.add_subparsers(dest="command")
    run = sub.add_parser("run", help="run or resume a study's sgac-eval command, then export its records")
    run.add_argument("study")
    run.add_argument("--workers", type=int)
    run.add_argument("--allow-code", action="store_true", help="let the study's commands load py: policies (code)")
    run.add_argument("--allow-outside", action="store_true", help="let the study reach outside --results")
    exp = sub.add_parser("export", help="export a run's records into a study folder")
    exp.add_argument("study")
    exp.add_argument("--from", dest="sources", nargs="+", required=True, help="the sgac-eval --out folder(s)")
    args = parser.parse_args(argv)
    results_dir = Path(args.results)
    try:
        if args.command == "run":
            return _run_study(
                args.study, args.workers, results_dir, allow_code=args.allow_code, allow_outside=args.allow_outside
            )
        if args.command == "export":
            study = load_study(results_dir / args.study)
            print(f"exported {export_records([Path(p) for p in args.sources], study.folder)} records")
            return 0
        page = render_page(load_studies(results_dir), Path(args.page).parent, plots=not args.check)
    except ValueError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    target = Path(args.page)
    if args.check:
        current = target.read_text(encoding="utf-8") if target.is_file() else ""
        if current != page:
            command = "python -m eval_libero.reporting.report"
            print(f"{target} is out of date with {results_dir}: run `{command}`", file=sys.stderr)
            return 1
        return 0
    target.write_text(page, encoding="utf-8")
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
