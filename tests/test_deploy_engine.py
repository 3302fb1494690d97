"""``lerobot-rollout --inference.type=sgac``: LeRobot 0.7's own rollout command, run in-process on LeRobot's real
SO-101 follower (fake Feetech bus + fake camera) with a tiny DiffusionPolicy checkpoint; the engine found through
LeRobot's plugin discovery, its flags parsed by LeRobot's parser, its report written at the end."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from sgac_vla.testing.so101_policies import ACTION_NAMES, build_tiny_so101_diffusion, save_checkpoint
from sgac_vla.testing.so_hardware import patch_robot_factories

pytestmark = pytest.mark.slow

CAMERAS = '{"front": {"type": "opencv", "index_or_path": 0, "width": 32, "height": 32, "fps": 30}}'


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(build_tiny_so101_diffusion(), tmp_path_factory.mktemp("diffusion"))


def _lerobot_rollout(monkeypatch: pytest.MonkeyPatch, checkpoint: Path, *flags: str) -> None:
    """``lerobot-rollout`` exactly as its console script runs it (plugin discovery, then LeRobot's parser)."""
    from lerobot.scripts import lerobot_rollout

    argv = [
        "lerobot-rollout",
        "--robot.type=so101_follower",
        "--robot.port=/dev/fake",
        f"--robot.cameras={CAMERAS}",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--device=cpu",
        "--task=pick",
        "--fps=30",
        "--duration=2",
        "--return_to_initial_position=false",
        "--play_sounds=false",
        "--strategy.type=base",
        *flags,
    ]
    monkeypatch.setattr(sys, "argv", argv)
    lerobot_rollout.main()


def _sent(bus: Any) -> torch.Tensor:
    return torch.tensor([[w[name.removesuffix(".pos")] for name in ACTION_NAMES] for w in bus.goal_writes])


@pytest.mark.parametrize("w", [0.0, 2.0], ids=["ac", "sg+ac"])
def test_lerobot_rollout_runs_the_sgac_engine_on_an_so101_and_writes_its_report(
    checkpoint: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, w: float
) -> None:
    robots = patch_robot_factories(monkeypatch, initial={"gripper": 30.0})
    report_path = tmp_path / "report.json"
    _lerobot_rollout(
        monkeypatch, checkpoint, "--inference.type=sgac", f"--inference.w={w}", "--inference.executor=ac",
        "--inference.clamp=quantile", f"--inference.report_path={report_path}",
    )
    sent = _sent(robots[0].bus)
    report = json.loads(report_path.read_text())
    assert report["engine"] == "sgac" and sent.shape[0] >= 10
    assert bool(torch.isfinite(sent).all())
    assert report["executor"] == {  # the shipped AC: a query every 2nd step, every chunk blended
        "executor": "ac", "tau": -1.0, "metric": "cos", "normalized": False, "blend": 0.5, "period": 2,
    }
    timing = report["timing"]
    assert timing["actions"] >= sent.shape[0] and timing["target_hz"] == 30.0
    assert math.isfinite(timing["control_hz"]) and timing["latency_p50_ms"] > 0
    assert report["clamp"]["actions_seen"] >= sent.shape[0] and report["refused_non_finite"] == 0
    guidance = report["guidance"]
    assert guidance["w"] == w and guidance["method"] == "epsilon"
    assert 0 < report["queries"] < timing["actions"]  # AC queried every 2nd step, not every step
    if w > 0:
        assert 0 < guidance["guided_chunks"] < guidance["chunks"]  # the first chunk has no past


def test_the_engine_refuses_a_non_finite_action_and_sends_nothing_for_it(
    checkpoint: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """A policy that emits NaN on its 3rd chunk: that chunk's actions are refused (never reach the bus)."""
    from sgac_vla.diffusion import sgac_policy

    calls = {"n": 0}
    original = sgac_policy.SGACPolicy.select_action

    def poisoned(self: Any, batch: dict[str, Any]) -> torch.Tensor:
        action = original(self, batch)
        calls["n"] += 1
        return torch.full_like(action, math.nan) if 5 <= calls["n"] < 9 else action

    monkeypatch.setattr(sgac_policy.SGACPolicy, "select_action", poisoned)
    robots = patch_robot_factories(monkeypatch, initial={"gripper": 30.0})
    report_path = tmp_path / "report.json"
    _lerobot_rollout(monkeypatch, checkpoint, "--inference.type=sgac", "--inference.clamp=none",
                     f"--inference.report_path={report_path}")
    report = json.loads(report_path.read_text())
    sent = _sent(robots[0].bus)
    assert report["refused_non_finite"] == 4
    assert sent.shape[0] >= 10 and bool(torch.isfinite(sent).all())


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("--inference.w=-1", "--inference.w"),
        ("--inference.executor=bogus", "--inference.executor must be one of"),
        ("--inference.tau=2", "--inference.tau=2"),
        ("--inference.clamp=wide", "--inference.clamp must be one of"),
        ("--inference.ac_rule=fast", "--inference.ac_rule must be one of"),
    ],
)
def test_a_bad_engine_flag_is_refused_before_the_robot_connects_naming_the_flag(
    checkpoint: Path, monkeypatch: pytest.MonkeyPatch, flag: str, message: str
) -> None:
    robots = patch_robot_factories(monkeypatch)
    from draccus.utils import ParsingError

    with pytest.raises((ValueError, ParsingError, SystemExit)) as refused:
        _lerobot_rollout(monkeypatch, checkpoint, "--inference.type=sgac", flag)
    chain, err = [], refused.value  # draccus wraps the config's error; the traceback prints the whole chain
    while err is not None:
        chain.append(str(err))
        err = err.__cause__ or err.__context__
    assert any(message in text for text in chain), chain
    assert not robots  # nothing was built, let alone connected


def test_the_engine_flags_are_typed_fields_of_lerobots_inference_registry() -> None:
    import lerobot_strategy_sgac  # noqa: F401  (what LeRobot's plugin discovery imports)
    from lerobot.inference import InferenceEngineConfig

    from sgac_vla.deploy.engine import SGACInferenceConfig

    assert InferenceEngineConfig.get_choice_class("sgac") is SGACInferenceConfig
    cfg = SGACInferenceConfig(w=1.0, executor="ac", ac_rule="paper")
    assert cfg.type == "sgac"
    assert cfg.sgac_config().executor.resolved()["tau"] == 0.97  # the paper's rule
    with pytest.raises(ValueError, match=r"--inference\.w"):
        SGACInferenceConfig(w=math.inf)


def test_an_executor_a_policys_chunk_spec_forbids_is_refused_naming_the_flag() -> None:
    from lerobot.policies import ChunkPolicySpec

    from sgac_vla.composition import ExecutorConfig
    from sgac_vla.deploy.engine import LEROBOT_EQUIVALENT, check_executor_fits, chunk_spec

    spec = ChunkPolicySpec(prediction_steps=10, execution_steps=5)
    check_executor_fits(ExecutorConfig("ol", {"h": 5}), spec)  # h = LeRobot's execution_steps: fits
    check_executor_fits(ExecutorConfig("ac"), spec)
    with pytest.raises(ValueError, match=r"--inference\.executor=ol does not fit .*prediction_steps=10"):
        check_executor_fits(ExecutorConfig("ol", {"h": 16}), spec)
    assert set(LEROBOT_EQUIVALENT) == {"ol", "cl", "ema", "ac"}
    # DiffusionPolicy keeps 2 observation steps: LeRobot 0.7 declares no direct-chunk contract for it
    assert chunk_spec(build_tiny_so101_diffusion()) is None
