"""Run integrity: a results file never reports what did not run; bad settings fail before any episode.

One test (or a few) per finding, each written as the user's command:
1. duplicated flags do not inflate n;  2. resuming into a folder of another setup is refused, naming what differs;
3. ``results.jsonl`` survives any bytes;  4. setup errors stop the run before the first episode, episode errors are
retried on resume (bounded) and counted apart;  5. every bad value is named with its flag or key and file.
Plus "the policy is loaded once per worker" and the SIGKILL fault-injection test.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval_libero.cli import main
from eval_libero.methods import method_spec
from eval_libero.policies import LeRobotSource, ScriptedSource
from eval_libero.run.planning import EnvSettings, Episode, plan_episodes
from eval_libero.run.records import (
    RESULTS_FILE,
    SETUP_FILE,
    ResultsFileWarning,
    read_history,
    read_results,
    record_episodes,
    run_setup,
)

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
PLUGINS = "py:eval_plugins"


def _config(tmp_path: Path, text: str = "env: {max_steps: 3}\n", name: str = "c.yaml") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


def _run(tmp_path: Path, *argv: str, out: Path | None = None, config: str | None = None) -> int:
    out = out or tmp_path / "run"
    config = config or _config(tmp_path)
    return main([*argv, "--out", str(out), "--config", config, "--no-progress"])


def _refused(capsys: pytest.CaptureFixture[str], tmp_path: Path, *argv: str, **kw: object) -> str:
    """Run ``sgac-eval argv``; it must exit 2 before any episode; returns its stderr."""
    with pytest.raises(SystemExit) as info:
        _run(tmp_path, *argv, **kw)  # type: ignore[arg-type]
    assert info.value.code == 2
    return capsys.readouterr().err


def _lines(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / RESULTS_FILE).read_bytes().splitlines()]


# ---------------------------------------------------------------------------------------------- 1. duplicates
def test_1_repeated_tasks_and_seeds_run_and_count_each_episode_once(tmp_path: Path) -> None:
    argv = ["--policy", "scripted", "--methods", "cl", "cl", "--tasks", "0", "0", "--episodes", "1", "--P", "0", "0",
            "--seeds", "7", "7"]
    assert _run(tmp_path, *argv) == 0
    assert len(_lines(tmp_path / "run")) == 1
    assert "(n=1)" in (tmp_path / "run" / "summary.md").read_text()


def test_1_plans_are_deduplicated() -> None:
    cl = method_spec("cl")
    plan = plan_episodes([cl, method_spec("cl")], [0, 0.0, 2], [0, 0], episodes=2, seeds=[7, 7])
    assert len(plan) == len({e.key for e in plan}) == 2 * 2  # 2 levels x 2 init states


# ---------------------------------------------------------------------------------------------- 2. run setup
def test_2_resume_with_other_env_settings_or_policy_is_refused_naming_what_differs(tmp_path: Path, capsys) -> None:
    argv = ["--policy", "scripted", "--methods", "cl", "--tasks", "0", "--episodes", "1", "--P", "0"]
    assert _run(tmp_path, *argv) == 0
    out = tmp_path / "run"
    before = ((out / RESULTS_FILE).read_bytes(), (out / "run_config.json").read_bytes())

    err = _refused(capsys, tmp_path, *argv, config=_config(tmp_path, "env: {max_steps: 4}\n", "other.yaml"))
    assert "holds records of another setup" in err and "env.max_steps: 3 -> 4" in err
    constant = f"{PLUGINS}:counting"
    err = _refused(capsys, tmp_path, "--policy", constant, *argv[2:],
                   config=_config(tmp_path, f"env: {{max_steps: 3}}\npolicy: {{options: {{log: '{tmp_path}/l'}}}}\n"))
    assert "policy.policy: 'scripted' -> 'py:eval_plugins:counting'" in err
    err = _refused(capsys, tmp_path, *argv, "--start", "grasp")
    assert "env.start: 'first_step' -> 'grasp'" in err
    # nothing ran, nothing was rewritten to claim the new setup
    assert ((out / RESULTS_FILE).read_bytes(), (out / "run_config.json").read_bytes()) == before

    # the same setup resumes (and may extend the run): nothing is re-run
    assert _run(tmp_path, *argv[:-1], "0", "2") == 0
    records = _lines(out)
    assert [r["P"] for r in records] == [0.0, 2.0]
    assert len({r["setup"] for r in records}) == 1
    from eval_libero.run.records import platform_id  # each record says what ran it; run_config.json what that is

    assert {r["platform"] for r in records} == {platform_id()}
    assert json.loads((out / "run_config.json").read_text())["platform"]["id"] == platform_id()


def test_2_a_checkpoint_whose_weights_changed_is_another_setup(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text("{}")
    (ckpt / "model.safetensors").write_bytes(b"weights v1")
    (ckpt / "train_log.json").write_text("[]")
    source = LeRobotSource(str(ckpt), device="cpu")
    first = source.identity()
    (ckpt / "train_log.json").write_text("[1]")  # a log is not the policy
    assert source.identity() == first
    (ckpt / "model.safetensors").write_bytes(b"weights v2")
    assert source.identity()["files_sha256"] != first["files_sha256"]


def test_2_records_written_without_a_setup_are_readable_but_not_resumed_into(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    out.mkdir()
    legacy = {"key": "k", "method": "cl", "params": {}, "P": 0.0, "task": 0, "init": 0, "seed": 1, "success": True,
              "steps": 3, "model_calls": 3, "replans": 3, "error": None}
    (out / RESULTS_FILE).write_text(json.dumps(legacy) + "\n")
    assert read_results(out / RESULTS_FILE) == [legacy]
    err = _refused(capsys, tmp_path, "--policy", "scripted", "--methods", "cl", "--tasks", "0", "--episodes", "1",
                   "--P", "0")
    assert "1 record(s) written without a setup (an older sgac-eval)" in err


# ---------------------------------------------------------------------------------------------- 3. any bytes
def _record(key: str, **extra: object) -> dict:
    return {"key": key, "method": "cl", "params": {}, "P": 0.0, "task": 0, "init": 0, "seed": 1, "success": False,
            "steps": 3, "model_calls": 3, "replans": 3, "error": None, **extra}


def _line(key: str, **extra: object) -> bytes:
    return json.dumps(_record(key, **extra)).encode() + b"\n"


def test_3_unreadable_lines_are_skipped_with_their_line_number(tmp_path: Path) -> None:
    path = tmp_path / RESULTS_FILE
    path.write_bytes(
        _line("a") + b"\x00" * 64 + b"\n" + b"\xff\xfe not utf-8\n" + b'{"key": [1, 2]}\n' + b'{"key": "x"}\n'
        + b"[1, 2]\n" + b"\x00\x00" + _line("b") + _line("c")[:-1]  # NULs before a record; last lacks its newline
    )
    with pytest.warns(ResultsFileWarning) as caught:
        keys = [r["key"] for r in read_results(path)]
    assert keys == ["a", "b", "c"]  # the complete last record lacking its newline is kept
    messages = "\n".join(str(w.message) for w in caught)
    for number in (2, 3, 4, 5, 6):
        assert f"{RESULTS_FILE}:{number}: skipped" in messages


def test_3_resume_appends_after_a_complete_record_that_lacked_its_newline(tmp_path: Path) -> None:
    episodes = plan_episodes([method_spec("cl")], [0.0], [0], episodes=2, seeds=[7])
    out = tmp_path / "run"
    out.mkdir()
    first = _record(episodes[0].key, task=0, init=0, seed=episodes[0].seed)
    (out / RESULTS_FILE).write_bytes(json.dumps(first).encode())  # no newline: a kill right before it

    def fake(todo: list[Episode]):
        for e in todo:
            yield _record(e.key, init=e.init, seed=e.seed, success=True)

    records = record_episodes(episodes, out, fake, progress=False)
    assert [r["key"] for r in records] == [e.key for e in episodes]
    assert records[0]["success"] is False  # kept, not re-run
    assert len(read_history(out / RESULTS_FILE)) == 2


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=40), st.sampled_from([_line("a"), _line("b"), b"\x00" * 8, b"\n"])),
                max_size=8))
def test_3_read_results_survives_any_byte_sequence(tmp_path_factory: pytest.TempPathFactory, parts: list) -> None:
    path = tmp_path_factory.mktemp("bytes") / RESULTS_FILE
    data = b"".join(parts)
    path.write_bytes(data)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResultsFileWarning)
        records = read_results(path)
    assert all(isinstance(r, dict) and isinstance(r["key"], str) for r in records)


# ---------------------------------------------------------------------------------------------- 4. setup errors
def test_4_a_corrupt_checkpoint_config_fails_before_any_episode(tmp_path: Path, capsys) -> None:
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text("{ this is not json")
    err = _refused(capsys, tmp_path, "--policy", str(ckpt), "--methods", "cl", "--tasks", "0", "--episodes", "1",
                   "--P", "0")
    assert f"--policy {str(ckpt)!r}: cannot load the policy" in err
    assert not (tmp_path / "run" / RESULTS_FILE).exists()


def test_4_a_plugin_that_cannot_be_built_fails_before_any_episode(tmp_path: Path, capsys) -> None:
    config = _config(tmp_path, "policy: {options: {action: [0, 0, 0, 0, 0, 0]}}\n")
    err = _refused(capsys, tmp_path, "--policy", "py:eval_libero.constant_policy:make_policy", "--methods", "cl",
                   "--tasks", "0", "--episodes", "1", "--P", "0", config=config)
    assert "cannot load the policy: ValueError: action must have 7 values, got 6" in err


@pytest.mark.parametrize(
    ("yaml_text", "message"),
    [
        ("env: {max_steps: -5}\n", "env.max_steps must be an int >= 1 or null, got -5"),
        ("env: {max_steps: abc}\n", "env.max_steps must be an int >= 1 or null, got 'abc'"),
        ("env: {num_wait_steps: 1.5}\n", "env.num_wait_steps must be an int >= 0, got 1.5"),
        ("moving_target: {start: later}\n", "moving_target.start must be one of 'first_step', 'grasp', got 'later'"),
        ("moving_target: {bounds: {x_min: 1.0}}\n", "moving_target.bounds must have x_min < x_max"),
        ("run: {max_attempts: 0}\n", "run.max_attempts must be an int >= 1, got 0"),
        ("methods: {ol: {h: 100}}\n", "methods.ol: h=100 must lie in [1, H=16]"),
        ("methods: {bid: {h: 17}}\n", "methods.bid: h=17 must lie in [1, H=16]"),
        ("methods: {ol: {h: 0}}\n", "methods.ol: h (actions executed per chunk) must be an int >= 1, got 0"),
    ],
)
def test_4_5_bad_config_values_name_the_file_key_and_value(tmp_path: Path, capsys, yaml_text: str,
                                                           message: str) -> None:
    config = _config(tmp_path, yaml_text, "bad.yaml")
    err = _refused(capsys, tmp_path, "--policy", "scripted", "--methods", "cl", "ol", "bid", "--tasks", "0",
                   "--episodes", "1", "--P", "0", config=config)
    assert "bad.yaml" in err and message in err, err
    assert not (tmp_path / "run").exists()


def test_4_episode_errors_are_retried_on_resume_with_their_history_and_bounded(tmp_path: Path, capsys) -> None:
    fixed = tmp_path / "fixed"
    config = _config(tmp_path, f"env: {{max_steps: 3}}\npolicy: {{options: {{unless: '{fixed}'}}}}\n")
    argv = ["--policy", f"{PLUGINS}:crashing", "--methods", "cl", "--tasks", "0", "--episodes", "1", "--P", "0"]
    assert _run(tmp_path, *argv, config=config) == 1  # every episode of cl errored
    err = capsys.readouterr().err
    assert "cl: 1 of 1 episode(s) ended with an error; first: RuntimeError: the policy crashed" in err
    fixed.touch()  # the cause is fixed: the resume runs the episode again
    assert _run(tmp_path, *argv, config=config) == 0
    first, second = _lines(tmp_path / "run")
    assert first["error"] == "RuntimeError: the policy crashed" and first["attempt"] == 1
    assert second["error"] is None and second["attempt"] == 2 and second["previous_errors"] == [first["error"]]
    assert [r["attempt"] for r in read_results(tmp_path / "run" / RESULTS_FILE)] == [2]
    assert "(n=1)" in (tmp_path / "run" / "summary.md").read_text()

    out = tmp_path / "always"  # an error that stays is retried at most run.max_attempts = 2 times in all
    config = _config(tmp_path, "env: {max_steps: 3}\nrun: {max_attempts: 2}\n", "always.yaml")
    argv[1] = f"{PLUGINS}:crashing"
    for _ in range(3):
        assert _run(tmp_path, *argv, out=out, config=config) == 1
    assert [r["attempt"] for r in _lines(out)] == [1, 2]


# ---------------------------------------------------------------------------------------------- 5. messages
def test_5_malformed_yaml_is_named_with_its_position(tmp_path: Path, capsys) -> None:
    config = _config(tmp_path, "env: {max_steps: 3\nrun: [\n", "broken.yaml")
    err = _refused(capsys, tmp_path, "--policy", "scripted", config=config)
    assert "broken.yaml" in err and "not valid YAML" in err and "line" in err
    assert "Traceback" not in err


def test_5_out_pointing_at_a_file_is_named(tmp_path: Path, capsys) -> None:
    target = tmp_path / "a_file"
    target.write_text("x")
    err = _refused(capsys, tmp_path, "--policy", "scripted", "--methods", "cl", out=target)
    assert f"--out {str(target)!r}: exists and is not a folder" in err


def test_5_a_negative_seed_names_the_flag(tmp_path: Path, capsys) -> None:
    err = _refused(capsys, tmp_path, "--policy", "scripted", "--methods", "cl", "--seeds", "-1")
    assert "--seeds: base seeds must be integers >= 0, got -1" in err


# ---------------------------------------------------------------------------------------------- loads, once per worker
def test_the_policy_is_loaded_once_for_a_run_over_several_tasks(tmp_path: Path) -> None:
    log = tmp_path / "loads.log"
    config = _config(tmp_path, f"env: {{max_steps: 2}}\npolicy: {{options: {{log: '{log}'}}}}\n")
    argv = ["--policy", f"{PLUGINS}:counting", "--methods", "cl", "ol", "--tasks", "0", "1", "2", "--episodes", "1",
            "--P", "0"]
    assert _run(tmp_path, *argv, config=config) == 0
    assert len(_lines(tmp_path / "run")) == 6
    assert log.read_text().split() == [str(os.getpid())]  # one load, reused for the checks and all three tasks


def test_an_episode_loop_loads_a_checkpoint_policy_once_over_tasks(monkeypatch: pytest.MonkeyPatch) -> None:
    from eval_libero.run.loop import EpisodeLoop

    calls = []
    source = ScriptedSource()
    real = ScriptedSource.load_shared
    monkeypatch.setattr(ScriptedSource, "load_shared", lambda self: calls.append(1) or real(self))
    loop = EpisodeLoop(source, EnvSettings(max_steps=2))
    try:
        for task in (0, 1, 0):
            (episode,) = plan_episodes([method_spec("cl")], [0.0], [task], episodes=1, seeds=[7])
            assert loop.run_one(episode)["error"] is None
    finally:
        loop.close()
    assert calls == [1] and loop.loads == 1


# ---------------------------------------------------------------------------------------------- SIGKILL x 20
def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
            "PYTHONPATH": os.pathsep.join([str(REPO), str(TESTS)])}


@pytest.mark.slow
def test_twenty_sigkills_then_resume_give_one_record_per_episode_and_the_unbroken_successes(tmp_path: Path) -> None:
    config = _config(tmp_path, "env: {max_steps: 130}\n")
    plan = ["--policy", "scripted", "--methods", "cl", "--P", "0", "2", "--tasks", "0", "--episodes", "2"]  # 4 eps

    def argv(out: Path) -> list[str]:
        return [sys.executable, "-m", "eval_libero.cli", *plan, "--out", str(out), "--config", config, "--no-progress"]

    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": REPO, "env": _env()}
    unbroken = tmp_path / "unbroken"
    subprocess.run(argv(unbroken), check=True, timeout=600, **quiet)

    killed = tmp_path / "killed"
    rng = random.Random(16)
    for _ in range(20):
        proc = subprocess.Popen(argv(killed), **quiet)
        time.sleep(rng.uniform(1.5, 9.0))
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    subprocess.run(argv(killed), check=True, timeout=600, **quiet)

    lines = (killed / RESULTS_FILE).read_bytes().splitlines()
    keys = Counter(json.loads(line)["key"] for line in lines)
    assert len(keys) == 4 and set(keys.values()) == {1}  # one record per planned episode, every line whole
    outcome = {r["key"]: (r["success"], r["steps"], r["error"]) for r in read_results(unbroken / RESULTS_FILE)}
    assert {r["key"]: (r["success"], r["steps"], r["error"]) for r in read_results(killed / RESULTS_FILE)} == outcome
    assert any(success for success, _, _ in outcome.values())  # successes to compare, not only failures
    assert json.loads((killed / SETUP_FILE).read_text()) == run_setup(ScriptedSource(), EnvSettings(max_steps=130))


def test_first_init_shifts_the_init_states_and_is_checked(tmp_path: Path, capsys) -> None:
    plan = plan_episodes([method_spec("cl")], [0.0], [0], episodes=2, seeds=[7], first_init=10)
    assert [e.init for e in plan] == [10, 11]
    with pytest.raises(ValueError, match="exceed LIBERO's 50"):
        plan_episodes([method_spec("cl")], [0.0], [0], episodes=2, seeds=[7], first_init=49)
    err = _refused(capsys, tmp_path, "--policy", "scripted", "--methods", "cl", "--episodes", "5", "--first-init", "48")
    assert "--first-init 48 with --episodes 5" in err


@pytest.mark.slow
def test_4_sg_with_the_noised_and_timestep_negatives_runs(tmp_path: Path) -> None:
    from eval_plugins import save_tiny_lowdim_checkpoint

    ckpt = save_tiny_lowdim_checkpoint(tmp_path / "ckpt")
    for negative in ("noised", "timestep"):
        text = f"env: {{max_steps: 3}}\nmethods: {{sg: {{negative: {negative}}}}}\n"
        config = _config(tmp_path, text, f"{negative}.yaml")
        out = tmp_path / negative
        argv = ["--policy", str(ckpt), "--methods", "sg", "--tasks", "0", "--episodes", "1", "--P", "0"]
        assert _run(tmp_path, *argv, out=out, config=config) == 0
        (record,) = read_results(out / RESULTS_FILE)
        assert record["error"] is None and record["params"]["negative"] == negative


def test_a_fresh_folder_resumes_from_the_committed_trimmed_records_and_runs_only_the_rest(
    tmp_path: Path, capsys
) -> None:
    """``--resume-from``: a fresh clone has the study's committed records but no run folder; the episodes those
    records hold are seeded, not run again (a trimmed record has no ``wall_s``), records of another setup are
    ignored, and the rest runs."""
    from eval_libero.reporting.merge import export_records

    argv = ["--policy", "scripted", "--methods", "cl", "--tasks", "0", "--P", "0", "--seeds", "1"]
    assert _run(tmp_path, *argv, "--episodes", "2") == 0
    committed = tmp_path / "study"
    committed.mkdir()
    assert export_records([tmp_path / "run"], committed) == 2
    copy = committed / RESULTS_FILE
    stranger = {**json.loads(copy.read_text().splitlines()[0]), "setup": "another", "success": True}
    copy.write_text(copy.read_text() + json.dumps(stranger) + "\n")

    fresh = tmp_path / "fresh"
    assert _run(tmp_path, *argv, "--episodes", "3", "--resume-from", str(copy), out=fresh) == 0
    assert "seeded" in capsys.readouterr().out
    records = read_results(fresh / RESULTS_FILE)
    assert len(records) == 3 and len({r["setup"] for r in records}) == 1
    assert ["wall_s" in r for r in records] == [False, False, True]  # two seeded, one run
    trimmed = {r["key"]: r for r in read_history(copy) if r["setup"] != "another"}
    assert [r for r in records[:2]] == [trimmed[r["key"]] for r in records[:2]]
    assert _run(tmp_path, *argv, "--episodes", "3", "--resume-from", str(copy), out=fresh) == 0
    assert len(read_history(fresh / RESULTS_FILE)) == 3  # seeding twice adds nothing

    # several files: each adds the planned episodes the folder still lacks, the first file winning a shared key
    first, second = tmp_path / "first.jsonl", tmp_path / "second.jsonl"
    lines = copy.read_text().splitlines()
    first.write_text(lines[0] + "\n")
    flipped = {**json.loads(lines[0]), "success": not json.loads(lines[0])["success"]}
    second.write_text(json.dumps(flipped) + "\n" + lines[1] + "\n")
    both = tmp_path / "both"
    assert _run(tmp_path, *argv, "--episodes", "2", "--resume-from", str(first), str(second), out=both) == 0
    assert read_results(both / RESULTS_FILE) == [trimmed[r["key"]] for r in records[:2]]

    err = _refused(capsys, tmp_path, *argv, "--episodes", "1", "--resume-from", str(tmp_path / "nope.jsonl"),
                   out=tmp_path / "untouched")
    assert "--resume-from: no records file" in err and str(tmp_path / "nope.jsonl") in err
    assert not (tmp_path / "untouched" / SETUP_FILE).exists()


def test_2_the_same_checkpoint_in_another_checkout_is_the_same_setup(tmp_path: Path) -> None:
    import shutil

    from eval_libero.run.records import check_resume, setup_id

    first, second = tmp_path / "a" / "ckpt", tmp_path / "b" / "ckpt"
    first.mkdir(parents=True)
    (first / "config.json").write_text("{}")
    (first / "model.safetensors").write_bytes(b"weights v1")
    shutil.copytree(first, second)
    setups = [
        {"policy": LeRobotSource(str(c), device="cpu").identity(), "env": {"max_steps": 220}, "weak_checkpoints": {}}
        for c in (first, second)
    ]
    assert setups[0]["policy"]["path"] != setups[1]["policy"]["path"]
    assert setup_id(setups[0]) == setup_id(setups[1]), "a checkpoint's location is not its identity"
    out = tmp_path / "run"
    out.mkdir()
    check_resume(out, setups[0])
    check_resume(out, setups[1])  # resuming from another checkout is allowed
    (second / "model.safetensors").write_bytes(b"weights v2")
    changed = {**setups[1], "policy": LeRobotSource(str(second), device="cpu").identity()}
    assert setup_id(changed) != setup_id(setups[0])
