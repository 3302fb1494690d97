"""Compare two ``results.jsonl`` files episode by episode: the outcome fields must be identical.

    .venv/bin/python scripts/compare_records.py BEFORE/results.jsonl AFTER/results.jsonl

Compared per episode key: ``success``, ``steps``, ``model_calls``, ``replans``, ``error``, the real-time fields and
the per-step replan flags of the trace (when both records have one). Exits 1 when an episode is missing on one side
or any field differs (each difference is printed), else prints the count and exits 0. How the "records do not
change" check of the one-engine rewrite (commit 6c7a1f5, 2026-12-18) was done: the same plan run before and after it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

FIELDS = ("success", "steps", "model_calls", "replans", "error", "realtime")


def load(path: Path) -> dict[str, dict[str, Any]]:
    """The records of ``path`` by episode key (the last line of a key wins, as the harness reads them)."""
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            record = json.loads(line)
            out[record["key"]] = record
    return out


def differences(before: dict[str, Any], after: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """The compared fields whose values differ between two records of one episode."""
    diff = {f: (before.get(f), after.get(f)) for f in FIELDS if before.get(f) != after.get(f)}
    flags = [(r.get("trace") or {}).get("replanned") for r in (before, after)]
    if all(f is not None for f in flags) and flags[0] != flags[1]:
        diff["trace.replanned"] = (flags[0], flags[1])
    return diff


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    before, after = (load(Path(a)) for a in args)
    bad = 0
    for key in sorted(set(before) | set(after)):
        if key not in before or key not in after:
            print(f"only in {'before' if key in before else 'after'}: {key}")
            bad += 1
            continue
        diff = differences(before[key], after[key])
        if diff:
            bad += 1
            print(f"{key}: {diff}")
    print(f"{len(before)} vs {len(after)} records: {bad} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
