"""Hardening against hostile or careless input: physical bounds refused before any work, clean SIGINT / SIGTERM,
every real scalar type as a guidance weight, conflicting guidance on one model refused, local files that could run
code or be overwritten, one reader of results files."""

from __future__ import annotations

import fractions
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from eval_libero import cli
from eval_libero.run.lock import OutputLock
from eval_libero.run.records import RESULTS_FILE, read_results, record_episodes

REPO = Path(__file__).resolve().parents[1]
_ARGS = ["--policy", "scripted", "--methods", "cl", "--tasks", "0", "--episodes", "1", "--no-progress"]


def _refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as exited:
        cli.main(list(argv))
    assert exited.value.code == 2
    return capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- 4. physical bounds
def test_an_impossible_plate_speed_is_refused_before_any_work_naming_the_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    err = _refused(capsys, *_ARGS, "--P", "0", "1e9", "--out", str(out))
    assert "--P: plate speed 1e+09 cm/s exceeds 600 cm/s, the most the plate bounds (moving_target.bounds) hold " \
           "in one 50 ms control step" in err
    assert not out.exists()


def test_the_plate_speed_bound_follows_the_configured_bounds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    small = tmp_path / "small.yaml"
    small.write_text("moving_target: {bounds: {x_min: 0.0, x_max: 0.01, y_min: 0.0, y_max: 0.5}}\n")
    err = _refused(capsys, *_ARGS, "--P", "30", "--config", str(small), "--out", str(tmp_path / "a"))
    assert "plate speed 30 cm/s exceeds 20 cm/s" in err  # 1 cm per 50 ms step
    levels = tmp_path / "levels.yaml"
    levels.write_text("moving_target: {levels: [0, 700]}\n")
    err = _refused(capsys, *_ARGS, "--config", str(levels), "--out", str(tmp_path / "b"))
    assert "levels.yaml: moving_target.levels must be plate speeds <= 600 cm/s" in err and "got 700" in err


def test_the_fastest_speed_the_scene_holds_is_accepted(tmp_path: Path) -> None:
    plan = cli.prepare_run(cli.build_parser().parse_args([*_ARGS, "--P", "600", "--out", str(tmp_path / "r")]))
    plan.lock.release()
    assert plan.levels == [600.0]


def test_a_moving_target_faster_than_its_bounds_is_refused() -> None:
    from eval_libero.sim.moving_target import Bounds, MovingTarget, max_plate_speed

    assert max_plate_speed(Bounds()) == pytest.approx(600.0)
    MovingTarget(600.0, 0.0)
    with pytest.raises(ValueError, match="must be <= 600 cm/s"):
        MovingTarget(1e9, 0.0)


def test_a_latency_longer_than_an_episode_is_refused_naming_the_flag_and_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    short = tmp_path / "short.yaml"
    short.write_text("env: {max_steps: 3}\n")  # 150 ms episodes; the scripted expert's H = 16 allows k < 16
    err = _refused(capsys, *_ARGS, "--P", "0", "--config", str(short), "--latency-ms", "200",
                   "--out", str(tmp_path / "a"))
    assert "--latency-ms: a latency of 200 ms must be shorter than an episode (3 control steps × 50 ms = 150 ms" in err
    per_method = tmp_path / "method.yaml"
    per_method.write_text("env: {max_steps: 3, realtime: {enabled: true, method_latency_ms: {cl: 500}}}\n")
    err = _refused(capsys, *_ARGS, "--P", "0", "--config", str(per_method), "--out", str(tmp_path / "b"))
    assert "method.yaml: env.realtime.method_latency_ms.cl: a latency of 500 ms must be shorter" in err


# ---------------------------------------------------------------------------------------------- 5. signals
def _fake_backend(signum: int, after: int):  # noqa: ANN202 - sgac-eval's run_episodes, signalling itself
    def run_episodes(episodes, source, out, *, setup, max_attempts, **_: object):  # noqa: ANN001, ANN202
        def run_todo(todo):  # noqa: ANN001, ANN202
            for i, e in enumerate(todo):
                if i == after:
                    os.kill(os.getpid(), signum)
                    time.sleep(30)  # the handler interrupts this
                    raise AssertionError("the signal did not stop the run")
                yield {"key": e.key, "method": e.method.name, "params": dict(e.method.params), "P": e.P,
                       "task": e.task, "init": e.init, "seed": e.seed, "success": i % 2 == 0, "steps": 5,
                       "model_calls": 5, "replans": 5, "error": None}

        return record_episodes(episodes, out, run_todo, setup=setup, max_attempts=max_attempts, progress=False)

    return run_episodes


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_mid_run_writes_the_summary_keeps_the_exit_code_and_prints_no_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], signum: int, code: int
) -> None:
    out = tmp_path / "run"
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    monkeypatch.setattr(cli, "run_episodes", _fake_backend(signum, after=2))
    argv = ["--policy", "scripted", "--methods", "cl", "--tasks", "0", "--episodes", "4", "--P", "0",
            "--no-progress", "--out", str(out)]
    assert cli.main(argv) == code
    err = capsys.readouterr().err
    name = signal.Signals(signum).name
    assert f"sgac-eval: stopped by {name}; 2 of 4 planned episodes are recorded" in err and "Traceback" not in err
    assert len(read_results(out / RESULTS_FILE)) == 2
    assert "(n=2)" in (out / "summary.md").read_text()  # the summary of what ran
    OutputLock(out).acquire().release()  # the lock was released
    assert {s: signal.getsignal(s) for s in before} == before  # the handlers are restored


