"""Committed traces: ``traces.jsonl.gz`` beside a study's records, written deterministically, checked on load, and
read back into phases (reach / carry / place) for the page."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest

from eval_libero.reporting import merge, render
from eval_libero.reporting.traces import PLACE_MM, TRACE_FILE, phase_stats, phases, read_traces, write_traces
from eval_libero.run.schema import RecordError


def _trace(steps: int = 12, replan_every: int = 3) -> dict:
    return {
        "replanned": [i % replan_every == 0 for i in range(steps)],
        "similarity": [None] + [0.9] * (steps - 1),
        "age": [i % replan_every for i in range(steps)],
        "gripper": [-1] * 4 + [1] * 6 + [-1] * (steps - 10),
        "hand_bowl_mm": [100 - i for i in range(steps)],
        "bowl_plate_mm": [300] * 8 + [PLACE_MM - 1] * (steps - 8),
    }


def _record(method: str, init: int, success: bool, trace: dict | None) -> dict:
    record = {
        "key": json.dumps([method, init]), "method": method, "params": {}, "P": 1.0, "task": 0, "init": init,
        "seed": init, "success": success, "error": None, "steps": 12, "model_calls": 12, "replans": 4,
        "replan_rate": 0.33, "age_mean": 1.0, "age_max": 2,
    }
    if trace is not None:
        record["trace"] = trace
    return record


def _study(folder: Path) -> Path:
    folder.mkdir(parents=True)
    spec = {
        "title": "Traced", "kind": "table", "arms": [{"label": "ac", "method": "ac"}, {"label": "ol", "method": "ol"}],
        "P": [1], "tasks": [0], "inits": [0, 1], "seeds": [0], "references": ["ol"], "commands": [["--methods", "ac"]],
    }
    (folder / "study.json").write_text(json.dumps(spec))
    return folder


def test_phases_follow_the_gripper_and_the_bowl_plate_distance() -> None:
    assert phases(_trace()) == ["reach"] * 4 + ["carry"] * 4 + ["place"] * 4
    reopened = {**_trace(), "bowl_plate_mm": [300] * 12}  # the gripper opening after the carry is a placement too
    assert phases(reopened) == ["reach"] * 4 + ["carry"] * 6 + ["place"] * 2
    assert phases({"replanned": [True, False]}) == ["reach", "reach"]  # no world arrays: one phase
    stats = phase_stats([_trace()])
    assert stats.steps == {"reach": 4, "carry": 4, "place": 4}
    assert stats.replan_rate("reach") == pytest.approx(2 / 4)  # steps 0 and 3
    assert stats.age("carry") == pytest.approx((1 + 2 + 0 + 1) / 4)  # steps 4..7
    assert stats.similarity("reach") == pytest.approx(0.9)  # the first step has none


def test_export_moves_traces_to_a_deterministic_gzip_and_the_records_keep_their_summaries(tmp_path: Path) -> None:
    study = _study(tmp_path / "results" / "s")
    run = tmp_path / "run"
    run.mkdir()
    records = [
        _record("ac", 0, True, _trace()), _record("ol", 0, False, _trace(replan_every=8)), _record("ac", 1, True, None)
    ]
    (run / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert merge.export_records([run], study) == 3
    kept = [json.loads(line) for line in (study / "results.jsonl").read_text().splitlines()]
    assert all("trace" not in r for r in kept) and all(r["replan_rate"] == 0.33 for r in kept)
    first = (study / TRACE_FILE).read_bytes()
    assert gzip.decompress(first).count(b"\n") == 2  # the record without a trace has none
    merge.export_records([run], study)
    assert (study / TRACE_FILE).read_bytes() == first, "rewriting the same traces must not change a byte"
    loaded = merge.load_study(study)
    assert len(loaded.traces) == 2 and loaded.traces[merge.record_identity(records[0])] == _trace()

    # a run seeded from the committed records (they hold no trace) keeps the committed traces
    seeded = tmp_path / "seeded"
    seeded.mkdir()
    (seeded / "results.jsonl").write_text((study / "results.jsonl").read_text())
    merge.export_records([seeded], study)
    assert (study / TRACE_FILE).read_bytes() == first

    # a rerun of an episode without a trace drops the stale one; the committed record of the other episodes stays
    (run / "results.jsonl").write_text(json.dumps(_record("ac", 0, False, None)) + "\n")
    merge.export_records([run], study)
    assert len(read_traces(study / TRACE_FILE)) == 1

    page = render.render_page(merge.load_studies(tmp_path / "results"), tmp_path, plots=True)
    assert "replans per step" in page and "| ol | 1 | 0/1 |" in page
    assert (study / "phases.png").is_file()


def test_a_malformed_or_orphaned_trace_is_refused_naming_the_file(tmp_path: Path) -> None:
    study = _study(tmp_path / "s")
    (study / "results.jsonl").write_text(json.dumps(_record("ac", 0, True, None)) + "\n")
    write_traces(study / TRACE_FILE, {json.dumps([None, "other"]): _trace()})
    with pytest.raises(ValueError, match="traces have no record"):
        merge.load_study(study)
    (study / TRACE_FILE).write_bytes(gzip.compress(b'{"id": [null, "k"], "trace": {"replanned": "yes"}}\n'))
    with pytest.raises(RecordError, match=rf"{TRACE_FILE}:1: .*trace must be"):
        read_traces(study / TRACE_FILE)
    (study / TRACE_FILE).write_bytes(b"not gzip")
    with pytest.raises(RecordError, match="not a gzip file"):
        read_traces(study / TRACE_FILE)
    assert write_traces(study / TRACE_FILE, {}) is None and not (study / TRACE_FILE).exists()
