"""One run per output folder: the lock on --out, a second run refused naming the holder, atomic setup writes."""

from __future__ import annotations

import json
import os
import socket
import threading
from pathlib import Path

import pytest

from eval_libero import cli
from eval_libero.run.lock import LOCK_FILE, OutputLock, OutputLockedError, write_atomic
from eval_libero.run.records import SETUP_FILE, check_resume

_ARGS = ["--policy", "scripted", "--methods", "cl", "--P", "0", "--tasks", "0", "--episodes", "1", "--no-progress"]


def test_a_second_lock_on_a_folder_is_refused_naming_the_holder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with OutputLock(out) as first:
        assert first.held and (out / LOCK_FILE).is_file()
        holder = json.loads((out / LOCK_FILE).read_text())
        assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
        with pytest.raises(OutputLockedError, match=rf"--out '{out}' is in use by another sgac-eval run: pid "
                                                    rf"{os.getpid()} on host {socket.gethostname()}, started "):
            OutputLock(out).acquire()
    assert not first.held
    with OutputLock(out) as again:  # released: the next run takes it (the file stays)
        assert again.held


def test_a_second_sgac_eval_into_a_held_folder_exits_2_naming_the_holder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    with OutputLock(out):  # another run holds the folder
        with pytest.raises(SystemExit) as exited:
            cli.main([*_ARGS, "--out", str(out)])
        assert exited.value.code == 2
    err = capsys.readouterr().err
    assert f"--out '{out}' is in use by another sgac-eval run: pid {os.getpid()}" in err
    assert not (out / "results.jsonl").exists() and not (out / SETUP_FILE).exists()  # nothing written


def test_the_resume_check_runs_under_the_lock_and_the_plan_releases_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "fresh"  # not there yet: the lock is taken (creating it) right before the check
    seen: list[bool] = []

    def check(folder: Path, setup: dict) -> None:
        try:
            OutputLock(folder).acquire().release()
            seen.append(False)
        except OutputLockedError:
            seen.append(True)
        check_resume(folder, setup)

    monkeypatch.setattr(cli, "check_resume", check)
    plan = cli.prepare_run(cli.build_parser().parse_args([*_ARGS, "--out", str(out)]))
    assert seen == [True] and plan.lock.held
    plan.lock.release()
    OutputLock(out).acquire().release()


def test_a_refused_run_releases_the_lock(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    out.mkdir()
    with pytest.raises(SystemExit):
        cli.main([*_ARGS, "--out", str(out), "--workers", "0"])
    assert "--workers: must be >= 1" in capsys.readouterr().err
    OutputLock(out).acquire().release()  # not left held


def test_write_atomic_replaces_whole_files_and_leaves_no_temporary(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "run_config.json"
    write_atomic(target, "old\n")
    write_atomic(target, "new\n")
    assert target.read_text() == "new\n" and sorted(p.name for p in tmp_path.iterdir()) == ["run_config.json"]

    def fail(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(target, "torn\n")
    assert target.read_text() == "new\n" and sorted(p.name for p in tmp_path.iterdir()) == ["run_config.json"]


def test_simultaneous_setup_writes_never_share_a_temporary_file(tmp_path: Path) -> None:
    """Two writers of setup.json at once (each adding a weak checkpoint) used to share 'setup.json.tmp': one
    os.replace then found no file (FileNotFoundError)."""
    base = {"policy": {"p": 1}, "env": {"e": 2}}
    errors: list[BaseException] = []

    def writer(tag: str) -> None:
        try:
            for i in range(60):
                check_resume(tmp_path, {**base, "weak_checkpoints": {f"{tag}{i}": "sha"}})
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(t,)) for t in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert json.loads((tmp_path / SETUP_FILE).read_text())["policy"] == {"p": 1}
    assert [p.name for p in tmp_path.iterdir()] == [SETUP_FILE]


def test_write_atomic_keeps_the_usual_permissions(tmp_path: Path) -> None:
    import stat

    target = tmp_path / "setup.json"
    write_atomic(target, "{}\n")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask  # not mkstemp's 0o600
    target.chmod(0o640)
    write_atomic(target, "{}\n")
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
