"""A study's plan: ``study.json`` read into typed :class:`Arm` and :class:`Study` objects, and validated.

A *study* is a folder ``docs/results/<name>/`` with

* ``study.json`` — what was planned: ``title``, ``purpose``, ``kind`` (``"table"``: arms × P; ``"sweep"``: groups of
  arms that vary one parameter), ``arms`` (``label``, ``method``, ``params`` — a record belongs to the arm whose
  method equals and whose listed params all equal the record's, and optionally ``where``: dotted record paths and
  their values, e.g. ``{"realtime.latency_ms": 100}``; a record matching two arms is an error),
  ``P``, ``tasks``, ``inits``, ``seeds``, ``references`` (arm labels every arm is paired against, e.g. OL and CL;
  they may live in the study named by ``reference_study``), ``commands`` (a list of ``sgac-eval`` argument lists,
  one per run, that produce the records; :mod:`eval_libero.reporting.runner` runs them), and for sweeps ``groups``
  (``title``, ``param``, ``arms``) and optionally ``overlay: true`` (one plot, one line per group, against
  ``param``); an arm may take its records from another study (``"from": "main"``: that study's records of the arm's
  method and params, e.g. real time at L = 0 from the paused main table) and give its plot position as ``x``;
  ``matrix`` (rows × columns of arms ``"<row> <column>"``, each row paired with a ``reference`` row in the same
  column, e.g. every method against OL at the same latency); and ``check_against`` (``{"study": ...,
  "where": {...}}``) compares this study's records selected by ``where`` with the other study's records of the
  same method, params and episode (outcome and step count), e.g. to show that ``--realtime --latency-ms 0``
  reproduces the paused harness;
* ``results.jsonl`` — the records, trimmed to the fields a page needs
  (:data:`eval_libero.reporting.merge.KEPT_FIELDS`);
* ``traces.jsonl.gz`` — their per-step traces, compact (:mod:`eval_libero.reporting.traces`).

This module owns the plan: :func:`read_plan` checks the required keys and the kind and builds the arms (an arm's own
``inits`` must be a non-empty subset of the study's); :meth:`Arm.matches` says which records belong to an arm;
:class:`Study` answers per arm and P from the records it holds (read and merged by
:mod:`eval_libero.reporting.merge`). Records pair across arms by :func:`episode_id` (same task, init state, seed and
P). Nothing here reads records, renders or plots.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["FROM_STUDY", "REQUIRED_KEYS", "Arm", "Study", "episode_id", "read_plan", "record_value"]

REQUIRED_KEYS = ("title", "kind", "arms", "P", "tasks", "inits", "seeds", "commands")
"""The keys every ``study.json`` must have."""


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
        if record.get(FROM_STUDY) != self.source:
            return False
        params = record.get("params") or {}
        if record.get("method") != self.method or any(params.get(k) != v for k, v in self.params.items()):
            return False
        return all(record_value(record, path) == value for path, value in self.where.items())


FROM_STUDY = "_from_study"
"""In-memory field of a record imported from another study (:func:`eval_libero.reporting.merge.load_studies`);
never written to a file."""


def record_value(record: Mapping[str, Any], path: str) -> Any:
    """The value at a dotted ``path`` of ``record`` (e.g. ``"realtime.latency_ms"``), or ``None`` where any part of the
    path is missing."""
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
        """Episodes planned per cell (arm × P): tasks × init states × seeds of the study."""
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
        """How many of an arm's records at P ended in an error (counted apart, never as failures)."""
        arm = self.arm(label)
        return sum(1 for r in self.records if arm.matches(r) and float(r["P"]) == level and r.get("error") is not None)

    def arm(self, label: str) -> Arm:
        """The arm labelled ``label``; ``KeyError`` naming the study when it has none."""
        for arm in self.arms:
            if arm.label == label:
                return arm
        raise KeyError(f"study {self.name!r} has no arm {label!r}")


def episode_id(record: Mapping[str, Any]) -> tuple[Any, ...]:
    """What pairs two methods' records: the same task, init state, episode seed and P."""
    return (int(record["task"]), int(record["init"]), int(record["seed"]), float(record["P"]))


def _arm_inits(spec_path: Path, arm: Mapping[str, Any], inits: Sequence[int]) -> tuple[int, ...] | None:
    """An arm's own ``inits`` (a non-empty subset of the study's), or ``None``."""
    own = arm.get("inits")
    if own is None:
        return None
    if not isinstance(own, list) or not own or not set(own) <= set(inits):
        raise ValueError(f"{spec_path}: arm {arm.get('label')!r}: inits must be a non-empty list of the study's "
                         f"init states {list(inits)}, got {own!r}")
    return tuple(int(i) for i in own)


def read_plan(folder: Path) -> tuple[dict[str, Any], list[Arm]]:
    """``folder/study.json`` checked and its arms built: ``(spec, arms)``.

    Raises:
        ValueError: naming ``study.json`` when it cannot be read or is not JSON, lacks one of :data:`REQUIRED_KEYS`,
            has a ``kind`` other than ``"table"`` or ``"sweep"``, or an arm's ``inits`` are not a non-empty subset
            of the study's.
    """
    spec_path = folder / "study.json"
    try:
        spec = json.loads(spec_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{spec_path}: cannot read the study plan ({exc})") from exc
    for key in REQUIRED_KEYS:
        if key not in spec:
            raise ValueError(f"{spec_path}: missing key {key!r}")
    if spec["kind"] not in ("table", "sweep"):
        raise ValueError(f"{spec_path}: kind must be 'table' or 'sweep', got {spec['kind']!r}")
    arms = [
        Arm(a["label"], a["method"], dict(a.get("params", {})), dict(a.get("where", {})), a.get("from"), a.get("x"),
            _arm_inits(spec_path, a, spec["inits"]))
        for a in spec["arms"]
    ]
    return spec, arms
