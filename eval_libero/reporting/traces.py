"""Committed per-step traces: one compact gzip file beside a study's records, and what the page reads from it.

A study folder holds ``results.jsonl`` (one line per episode, diffable, what the tables cite) and
``traces.jsonl.gz``: one line per episode that recorded a trace, ``{"id": [setup, key], "trace": {...}}``, sorted
by id, with the per-step arrays of :func:`eval_libero.run.records.trace_fields` (``replanned``, ``similarity``,
``age``, ``gripper``, ``hand_bowl_mm``, ``bowl_plate_mm``). The file is written deterministically (gzip
``mtime = 0``), so rewriting unchanged traces changes no byte, and every trace is checked against the record
schema's ``trace`` field; a trace whose episode has no record is refused.

A replan's *cause* follows from the trace: a replan with a similarity is AC (or a variant) rejecting its plan; one
without (OL / BID schedule, CL every step, EMA's first chunk, any rule's first chunk) is the rule's schedule.

*Phases* (:func:`phases`), the paper's Fig. 4 view of an episode, from the executed gripper command and the
bowl–plate distance: ``reach`` until the gripper first closes, ``carry`` while it is closed and the bowl is
farther than :data:`PLACE_MM` from the plate, ``place`` once it is closer (or the gripper has opened again after
the carry).
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from eval_libero.run.lock import write_atomic
from eval_libero.run.schema import OPTIONAL_FIELDS, RecordError

__all__ = [
    "PHASES",
    "PLACE_MM",
    "TRACE_FILE",
    "PhaseStats",
    "phase_stats",
    "phases",
    "read_traces",
    "write_traces",
]

TRACE_FILE = "traces.jsonl.gz"
PHASES: tuple[str, ...] = ("reach", "carry", "place")
PLACE_MM = 80
"""Bowl–plate distance (mm) below which a carried bowl counts as being placed."""

_CHECK_TRACE = OPTIONAL_FIELDS["trace"]


def read_traces(path: Path) -> dict[str, dict[str, Any]]:
    """Identity (``json.dumps([setup, key])``) → trace, from a ``traces.jsonl.gz`` (empty when it does not exist).

    Raises :class:`~eval_libero.run.schema.RecordError` naming ``path:line`` for a line that is not JSON, has no
    ``[setup, key]`` id or whose trace the record schema rejects.
    """
    if not path.is_file():
        return {}
    try:
        text = gzip.decompress(path.read_bytes()).decode("utf-8")
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise RecordError(f"not a gzip file of UTF-8 JSON lines ({exc})", str(path)) from None
    out: dict[str, dict[str, Any]] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as exc:
            raise RecordError(f"not a JSON trace line ({exc})", str(path), number) from None
        ident = entry.get("id") if isinstance(entry, dict) else None
        if not (isinstance(ident, list) and len(ident) == 2 and isinstance(ident[1], str)):
            raise RecordError(f"a trace line needs an id [setup, key], got {ident!r}", str(path), number)
        trace = entry.get("trace")
        problem = _CHECK_TRACE(trace)
        if problem is not None:
            raise RecordError(f"trace must be {problem}, got {trace!r:.80}", str(path), number)
        out[json.dumps(ident)] = trace
    return out


def write_traces(path: Path, traces: Mapping[str, Mapping[str, Any]]) -> Path | None:
    """Write ``traces`` (identity → trace) to ``path`` sorted, deterministically and atomically; with no trace, remove
    the file. Returns the path written (``None`` when none)."""
    if not traces:
        path.unlink(missing_ok=True)
        return None
    lines = [
        json.dumps({"id": json.loads(ident), "trace": traces[ident]}, sort_keys=True, allow_nan=False,
                   separators=(",", ":"))
        for ident in sorted(traces)
    ]
    data = gzip.compress("".join(line + "\n" for line in lines).encode("utf-8"), compresslevel=9, mtime=0)
    return write_atomic(path, data)


def phases(trace: Mapping[str, Any]) -> list[str]:
    """The phase of every step of a trace (``reach``, ``carry``, ``place``; see the module docstring). A trace without
    the world arrays (``gripper``) is all ``reach``."""
    gripper = trace.get("gripper") or []
    plate = trace.get("bowl_plate_mm") or []
    steps = len(trace.get("replanned") or [])
    out, closed_once, placing = [], False, False
    for i in range(steps):
        g = gripper[i] if i < len(gripper) else -1
        near = i < len(plate) and plate[i] is not None and plate[i] < PLACE_MM
        if g > 0:
            closed_once = True
        if closed_once and (near or g <= 0):
            placing = True
        out.append("place" if placing else "carry" if closed_once else "reach")
    return out


class PhaseStats:
    """Per phase over a set of traces: steps, replans, the mean executed-action age and the mean similarity.

    Attributes:
        steps, replans: ``{phase: int}``.
        age_sum, age_n, sim_sum, sim_n: sums and counts behind :meth:`age` and :meth:`similarity`.
    """

    def __init__(self) -> None:
        self.steps = dict.fromkeys(PHASES, 0)
        self.replans = dict.fromkeys(PHASES, 0)
        self.age_sum = dict.fromkeys(PHASES, 0.0)
        self.age_n = dict.fromkeys(PHASES, 0)
        self.sim_sum = dict.fromkeys(PHASES, 0.0)
        self.sim_n = dict.fromkeys(PHASES, 0)

    def add(self, trace: Mapping[str, Any]) -> None:
        """Count one episode's trace."""
        ages, sims, replanned = trace.get("age") or [], trace.get("similarity") or [], trace.get("replanned") or []
        for i, phase in enumerate(phases(trace)):
            self.steps[phase] += 1
            self.replans[phase] += int(bool(replanned[i]))
            if i < len(ages) and ages[i] is not None:
                self.age_sum[phase] += ages[i]
                self.age_n[phase] += 1
            if i < len(sims) and sims[i] is not None:
                self.sim_sum[phase] += sims[i]
                self.sim_n[phase] += 1

    def replan_rate(self, phase: str) -> float:
        """Replans per control step in ``phase`` (NaN without a step)."""
        return self.replans[phase] / self.steps[phase] if self.steps[phase] else math.nan

    def age(self, phase: str) -> float:
        """Mean age (control steps) of the executed actions in ``phase`` (NaN without one)."""
        return self.age_sum[phase] / self.age_n[phase] if self.age_n[phase] else math.nan

    def similarity(self, phase: str) -> float:
        """Mean AC similarity in ``phase`` (NaN where none was measured)."""
        return self.sim_sum[phase] / self.sim_n[phase] if self.sim_n[phase] else math.nan


def phase_stats(traces: Iterable[Mapping[str, Any]]) -> PhaseStats:
    """:class:`PhaseStats` over ``traces``."""
    stats = PhaseStats()
    for trace in traces:
        stats.add(trace)
    return stats
