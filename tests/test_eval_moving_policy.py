"""The second built-in policy (``--policy moving``, ``eval_libero/assets/moving_policy``): intact, small, loads
offline and acts. Trained like the default policy, on demonstrations recorded while the plate moves (see
``docs/default_policy.md``); the checksums pin the weights its measured results came from."""

from __future__ import annotations

import hashlib
import json

import pytest
from builtin_policy_checks import hand_to_bowl_open_loop

from eval_libero.policies import DEFAULT_POLICY_DIR, MOVING_POLICY_DIR, LeRobotSource, resolve_policy
from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.moving_target import MovingTarget

WEIGHTS_SHA256 = "45ff0741617fdf76563ecd19e04788d381fe5be14c3830c5d76114ab6a8814d0"
WEAK_WEIGHTS_SHA256 = "f3fa477b735d49cade128de7c1d31c5a5daa29e795d3e0aa0d7660cacee70bd9"
MAX_FOLDER_BYTES = 20 * 1024 * 1024


def test_moving_policy_folder_is_intact_small_and_shaped_like_the_default() -> None:
    assert hashlib.sha256((MOVING_POLICY_DIR / "model.safetensors").read_bytes()).hexdigest() == WEIGHTS_SHA256
    weak = MOVING_POLICY_DIR / "weak"
    assert hashlib.sha256((weak / "model.safetensors").read_bytes()).hexdigest() == WEAK_WEIGHTS_SHA256
    total = sum(path.stat().st_size for path in MOVING_POLICY_DIR.rglob("*") if path.is_file())
    assert total <= MAX_FOLDER_BYTES, f"moving policy folder is {total} bytes"
    config = json.loads((MOVING_POLICY_DIR / "config.json").read_text())
    default = json.loads((DEFAULT_POLICY_DIR / "config.json").read_text())
    for key in ("type", "n_obs_steps", "horizon", "n_action_steps", "input_features", "down_dims"):
        assert config[key] == default[key], key
    log = json.loads((MOVING_POLICY_DIR / "train_log.json").read_text())
    assert log["steps_done"] == 14200 and log["datasets"][0]["episodes"] == 398
    source = resolve_policy("moving", device="cpu", quiet=True)
    assert isinstance(source, LeRobotSource) and source.weak_checkpoint() == str(weak)


@pytest.mark.slow
def test_moving_policy_loads_offline_and_acts_in_a_moving_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    policy = resolve_policy("moving", device="cpu", quiet=True).bind(None)  # type: ignore[arg-type]
    with LiberoSpatialEnv(0, max_steps=24) as env:
        obs = env.reset(0, seed=0, target=MovingTarget(1.0, heading=0.0))
        start, end = hand_to_bowl_open_loop(policy, env, obs, chunks=3, chunk_len=15)
    assert end < start - 0.02, f"hand-to-bowl distance went from {start:.3f} m to {end:.3f} m"
