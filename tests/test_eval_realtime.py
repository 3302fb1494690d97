"""``sgac-eval --realtime``: the simulator keeps stepping while the policy computes (eval_libero.run.realtime)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from eval_libero.cli import main
from eval_libero.methods import method_spec
from eval_libero.policies import ScriptedSource
from eval_libero.run.loop import EpisodeLoop, run_loop
from eval_libero.run.planning import EnvSettings, plan_episodes
from eval_libero.run.realtime import RealtimeSettings, check_realtime, idle_rule
from eval_libero.run.records import RESULTS_FILE, read_results
from eval_libero.sim.moving_target import CONTROL_PERIOD_S

STEPS = 24
_OUTCOME = ("key", "success", "steps", "model_calls", "replans", "error", "trace")
_METHODS = ("ol", "cl", "ema", "ac", "bid")


def _episodes(methods, realtime=None, P=2.0):  # noqa: N803 - P is the paper's name
    specs = [method_spec(m) for m in methods]
    return plan_episodes(specs, [P], [0], episodes=1, seeds=[7], realtime=realtime)


def _run(settings: EnvSettings, episodes) -> tuple[list[dict], EpisodeLoop]:
    loop = EpisodeLoop(ScriptedSource(), settings)
    return [loop.run_one(e) for e in episodes], loop


def test_zero_latency_gives_todays_records() -> None:
    paused, _ = _run(EnvSettings(max_steps=STEPS), _episodes(_METHODS))
    rt = RealtimeSettings(latency_ms=0.0)
    live, _ = _run(EnvSettings(max_steps=STEPS, realtime=rt), _episodes(_METHODS, rt))
    for a, b in zip(paused, live, strict=True):
        assert a["error"] is None and b["error"] is None, (a.get("traceback"), b.get("traceback"))
        same = {k: a.get(k) for k in _OUTCOME if k != "key"}
        assert same == {k: b.get(k) for k in _OUTCOME if k != "key"}, a["method"]
        assert b["realtime"]["latency_ms"] == 0.0 and b["call_latency_ms"] == [0.0] * b["model_calls"]
        assert json.loads(b["key"])[:5] == json.loads(a["key"])  # the key adds the realtime tag
        assert json.loads(b["key"])[5] == {"realtime": {"model": "fixed", "latency_ms": 0.0, "idle": "still"}}


def test_100_ms_advances_two_control_steps_per_call_and_the_plate_keeps_time() -> None:
    rt = RealtimeSettings(latency_ms=100.0)
    (record,), loop = _run(EnvSettings(max_steps=STEPS, realtime=rt), _episodes(["cl"], rt, P=2.0))
    assert record["error"] is None, record.get("traceback")
    assert record["steps"] == STEPS
    # CL starts a call at every arrival: calls at steps 0, 2, 4, ...: 2 control steps of simulation per call
    assert record["model_calls"] == STEPS // 2 and record["realtime"]["calls"] == STEPS // 2
    assert record["call_latency_ms"] == [100.0] * (STEPS // 2) and record["realtime"]["delay_steps"] == 2
    assert record["realtime"]["idle_steps"] == 2 + (STEPS - 2) // 2  # before the first chunk, then every 2nd step
    env = loop.environment()
    assert env is not None and env.target is not None and env.steps == STEPS
    # the plate moved P cm/s for the whole simulated time: STEPS control steps of 50 ms, inference included
    elapsed_s = STEPS * CONTROL_PERIOD_S
    moved = float(np.linalg.norm(env.target.displacement))
    assert moved == pytest.approx(2.0 / 100 * elapsed_s, abs=1e-9)


def test_the_still_idle_keeps_the_gripper_and_stops_motion() -> None:
    still, repeat = idle_rule("still"), idle_rule("repeat")
    last = torch.tensor([0.3, -0.2, 0.1, 0.0, 0.05, 0.0, 1.0])
    assert still(last).tolist() == [0, 0, 0, 0, 0, 0, 1.0]
    assert torch.equal(repeat(last), last)
    assert still(None).tolist() == repeat(None).tolist() == [0, 0, 0, 0, 0, 0, -1.0]  # LIBERO's no-op


def test_settings_are_checked_and_a_fully_stale_chunk_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown method 'xx'"):
        RealtimeSettings(method_latency_ms={"xx": 5})
    with pytest.raises(ValueError, match="method_latency_ms.bid must be a number of ms >= 0"):
        RealtimeSettings(method_latency_ms={"bid": -1})
    with pytest.raises(ValueError, match="idle must be 'still' or 'repeat'"):
        RealtimeSettings(idle="hold")  # type: ignore[arg-type]
    settings = RealtimeSettings(latency_ms=100, method_latency_ms={"bid": 800})
    assert settings.latency_ms_for("bid") == 800 and settings.latency_ms_for("cl") == 100
    check_realtime(settings, ["cl"], horizon=16)
    with pytest.raises(ValueError, match=r"method_latency_ms.bid = 800 ms spans k = 16 .* H = 16"):
        check_realtime(settings, ["cl", "bid"], horizon=16)


def _cli(tmp_path: Path, *flags: str, out: str = "run") -> int:
    config = tmp_path / "short.yaml"
    config.write_text("env: {max_steps: 12}\n", encoding="utf-8")
    argv = ["--policy", "scripted", "--methods", "cl", "ol", "--P", "1", "--tasks", "0", "--episodes", "1"]
    return main([*argv, *flags, "--config", str(config), "--out", str(tmp_path / out), "--no-progress"])


def test_cli_realtime_records_the_latency_and_resume_checks_it(tmp_path: Path, capsys) -> None:
    assert _cli(tmp_path, "--realtime", "--latency-ms", "100") == 0
    records = {r["method"]: r for r in read_results(tmp_path / "run" / RESULTS_FILE)}
    assert records["cl"]["realtime"]["latency_ms"] == 100.0 and records["cl"]["model_calls"] == 6
    assert records["ol"]["model_calls"] == 2  # 8 actions from step 2, then a call at 10 that arrives after the end
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        _cli(tmp_path, "--realtime", "--latency-ms", "300")
    assert exit_info.value.code == 2
    assert "env.realtime.latency_ms: 100.0 -> 300.0" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--realtime", "--latency-ms", "-5"], "--latency-ms: latency ms must be a finite number >= 0, got -5.0"),
        (["--realtime", "--latency-ms", "800"], "env.realtime.latency_ms = 800 ms spans k = 16"),
        (["--latency-model", "gpu"], "invalid choice: 'gpu'"),
    ],
)
def test_cli_refuses_bad_realtime_settings_before_any_episode(tmp_path: Path, capsys, flags, message) -> None:
    with pytest.raises(SystemExit) as exit_info:
        _cli(tmp_path, *flags)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / RESULTS_FILE).exists()


def test_config_realtime_keys_are_checked_naming_the_file(tmp_path: Path, capsys) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text("env: {realtime: {model: gpu}}\n", encoding="utf-8")
    with pytest.raises(SystemExit):
        main(["--policy", "scripted", "--config", str(config), "--out", str(tmp_path / "o"), "--no-progress"])
    assert "env.realtime.model must be one of 'fixed', 'measured', got 'gpu'" in capsys.readouterr().err


def test_rtc_needs_a_pi0_family_checkpoint(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--policy", "scripted", "--methods", "rtc", "--P", "1", "--tasks", "0", "--episodes", "1",
              "--out", str(tmp_path / "o"), "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "method 'rtc' (real-time chunking) needs a LeRobot pi0 / pi05 / smolvla checkpoint" in err


@pytest.mark.slow
def test_rtc_runs_a_lerobot_pi0_checkpoint_in_real_time(tmp_path: Path) -> None:
    from vla_checkpoints import build_libero_checkpoint, loading, offline_hub_cache, write_hub_cache

    cache = write_hub_cache(tmp_path / "hub")
    checkpoint = build_libero_checkpoint("pi0", tmp_path / "pi0", cache)  # chunk 10, n_action_steps 5
    config = tmp_path / "rt.yaml"
    config.write_text("env: {max_steps: 12, num_wait_steps: 1, image_size: 32}\n", encoding="utf-8")
    argv = ["--policy", str(checkpoint), "--methods", "rtc", "ol", "--P", "2", "--tasks", "0", "--episodes", "1",
            "--realtime", "--latency-ms", "100", "--config", str(config), "--out", str(tmp_path / "run"),
            "--no-progress"]
    with offline_hub_cache(cache), loading("pi0"):
        assert main(argv) == 0
    records = {r["method"]: r for r in read_results(tmp_path / "run" / RESULTS_FILE)}
    for record in records.values():
        assert record["error"] is None, record.get("traceback")
        assert record["steps"] == 12 and record["realtime"]["delay_steps"] == 2
    assert records["rtc"]["params"]["h"] == 5 and records["rtc"]["params"]["execution_horizon"] == 10
    # OL idles while each call is in flight (steps 0-1 and 7-8); RTC runs its chunk meanwhile (only 0-1 idle)
    assert records["ol"]["realtime"]["idle_steps"] == 4
    assert records["rtc"]["realtime"]["idle_steps"] == 2
    assert records["rtc"]["model_calls"] == records["ol"]["model_calls"] == 2  # at 0 and 7 (RTC: leftover 7-9)
    # the policy's RTC call inpaints: the new chunk's first k actions follow the leftover it was given (env units)
    from eval_libero.policies import LeRobotSource
    from eval_libero.sim.env import LiberoSpatialEnv

    with offline_hub_cache(cache), loading("pi0"):
        source = LeRobotSource(str(checkpoint))
        shared = source.load_shared()
        with LiberoSpatialEnv(0, "camera", 32, 12, 1, convention=source.convention) as env:
            policy = source.bind_shared(env, shared)
            obs = env.reset(0)
            policy.observe(obs)
            torch.manual_seed(0)
            left = policy(obs)[:, 3:]
            options = method_spec("rtc").rtc_options()
            torch.manual_seed(1)
            free = policy(obs)
            torch.manual_seed(1)
            inpainted = policy.chunk_rtc(obs, 2, left, options)
    assert shared[0].config.rtc_config is None  # RTC was on for that call only
    gap_free = float((free[0, :2] - left[0, :2]).abs().max())
    gap_rtc = float((inpainted[0, :2] - left[0, :2]).abs().max())
    assert gap_rtc < 0.2 * gap_free, (gap_rtc, gap_free)


def test_batched_rows_in_real_time_give_the_unbatched_records() -> None:
    rt = RealtimeSettings(latency_ms=100.0)
    settings = EnvSettings(max_steps=STEPS, realtime=rt)
    episodes = _episodes(["ol", "cl", "ac"], rt)
    alone, _ = _run(settings, episodes)
    batched = {r["key"]: r for r in run_loop(episodes, ScriptedSource(), settings, 3)}
    for record in alone:
        other = batched[record["key"]]
        assert other["error"] is None, other.get("traceback")
        for field in (*_OUTCOME, "realtime", "call_latency_ms"):
            assert other.get(field) == record.get(field), (record["method"], field)


@pytest.mark.slow
@pytest.mark.serial
def test_the_ray_backend_runs_real_time_episodes_like_the_local_one(tmp_path: Path) -> None:
    from eval_libero.run.ray_backend import RayOptions, ray_session, run_episodes_ray
    from eval_libero.run.runner import run_episodes

    rt = RealtimeSettings(latency_ms=100.0)
    settings = EnvSettings(max_steps=STEPS, realtime=rt)
    episodes = _episodes(["cl", "ol"], rt)
    local = run_episodes(episodes, ScriptedSource(), tmp_path / "local", settings=settings, progress=False)
    options = RayOptions(num_workers=2, num_cpus_per_worker=1.0)
    with ray_session(options):
        distributed = run_episodes_ray(
            episodes, ScriptedSource(), tmp_path / "ray", settings=settings, options=options, progress=False
        )
    assert [r["key"] for r in distributed] == [r["key"] for r in local]
    for a, b in zip(local, distributed, strict=True):
        assert b["error"] is None, b.get("traceback")
        for field in (*_OUTCOME, "realtime", "call_latency_ms", "setup"):
            assert a.get(field) == b.get(field), field


def test_cli_measured_latency_records_each_calls_wall_time(tmp_path: Path) -> None:
    assert _cli(tmp_path, "--latency-model", "measured") == 0
    records = {r["method"]: r for r in read_results(tmp_path / "run" / RESULTS_FILE)}
    cl = records["cl"]
    assert cl["realtime"]["model"] == "measured" and cl["realtime"]["latency_ms"] is None
    assert cl["realtime"]["delay_steps"] is None and cl["realtime"]["max_delay_steps"] >= 1
    assert len(cl["call_latency_ms"]) == cl["model_calls"] and all(ms > 0 for ms in cl["call_latency_ms"])
    assert json.loads(cl["key"])[5] == {"realtime": {"model": "measured", "latency_ms": None, "idle": "still"}}


@pytest.mark.slow
def test_batched_diffusion_rows_in_real_time(tmp_path: Path) -> None:
    """A LeRobot DiffusionPolicy, 3 rows per batched call: in real time each row asks only when its call is done."""
    from lerobot.policies.factory import make_pre_post_processors

    from eval_libero.run.runner import run_episodes
    from eval_libero.sim.tasks import ACTION_DIM, ENV_STATE_DIM, STATE_DIM
    from sgac_vla.testing.lerobot_policies import make_tiny_diffusion

    policy = make_tiny_diffusion(
        state_dim=STATE_DIM, env_state_dim=ENV_STATE_DIM, action_dim=ACTION_DIM, horizon=16, n_action_steps=8,
        num_inference_steps=3,
    )
    stats = {
        key: {"mean": torch.zeros(dim), "std": torch.ones(dim), "min": -torch.ones(dim), "max": torch.ones(dim)}
        for key, dim in (("observation.state", STATE_DIM), ("observation.environment_state", ENV_STATE_DIM),
                         ("action", ACTION_DIM))
    }
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    folder = tmp_path / "ckpt"
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    from eval_libero.policies import LeRobotSource

    source = LeRobotSource(str(folder))
    rt = RealtimeSettings(latency_ms=100.0)
    settings = EnvSettings(max_steps=12, realtime=rt)
    episodes = _episodes(["cl", "ol", "ac", "sg"], rt)
    records = run_episodes(episodes, source, tmp_path / "out", settings=settings, progress=False, envs_per_worker=3)
    by_method = {r["method"]: r for r in records}
    for record in records:
        assert record["error"] is None, record.get("traceback")
        assert record["steps"] == 12 and record["realtime"]["latency_ms"] == 100.0
    assert by_method["cl"]["model_calls"] == 6  # a call every k = 2 steps
    # the shipped AC asks 2 executed steps after a chunk arrives (period 2), and the call takes k = 2: every 4th
    assert by_method["ac"]["model_calls"] == 3
    assert by_method["ol"]["model_calls"] == 2 and by_method["sg"]["model_calls"] == 6


def test_cli_realtime_with_several_envs_per_worker_gives_the_same_records(tmp_path: Path) -> None:
    assert _cli(tmp_path, "--realtime", "--latency-ms", "100", out="one") == 0
    assert _cli(tmp_path, "--realtime", "--latency-ms", "100", "--envs-per-worker", "2", out="two") == 0
    one = {r["key"]: r for r in read_results(tmp_path / "one" / RESULTS_FILE)}
    two = {r["key"]: r for r in read_results(tmp_path / "two" / RESULTS_FILE)}
    assert set(one) == set(two) and len(one) == 2
    for key, record in one.items():
        for field in (*_OUTCOME, "realtime", "call_latency_ms"):
            assert two[key].get(field) == record.get(field), (record["method"], field)


def test_cli_prefetching_open_loop_asks_early_and_never_idles_after_its_first_chunk(tmp_path: Path, capsys) -> None:
    sweep = ["--methods", "ol", "--sweep", "ol.prefetch=false,true", "--realtime", "--latency-ms", "100"]
    assert _cli(tmp_path, *sweep) == 0
    records = read_results(tmp_path / "run" / RESULTS_FILE)
    by = {bool(r["params"].get("prefetch")): r for r in records}
    assert "prefetch" not in by[False]["params"] and by[True]["params"]["prefetch"] is True  # old keys unchanged
    # k = 2, h = 8: plain OL idles 2 steps per chunk (at 0-1 and 10-11); prefetching OL asks at 8, with 2 left
    assert by[False]["realtime"]["idle_steps"] == 4 and by[True]["realtime"]["idle_steps"] == 2
    assert _cli(tmp_path, *sweep, "--envs-per-worker", "2", out="two") == 0  # batched rows: the same records
    two = {r["key"]: r for r in read_results(tmp_path / "two" / RESULTS_FILE)}
    for record in records:
        for field in (*_OUTCOME, "realtime", "call_latency_ms"):
            assert two[record["key"]].get(field) == record.get(field), field
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        _cli(tmp_path, "--methods", "ol", "--sweep", "ol.prefetch=true", out="paused")
    assert exit_info.value.code == 2
    assert "methods.ol.prefetch = true only changes when a real-time call starts; it needs --realtime" in (
        capsys.readouterr().err
    )
    with pytest.raises(SystemExit):
        _cli(tmp_path, "--methods", "ol", "--sweep", "ol.prefetch=1", "--realtime", out="bad")
    assert "methods.ol.prefetch must be true or false, got 1" in capsys.readouterr().err