@pytest.mark.slow
@pytest.mark.parametrize(("signum", "code", "group"), [(signal.SIGTERM, 143, False), (signal.SIGINT, 130, True)],
                         ids=["kill-pid", "ctrl-c"])
def test_a_signal_stops_the_worker_processes_of_a_real_run(tmp_path: Path, signum: int, code: int, group: bool) -> None:
    """``kill PID`` reaches the driver only; Ctrl-C reaches the whole process group (the workers too)."""
    out = tmp_path / "run"
    config = tmp_path / "c.yaml"
    config.write_text("env: {max_steps: 40}\n")
    argv = [sys.executable, "-m", "eval_libero.cli", "--policy", "py:eval_libero.constant_policy:make_policy",
            "--methods", "cl", "--tasks", "0", "--P", "0", "1", "--episodes", "4", "--workers", "2",
            "--no-progress", "--config", str(config), "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    results = out / RESULTS_FILE
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and (not results.exists() or not read_results(results)):
        time.sleep(0.05)
    children = _children(proc.pid)
    assert children, "the run has worker processes"
    if group:
        os.killpg(proc.pid, signum)
    else:
        proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err and f"stopped by {signal.Signals(signum).name}" in err
    assert (out / "summary.md").is_file()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(pid) for pid in children):
        time.sleep(0.1)
    assert not [pid for pid in children if _alive(pid)], "worker processes outlived the run"


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


# ---------------------------------------------------------------------------------------------- 5. real scalars
@pytest.mark.parametrize(
    "w",
    [1, 1.5, np.float64(1.5), np.float32(1.5), np.int64(2), np.float16(0.5), np.array(0.5), torch.tensor(0.5),
     torch.tensor(2, dtype=torch.int64), fractions.Fraction(1, 2)],
    ids=repr,
)
def test_every_real_scalar_type_is_a_guidance_weight(w: object) -> None:
    from sgac_vla.guidance import check_weight, is_weight

    value = check_weight(w)
    assert type(value) is float and value == float(w) and is_weight(w)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("w", "message"),
    [
        ("1", "w must be a real number (int, float, a numpy scalar or a 0-d tensor), got str '1'"),
        (True, "got bool True"),
        (np.bool_(True), "got bool"),
        (torch.tensor([1.0]), "got Tensor"),
        (1 + 2j, "got complex"),
        (np.float32(-1), "w must be a finite number >= 0, got -1.0"),
        (torch.tensor(float("nan")), "w must be a finite number >= 0, got nan"),
    ],
)
def test_a_weight_that_is_no_real_number_or_is_negative_is_refused_for_what_it_is(w: object, message: str) -> None:
    from sgac_vla.guidance import check_weight

    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("+", r"\+")):
        check_weight(w)


def test_a_handle_takes_a_numpy_or_tensor_weight() -> None:
    from sgac_vla import apply_self_guidance
    from sgac_vla.hooks.reference_vla import ReferenceVLA, ReferenceVLAConfig

    model = ReferenceVLA(ReferenceVLAConfig(hidden_size=16, num_layers=2, num_heads=2, num_kv_heads=1))
    with apply_self_guidance(model, w=np.float32(0.5), layers=[-1], method="activation") as handle:
        assert handle.w == 0.5 and type(handle.w) is float
        handle.w = torch.tensor(2.0)
        assert handle.w == 2.0



# ---------------------------------------------------------------------------------------------- 5. conflicting guidance
def test_velocity_guidance_and_steering_of_the_inner_language_model_are_refused_together() -> None:
    from sgac_vla import apply_self_guidance
    from sgac_vla.testing.lerobot_policies import make_tiny_pi0

    policy = make_tiny_pi0()
    language_model = policy.model.paligemma_with_expert.paligemma.model.language_model
    velocity = apply_self_guidance(policy, w=1.0)
    with pytest.raises(ValueError, match=r"cannot guide PiGemmaModel: PiGemmaModel is part of PI0Policy \(its "
                                         r"'model\.paligemma_with_expert\.paligemma\.model\.language_model'\), "
                                         r"which VelocityGuidanceHandle"):
        apply_self_guidance(language_model, w=1.0, layers=[-1], method="activation")
    assert not any(m._forward_hooks for m in language_model.modules())  # the refused steering left no hook
    velocity.remove()
    steering = apply_self_guidance(language_model, w=1.0, layers=[-1], method="activation")
    with pytest.raises(ValueError, match=r"cannot guide PI0Policy: its submodule "
                                         r"'model\.paligemma_with_expert\.paligemma\.model\.language_model' "
                                         r"\(PiGemmaModel\) is already guided by ActivationSteeringHandle"):
        apply_self_guidance(policy, w=1.0)
    steering.remove()
    apply_self_guidance(policy, w=1.0).remove()  # one at a time is fine


