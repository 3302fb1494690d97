"""The one schema of a ``results.jsonl`` record, shared by every reader and writer.

A record is one JSON object per line (see :mod:`eval_libero.run.records` for what each field means). This module says
which fields a record must have, which it may have, and the JSON type and range of each; every program that reads
or writes records checks them here:

* ``sgac-eval`` (:mod:`eval_libero.run.records`): :class:`~eval_libero.run.records.ResultsWriter` refuses to write a
  record the schema rejects (``ValueError`` naming the field); the run-folder reader skips such a line with a
  :class:`~eval_libero.run.records.ResultsFileWarning` naming the file and line (a run killed mid-write must resume);
* ``python -m eval_libero.reporting.report export`` refuses a run folder or study file holding one
  (``file:line: reason``, exit 2), and validates each trimmed record before writing it;
* the page (``python -m eval_libero.reporting.report`` and ``--check``) refuses a committed study file holding one
  (exit 2).

Required fields (a record lacks none of them):

=================  ==================================  ============================================================
field              JSON type                           range
=================  ==================================  ============================================================
``key``            string                              non-empty
``method``         string                              non-empty
``params``         object                              any
``P``              number (not a boolean)              finite, >= 0 (move level: LIBERO cm/s, Push-T px/step)
``task``           integer                             >= 0
``init``           integer                             >= 0
``seed``           integer                             >= 0
``success``        boolean (``true`` / ``false``)      a string such as ``"false"`` is refused
``steps``          integer                             >= 0 (control steps)
``model_calls``    integer                             >= 0
``replans``        integer                             >= 0
=================  ==================================  ============================================================

Optional fields, checked when present: ``error`` (string or null), ``traceback`` (string), ``attempt`` (integer
>= 1), ``setup`` (string), ``platform`` (string), ``previous_errors`` (list of strings), ``wall_s`` (number >= 0, s),
``latency_p50_ms`` / ``latency_p95_ms`` (number >= 0 or null, ms), ``call_latency_ms`` (list of numbers >= 0,
ms), ``video`` / ``video_error`` (string), ``envs_per_worker`` (integer >= 1), ``trace`` (object: ``replanned``
a list of booleans, ``similarity`` a list of numbers or nulls, ``age`` a list of integers >= 0 or nulls, ``gripper``
a list of -1 / 0 / 1, ``hand_bowl_mm`` / ``bowl_plate_mm`` lists of integers >= 0 or nulls, Push-T's ``coverage``
a list of numbers in [0, 1]), ``noise`` (number >= 0: the noise perturbation's σ), Push-T's ``max_coverage`` /
``final_coverage`` (numbers in [0, 1]), ``replan_rate`` (number >= 0), ``denoiser_evals`` (integer >= 0: denoiser
evaluations, rows × denoising steps), ``age_mean`` (number >= 0 or null), ``age_max`` (integer >= 0 or null) and
``realtime`` (object: ``model`` and ``idle`` strings, ``latency_ms`` a number >= 0 or null, ``delay_steps`` an
integer >= 0 or null, ``calls``, ``max_delay_steps`` and ``idle_steps`` integers >= 0). Other fields are allowed (a
newer harness may add some) and left unchecked. Integers are JSON integers: ``3.0`` is not an integer, ``true`` is
not a number.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["OPTIONAL_FIELDS", "REQUIRED_FIELDS", "RecordError", "check_record", "record_problem"]


# ---------------------------------------------------------------------------------------------- value checks
Check = Callable[[Any], str | None]
"""A field check: ``None`` when the value is valid, else what it must be (e.g. ``"an integer >= 0"``)."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _string(non_empty: bool = False) -> Check:
    what = "a non-empty string" if non_empty else "a string"
    return lambda v: None if isinstance(v, str) and (v or not non_empty) else what


def _integer(minimum: int) -> Check:
    return lambda v: None if _is_int(v) and v >= minimum else f"an integer >= {minimum}"


def _number(minimum: float) -> Check:
    return lambda v: None if _is_number(v) and v >= minimum else f"a finite number >= {minimum:g}"


def _unit(v: Any) -> str | None:
    return None if _is_number(v) and 0.0 <= v <= 1.0 else "a number in [0, 1]"


def _boolean(v: Any) -> str | None:
    return None if isinstance(v, bool) else "true or false (a JSON boolean)"


def _object(v: Any) -> str | None:
    return None if isinstance(v, dict) else "a JSON object"


def _or_null(check: Check) -> Check:
    return lambda v: None if v is None or check(v) is None else f"{check(v)} or null"


