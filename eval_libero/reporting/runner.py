"""``report run STUDY``: run (or resume) a study's planned ``sgac-eval`` commands and export their records.

Each of the study's ``commands`` runs as ``python -m eval_libero.cli <command> --out runs/studies/<study>/<k>``,
seeded with the committed records of the study and of its ``reference_study`` (``sgac-eval --resume-from``, so a
fresh clone does not rerun them); after every command the run folders' records are merged into the study folder
(:func:`eval_libero.reporting.merge.export_records`), so the committed file grows as the study runs. A command that
ended with status 0 and no episode whose latest record is an error leaves :data:`DONE_FILE` in its run folder (the
command and the size of the folder's records file); a later ``report run`` skips that command while both still
match, instead of starting ``sgac-eval`` only to find every episode recorded (about 20 s of imports and loading
each, minutes for a long study). A resume would run nothing there either: errors are the only records it retries.

Invariant: a study's ``study.json`` is data, and this turns it into processes; :func:`check_study_is_safe` refuses,
before any command runs, a study that would load a ``py:`` policy (code) or reach outside the results folder, unless
the caller allows it explicitly.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from eval_libero.reporting.merge import export_records, load_study, read_records
from eval_libero.reporting.study import Study

__all__ = ["DONE_FILE", "check_study_is_safe", "run_study"]

DONE_FILE = "command_done.json"
"""In a command's run folder: ``{"command": [...], "results_bytes": n}`` once it has run to completion."""


def _is_done(out: Path, command: list[str]) -> bool:
    """The run folder ``out`` records ``command`` as complete and its records file is the one it left."""
    try:
        marker = json.loads((out / DONE_FILE).read_text(encoding="utf-8"))
        size = (out / "results.jsonl").stat().st_size
    except (OSError, ValueError):
        return False
    return isinstance(marker, dict) and marker.get("command") == command and marker.get("results_bytes") == size


def _mark_done(out: Path, command: list[str]) -> None:
    """Leave :data:`DONE_FILE` in ``out`` when every episode's latest record there reached an outcome."""
    results = out / "results.jsonl"
    if not results.is_file():
        return
    if any(r.get("error") is not None for r in read_records(results)):
        return  # a resume retries these: the command is not done
    marker = {"command": command, "results_bytes": results.stat().st_size}
    (out / DONE_FILE).write_text(json.dumps(marker) + "\n", encoding="utf-8")


def _reference_records(study: Study, results_dir: Path) -> Path | None:
    """The records file of the study's ``reference_study``, or ``None`` when it names none."""
    ref = study.spec.get("reference_study")
    return results_dir / ref / "results.jsonl" if ref else None


def _inside(path: Path, folder: Path) -> bool:
    """``path`` resolves (links followed) to ``folder`` or below it."""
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


def run_study(
    name: str, workers: int | None, results_dir: Path, *, allow_code: bool = False, allow_outside: bool = False
) -> int:
    """Run (or resume) every ``sgac-eval`` command of study ``name`` into ``runs/studies/<name>/<k>`` and export the
    records after each one; returns 0, or the first failing command's exit status.

    Each command resumes from the study's committed records and its ``reference_study``'s (``--resume-from``), so
    episodes already committed are not run again; every command runs, also after one that failed, except one whose
    run folder marks it complete (:data:`DONE_FILE`). ``workers``: passed on as ``--workers``.
    :func:`check_study_is_safe` runs first (``allow_code``, ``allow_outside``).

    Raises:
        ValueError: the study is refused or its plan or records are malformed (nothing runs).
    """
    check_study_is_safe(name, results_dir, allow_code=allow_code, allow_outside=allow_outside)
    study = load_study(results_dir / name)
    committed = study.folder / "results.jsonl"
    code, outs = 0, []
    for k, command in enumerate(study.spec["commands"]):
        out = Path("runs/studies") / name / str(k)
        if _is_done(out, list(command)):
            print(f"command {k} of study {name!r}: complete in {out} ({DONE_FILE}), not run again")
            outs.append(out)
            continue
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
        else:
            _mark_done(out, list(command))
        code = code or rc
        outs += [out] if (out / "results.jsonl").is_file() else []
        if outs:  # export after every command, so the committed file grows as the study runs
            print(f"exported {export_records(outs, study.folder)} records into {study.folder / 'results.jsonl'}")
    return code