# ---------------------------------------------------------------------------------- a training state runs no code
class _RunsCode:
    """A pickled object whose unpickling would run a shell command."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


def test_resuming_from_a_training_state_that_holds_code_refuses_it_and_runs_nothing(tmp_path: Path) -> None:
    import pickle

    from eval_libero.training.loop import STATE_FILE, run_training

    marker = tmp_path / "ran"
    torch.save({"policy": _RunsCode(marker)}, tmp_path / STATE_FILE)
    with pytest.raises(pickle.UnpicklingError):
        run_training(
            policy=None, pre=None, post=None, optimizer=None, scheduler=None, sampler=None, make_batch=None,
            settings=None, out=tmp_path, log={}, average=None, resume=True, map_location="cpu",
        )
    assert not marker.exists()


# ------------------------------------------------------------------------- --out never writes through a symlink
@pytest.mark.parametrize("name", ["sgac-eval.lock", RESULTS_FILE])
def test_a_symlinked_lock_or_results_file_in_out_is_refused_and_its_target_is_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\nno newline at the end")
    out = tmp_path / "run"
    out.mkdir()
    (out / name).symlink_to(victim)
    err = _refused(capsys, *_ARGS, "--out", str(out))
    assert f"{name} is a symbolic link" in err and "--out" in err
    assert victim.read_text() == "keep me\nno newline at the end"


# ----------------------------------------------------------- a study is data: it runs no code, stays in its folder
def _study(results: Path, name: str, **spec: object) -> Path:
    folder = results / name
    folder.mkdir(parents=True)
    (folder / "study.json").write_text(json.dumps(spec))
    return folder


def test_report_run_refuses_a_study_that_loads_a_py_policy_or_reaches_outside_its_results(tmp_path: Path) -> None:
    from eval_libero.reporting.report import main
    from eval_libero.reporting.runner import check_study_is_safe

    results = tmp_path / "results"
    marker = tmp_path / "ran"
    _study(results, "code", commands=[["--policy", f"py:os:system('touch {marker}')", "--methods", "ol"]])
    _study(results, "code_eq", commands=[["--policy=py:evil:make"]])
    _study(results, "outside", reference_study="../../elsewhere", commands=[])
    _study(tmp_path, "stray", commands=[])
    for name, message in (
        ("code", "imports and runs that module; refused (pass --allow-code"),
        ("code_eq", "py:evil:make"),
        ("outside", "reference_study '../../elsewhere' lies outside"),
        ("../stray", "resolves outside"),
    ):
        with pytest.raises(SystemExit) as exited:
            main(["--results", str(results), "run", name])
        assert exited.value.code == 2, name
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
            check_study_is_safe(name, results)
    assert not marker.exists()
    check_study_is_safe("code", results, allow_code=True)  # the explicit flag allows it
    check_study_is_safe("outside", results, allow_outside=True)


def test_the_run_folder_and_study_readers_read_every_file_alike(tmp_path: Path) -> None:
    """One parser for results files: a byte-order mark, NUL padding and CRLF read the same in a run folder and a
    study; a line that is no record is skipped by the first (with a warning) and refused by the second, naming it."""
    import warnings

    from eval_libero.reporting.merge import read_records
    from eval_libero.run.schema import RecordError

    base = {"method": "cl", "params": {}, "P": 0.0, "task": 0, "init": 0, "seed": 1, "success": True, "steps": 3,
            "model_calls": 3, "replans": 3}
    first, second = json.dumps({**base, "key": "a"}).encode(), json.dumps({**base, "key": "b"}).encode()
    path = tmp_path / RESULTS_FILE
    path.write_bytes(b"\xef\xbb\xbf" + first + b"\r\n\x00" + second + b"\n")
    assert [r["key"] for r in read_results(path)] == [r["key"] for r in read_records(path)] == ["a", "b"]
    path.write_bytes(first + b"\n" + b'{"key": "c", "success": "false"}\n' + second + b"\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert [r["key"] for r in read_results(path)] == ["a", "b"]
    assert any(f"{path}:2:" in str(w.message) for w in caught)
    with pytest.raises(RecordError, match=rf"{path}:2: malformed record: a record without"):
        read_records(path)
