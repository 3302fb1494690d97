"""The built-in camera policy (``--policy camera``, ``eval_libero/assets/camera_policy``): intact, within its size
budget, loads offline from its own ``vlm/`` folder and acts in a short camera episode. A SmolVLA (π0 family) trained
here on the camera demonstrations (docs/camera_policy.md); the checksums pin the weights its measured results came
from."""

from __future__ import annotations

import hashlib
import json

import pytest
from builtin_policy_checks import hand_to_bowl_open_loop

from eval_libero.policies import CAMERA_POLICY_DIR, LeRobotSource, resolve_policy
from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.render import LOWPOLY

WEIGHTS_SHA256 = "3a145291ecef36370dfde880bb136ca5c5becc264ee79cad9728dcd298051bb3"
WEAK_WEIGHTS_SHA256 = "ee7e3dfb2f477ba63fbc18f4743b380d8d8252008e2587a41dce35b5791d8e56"
MAX_FOLDER_BYTES = 30 * 1024 * 1024
"""The size budget of the shipped camera checkpoint with its processors (and here its weak model)."""


def test_camera_policy_folder_is_intact_small_and_a_smolvla_on_both_cameras() -> None:
    assert hashlib.sha256((CAMERA_POLICY_DIR / "model.safetensors").read_bytes()).hexdigest() == WEIGHTS_SHA256
    weak = CAMERA_POLICY_DIR / "weak"
    assert hashlib.sha256((weak / "model.safetensors").read_bytes()).hexdigest() == WEAK_WEIGHTS_SHA256
    total = sum(path.stat().st_size for path in CAMERA_POLICY_DIR.rglob("*") if path.is_file())
    assert total <= MAX_FOLDER_BYTES, f"camera policy folder is {total} bytes"
    config = json.loads((CAMERA_POLICY_DIR / "config.json").read_text())
    assert config["type"] == "smolvla"
    assert sorted(config["input_features"]) == ["observation.images.image", "observation.images.image2",
                                                "observation.state"]
    assert config["input_features"]["observation.state"]["shape"] == [23]
    log = json.loads((CAMERA_POLICY_DIR / "train_log.json").read_text())
    assert log["steps_done"] == log["settings"]["steps"] == 20000
    source = resolve_policy("camera", device="cpu", quiet=True)
    assert isinstance(source, LeRobotSource) and source.weak_checkpoint() == str(weak)
    assert source.obs_mode == "camera" and source.convention == "lerobot_objects"
    assert source.env_defaults() == {"image_size": 64, "render": "lowpoly"}


@pytest.mark.slow
def test_camera_policy_loads_offline_and_acts_in_a_short_camera_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")
    source = resolve_policy("camera", device="cpu", quiet=True)
    policy = source.bind(None)  # type: ignore[arg-type]
    with LiberoSpatialEnv(0, obs_mode="camera", image_size=64, max_steps=16, convention="lerobot_objects",
                          render=LOWPOLY) as env:
        start, end = hand_to_bowl_open_loop(policy, env, env.reset(0, seed=0), chunks=2, chunk_len=16)
    assert end < start - 0.02, f"hand-to-bowl distance went from {start:.3f} m to {end:.3f} m"