def _list_of(check: Check) -> Check:
    def run(v: Any) -> str | None:
        if not isinstance(v, list):
            return "a list"
        for i, item in enumerate(v):
            problem = check(item)
            if problem is not None:
                return f"a list whose items are {problem} (item {i} is {item!r})"
        return None

    return run


def _fields_of(fields: Mapping[str, Check]) -> Check:
    """An object whose listed fields, when present, pass their checks (other fields are allowed)."""

    def run(v: Any) -> str | None:
        if not isinstance(v, dict):
            return "a JSON object"
        for name, check in fields.items():
            if name in v:
                problem = check(v[name])
                if problem is not None:
                    return f"an object whose {name} is {problem} (got {v[name]!r})"
        return None

    return run


REQUIRED_FIELDS: dict[str, Check] = {
    "key": _string(non_empty=True),
    "method": _string(non_empty=True),
    "params": _object,
    "P": _number(0.0),
    "task": _integer(0),
    "init": _integer(0),
    "seed": _integer(0),
    "success": _boolean,
    "steps": _integer(0),
    "model_calls": _integer(0),
    "replans": _integer(0),
}
"""Fields every record has, with their checks."""

OPTIONAL_FIELDS: dict[str, Check] = {
    "error": _or_null(_string()),
    "traceback": _string(),
    "attempt": _integer(1),
    "setup": _string(non_empty=True),
    "platform": _string(non_empty=True),
    "previous_errors": _list_of(_string()),
    "wall_s": _number(0.0),
    "latency_p50_ms": _or_null(_number(0.0)),
    "latency_p95_ms": _or_null(_number(0.0)),
    "call_latency_ms": _list_of(_number(0.0)),
    "video": _string(),
    "video_error": _string(),
    "envs_per_worker": _integer(1),
    "trace": _fields_of(
        {
            "replanned": _list_of(_boolean),
            "similarity": _list_of(_or_null(_number(-math.inf))),
            "age": _list_of(_or_null(_integer(0))),
            "gripper": _list_of(_integer(-1)),
            "hand_bowl_mm": _list_of(_or_null(_integer(0))),
            "bowl_plate_mm": _list_of(_or_null(_integer(0))),
            "coverage": _list_of(_unit),
        }
    ),
    "noise": _number(0.0),
    "max_coverage": _unit,
    "final_coverage": _unit,
    "replan_rate": _number(0.0),
    "denoiser_evals": _integer(0),
    "age_mean": _or_null(_number(0.0)),
    "age_max": _or_null(_integer(0)),
    "realtime": _fields_of(
        {
            "model": _string(non_empty=True),
            "idle": _string(non_empty=True),
            "latency_ms": _or_null(_number(0.0)),
            "delay_steps": _or_null(_integer(0)),
            "calls": _integer(0),
            "max_delay_steps": _integer(0),
            "idle_steps": _integer(0),
        }
    ),
}
"""Fields a record may have, with their checks (applied when present)."""


# ---------------------------------------------------------------------------------------------- checking
class RecordError(ValueError):
    """A record the schema rejects; the message starts with ``file:line:`` when they are known.

    Attributes:
        path: the file (``None`` when the record was not read from one).
        line: the 1-based line number (``None`` likewise).
        reason: what is wrong, e.g. ``"success must be true or false (a JSON boolean), got 'false'"``.
    """

    def __init__(self, reason: str, path: str | None = None, line: int | None = None) -> None:
        self.path, self.line, self.reason = path, line, reason
        where = f"{path}:{line}: " if path is not None and line is not None else f"{path}: " if path else ""
        super().__init__(f"{where}malformed record: {reason}")


def record_problem(value: Any) -> str | None:
    """Why ``value`` (a decoded JSON value) is not a valid record, or ``None`` when it is one.

    The reason names the first offending field and its value, e.g. ``"success must be true or false (a JSON
    boolean), got 'false'"`` or ``"a record without success"``.
    """
    if not isinstance(value, dict):
        return f"a JSON {type(value).__name__}, not a record (a JSON object)"
    missing = [name for name in REQUIRED_FIELDS if name not in value]
    if missing:
        return f"a record without {', '.join(missing)}"
    for table in (REQUIRED_FIELDS, OPTIONAL_FIELDS):
        for name, check in table.items():
            if name in value:
                problem = check(value[name])
                if problem is not None:
                    return f"{name} must be {problem}, got {value[name]!r}"
    return None


def check_record(value: Any, path: str | None = None, line: int | None = None) -> dict[str, Any]:
    """``value`` when it is a valid record; else raises :class:`RecordError` naming ``path:line`` and the field."""
    problem = record_problem(value)
    if problem is not None:
        raise RecordError(problem, None if path is None else str(path), line)
    return value
