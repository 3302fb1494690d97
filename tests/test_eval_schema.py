"""One record schema for every reader and writer: sgac-eval's reader and writer, `report export` and the page."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eval_libero.reporting import merge, report
from eval_libero.run.records import ResultsFileWarning, ResultsWriter, read_results
from eval_libero.run.schema import RecordError, check_record, record_problem

REPO = Path(__file__).resolve().parents[1]


def _record(init: int = 10, **changes: object) -> dict:
    record = {
        "key": json.dumps(["ol", init]), "method": "ol", "params": {}, "P": 0.0, "task": 0, "init": init, "seed": 7,
        "success": True, "error": None, "steps": 10, "model_calls": 2, "replans": 2, "attempt": 1, "setup": "s",
    }
    record.update(changes)
    return {k: v for k, v in record.items() if v is not _DROP}


_DROP = object()


def _study(folder: Path, records: list[dict]) -> Path:
    folder.mkdir(parents=True)
    spec = {"title": "T", "kind": "table", "arms": [{"label": "ol", "method": "ol"}], "P": [0], "tasks": [0],
            "inits": [10, 11], "seeds": [7], "commands": [["--methods", "ol"]]}
    (folder / "study.json").write_text(json.dumps(spec))
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return folder


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"success": "false"}, "success must be true or false (a JSON boolean), got 'false'"),
        ({"success": 0}, "success must be true or false"),
        ({"success": _DROP}, "a record without success"),
        ({"steps": "3"}, "steps must be an integer >= 0, got '3'"),
        ({"steps": 3.0}, "steps must be an integer >= 0, got 3.0"),
        ({"model_calls": True}, "model_calls must be an integer >= 0, got True"),
        ({"replans": -1}, "replans must be an integer >= 0, got -1"),
        ({"key": ["ol", 10]}, "key must be a non-empty string"),
        ({"P": float("nan")}, "P must be a finite number >= 0"),
        ({"P": True}, "P must be a finite number >= 0, got True"),
        ({"error": 3}, "error must be a string or null, got 3"),
        ({"attempt": 0}, "attempt must be an integer >= 1, got 0"),
        ({"realtime": {"calls": "2"}}, "realtime must be an object whose calls is an integer >= 0"),
    ],
)
def test_the_schema_names_the_field_and_the_value(changes: dict, reason: str) -> None:
    assert reason in str(record_problem(_record(**changes)))
    with pytest.raises(RecordError, match="results.jsonl:4: malformed record: "):
        check_record(_record(**changes), "results.jsonl", 4)


def test_every_committed_record_passes_the_schema() -> None:
    files = sorted((REPO / "docs" / "results").glob("*/results.jsonl"))
    assert files
    for file in files:
        for number, line in enumerate(file.read_text(encoding="utf-8").splitlines(), start=1):
            assert record_problem(json.loads(line)) is None, f"{file}:{number}"


def test_export_refuses_a_string_success_naming_the_file_and_line(tmp_path: Path) -> None:
    study = _study(tmp_path / "results" / "main", [_record(10)])
    before = (study / "results.jsonl").read_bytes()
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.jsonl").write_text(json.dumps(_record(10)) + "\n" + json.dumps(_record(11, success="false")) + "\n")
    with pytest.raises(RecordError, match=r"run/results.jsonl:2: malformed record: success must be true or false"):
        merge.export_records([run], study)
    assert (study / "results.jsonl").read_bytes() == before  # nothing exported
    with pytest.raises(SystemExit) as exited:
        report.main(["--results", str(tmp_path / "results"), "export", "main", "--from", str(run)])
    assert exited.value.code == 2 and (study / "results.jsonl").read_bytes() == before


def test_export_refuses_a_record_without_success_with_an_error_not_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _study(tmp_path / "results" / "main", [])
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.jsonl").write_text(json.dumps(_record(11, success=_DROP)) + "\n")
    with pytest.raises(SystemExit) as exited:
        report.main(["--results", str(tmp_path / "results"), "export", "main", "--from", str(run)])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert "results.jsonl:1: malformed record: a record without success" in err and "Traceback" not in err


def test_export_still_skips_the_torn_last_line_of_a_running_sgac_eval(tmp_path: Path) -> None:
    study = _study(tmp_path / "results" / "main", [])
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.jsonl").write_text(json.dumps(_record(10)) + "\n" + json.dumps(_record(11))[:30])
    assert merge.export_records([run], study) == 1


def test_the_page_and_check_refuse_a_committed_malformed_record(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    results = tmp_path / "results"
    _study(results / "main", [_record(10), _record(11, success="false")])
    page = tmp_path / "RESULTS.md"
    args = ["--results", str(results), "--page", str(page)]
    with pytest.raises(SystemExit) as exited:
        report.main([*args, "--check"])
    assert exited.value.code == 2
    assert "main/results.jsonl:2: malformed record: success must be true or false" in capsys.readouterr().err
    with pytest.raises(RecordError, match=":2: "):
        merge.load_studies(results)
    assert not page.exists()


def test_sgac_evals_reader_skips_a_malformed_record_naming_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    path.write_text(json.dumps(_record(10)) + "\n" + json.dumps(_record(11, steps=2.5)) + "\n")
    with pytest.warns(ResultsFileWarning, match=r"results.jsonl:2: skipped a line that is steps must be an integer"):
        assert [r["init"] for r in read_results(path)] == [10]


def test_the_writer_refuses_a_malformed_record_and_writes_nothing(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    writer = ResultsWriter(path)
    try:
        writer.write(_record(10, success=np.bool_(True), steps=np.int64(4)))  # numpy scalars are written as JSON
        with pytest.raises(RecordError, match="success must be true or false"):
            writer.write(_record(11, success="false"))
    finally:
        writer.close()
    (line,) = path.read_text().splitlines()
    assert json.loads(line)["success"] is True and json.loads(line)["steps"] == 4
