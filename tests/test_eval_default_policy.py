"""The shipped default policy (``eval_libero/assets/default_policy``): intact, loads offline, and acts.

The checkpoint is LeRobot's ``DiffusionPolicy`` trained by :mod:`eval_libero.training.train_default_policy` on the
scripted-expert demos (see ``docs/default_policy.md``). The checksum pins the exact weights the measured
results in ``docs/RESULTS.md`` came from.
"""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from builtin_policy_checks import hand_to_bowl_open_loop

from eval_libero.policies import DEFAULT_POLICY_DIR, LeRobotSource, resolve_policy
from eval_libero.sim.env import LiberoSpatialEnv

WEIGHTS_SHA256 = "54457c56eb76ab1b7007d6732e3cb276875fbaee4842e9ef4a0a5a376b8bc54c"
WEAK_WEIGHTS_SHA256 = "6f36e4eed6ac49028aa8671f1b376a464f10e2a238f9f9d941d022f9b4e72a4e"
MAX_FOLDER_BYTES = 20 * 1024 * 1024


def test_default_policy_folder_is_intact_and_small() -> None:
    weights = DEFAULT_POLICY_DIR / "model.safetensors"
    assert hashlib.sha256(weights.read_bytes()).hexdigest() == WEIGHTS_SHA256
    total = sum(path.stat().st_size for path in DEFAULT_POLICY_DIR.rglob("*") if path.is_file())
    assert total <= MAX_FOLDER_BYTES, f"default policy folder is {total} bytes"
    config = json.loads((DEFAULT_POLICY_DIR / "config.json").read_text())
    assert config["type"] == "diffusion"
    assert (config["n_obs_steps"], config["horizon"], config["n_action_steps"]) == (2, 16, 8)
    assert config["noise_scheduler_type"] == "DDIM"
    assert set(config["input_features"]) == {"observation.state", "observation.environment_state"}
    # BID's and AutoGuidance's weak model ships beside it: the step-5000 snapshot of the same training run
    weak = DEFAULT_POLICY_DIR / "weak"
    assert hashlib.sha256((weak / "model.safetensors").read_bytes()).hexdigest() == WEAK_WEIGHTS_SHA256
    assert json.loads((weak / "config.json").read_text())["input_features"] == config["input_features"]
    from eval_libero.policies import default_policy_source

    assert default_policy_source(quiet=True).weak_checkpoint() == str(weak)


@pytest.mark.slow
def test_default_policy_loads_offline_and_moves_the_hand_towards_the_bowl(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    source = resolve_policy(None, device="cpu", quiet=True)
    assert isinstance(source, LeRobotSource)
    policy = source.bind(None)  # type: ignore[arg-type]  # a LeRobot source ignores the env
    with LiberoSpatialEnv(0, max_steps=40) as env:
        # the full predicted future (horizon 16 − 2 observations + 1); the trained setting executes 8 of it
        start, end = hand_to_bowl_open_loop(policy, env, env.reset(0, seed=0), chunks=2, chunk_len=15,
                                            bound=1.0 + 1e-5)
    assert end < start - 0.02, f"hand-to-bowl distance went from {start:.3f} m to {end:.3f} m"


def test_demo_windows_clamp_to_the_episode_and_flag_padding() -> None:
    from eval_libero.training.train_default_policy import DemoWindows

    # two episodes of 3 frames each; value = frame index
    column = torch.arange(6, dtype=torch.float32).unsqueeze(1)
    start = torch.tensor([0, 0, 0, 3, 3, 3])
    end = torch.tensor([3, 3, 3, 6, 6, 6])
    windows = DemoWindows({"action": column}, start, end, {"action": [-1, 0, 1, 2]})
    batch = windows.gather(torch.tensor([0, 4]))
    assert batch["action"][..., 0].tolist() == [[0, 0, 1, 2], [3, 4, 5, 5]]
    assert batch["action_is_pad"].tolist() == [[True, False, False, False], [False, False, False, True]]
    pooled = DemoWindows.concat([windows, windows])
    assert pooled.episode_bounds() == ([0, 3, 6, 9], [3, 6, 9, 12])


def test_split_tasks_deals_round_robin_and_rejects_bad_worker_counts() -> None:
    from eval_libero.training.generate_demos import split_tasks

    assert split_tasks([0, 1, 2, 3, 4], 2) == [[0, 2, 4], [1, 3]]
    assert split_tasks([7], 4) == [[7]]
    with pytest.raises(ValueError, match="workers must be an int >= 1, got 0"):
        split_tasks([0], 0)


def test_weight_average_tracks_with_warm_up_and_swaps_back_exactly() -> None:
    from eval_libero.training.train_default_policy import WeightAverage

    module = torch.nn.Linear(2, 1)
    with torch.no_grad():
        module.weight.fill_(0.0)
        module.bias.fill_(0.0)
    average = WeightAverage(module, decay=0.9)
    with torch.no_grad():
        module.weight.fill_(1.0)
        module.bias.fill_(1.0)
    average.update(module, step=1)  # warm-up decay min(0.9, 2/11) = 2/11
    expected = 1.0 - 2.0 / 11.0
    assert torch.allclose(average.shadow["weight"], torch.full((1, 2), expected))
    with average.swapped_in(module):
        assert torch.allclose(module.weight, torch.full((1, 2), expected))
    assert torch.equal(module.weight, torch.ones(1, 2)), "the live weights come back after the block"
    with pytest.raises(RuntimeError, match="boom"), average.swapped_in(module):
        raise RuntimeError("boom")
    assert torch.equal(module.bias, torch.ones(1)), "an exception inside the block still restores the live weights"


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("ema_decay", 1.0, "ema_decay must be a number in \\[0, 1\\), got 1.0"),
        ("ema_decay", -0.1, "ema_decay must be a number in \\[0, 1\\), got -0.1"),
        ("snapshot_every", 0, "snapshot_every must be an int >= 1 or None, got 0"),
        ("steps", 0, "steps must be an int >= 1, got 0"),
        ("down_dims", (64, 4), "down_dims must be a non-empty tuple of ints >= 8, got \\(64, 4\\)"),
    ],
)
def test_train_settings_name_the_bad_value(field: str, value: object, message: str) -> None:
    from eval_libero.training.train_default_policy import TrainSettings

    with pytest.raises(ValueError, match=message):
        TrainSettings(**{field: value})  # type: ignore[arg-type]


def test_demo_generation_rejects_init_ranges_past_the_fifty_init_states(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from eval_libero.training.generate_demos import generate_demos

    with pytest.raises(ValueError, match="first_init must be an int in \\[0, 15\\] for per_task 35: 20"):
        generate_demos(tmp_path / "demos", per_task=35, first_init=20)
