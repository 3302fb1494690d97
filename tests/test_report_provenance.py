"""The results page states the order of events of each study as git shows it (plan first, together, or records
first), and says so when there is no history to check."""

from __future__ import annotations

import subprocess
from pathlib import Path

from eval_libero.reporting.provenance import UNCHECKED_ORDER, order_line, order_of_events


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                   env={"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t", "GIT_AUTHOR_DATE": "2026-12-01T00:00:00Z",
                        "GIT_COMMITTER_DATE": "2026-12-01T00:00:00Z", "PATH": "/usr/bin:/bin"})


def _repo(tmp_path: Path) -> Path:
    repo = tmp_path / "repo"
    (repo / "docs" / "results" / "s").mkdir(parents=True)
    _git(repo, "init", "-q")
    return repo


def _commit(repo: Path, message: str) -> None:
    _git(repo, "add", "-A")
    _git(repo, "commit", "-q", "-m", message)


def test_a_plan_committed_before_its_records_says_so_with_both_commits(tmp_path: Path) -> None:
    repo = _repo(tmp_path)
    study = repo / "docs" / "results" / "s"
    (study / "study.json").write_text("{}\n")
    (study / "results.jsonl").write_text("")  # an empty records file with the plan: no record yet
    _commit(repo, "plan")
    assert "no committed records yet" in order_line(study)
    (study / "results.jsonl").write_text('{"key": "a"}\n')
    _commit(repo, "records")
    order = order_of_events(study)
    assert order is not None and order.records is not None
    assert not order.same_commit and not order.records_first
    line = order_line(study)
    assert line.startswith(f"Order of events (git): plan first committed in {order.plan.commit} (2026-12-01)")
    assert f"before the first records in {order.records.commit}" in line


def test_plan_and_records_in_one_commit_and_no_history_are_stated(tmp_path: Path) -> None:
    repo = _repo(tmp_path)
    study = repo / "docs" / "results" / "s"
    (study / "study.json").write_text("{}\n")
    (study / "results.jsonl").write_text('{"key": "a"}\n')
    _commit(repo, "plan and records")
    assert "the plan and the first records were committed together" in order_line(study)
    plain = tmp_path / "plain"
    plain.mkdir()
    assert order_line(plain) == UNCHECKED_ORDER
