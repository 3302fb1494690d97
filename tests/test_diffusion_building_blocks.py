"""Tiny LeRobot builders, batch stacking, KV-cache rows and call recording used by the LeRobot adapters."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import pytest
import torch
from lerobot_fixtures import KINDS, tiny_policy

from sgac_vla.diffusion.observation_batches import snapshot, stack_rows, tile_rows
from sgac_vla.diffusion.recording import CallRecorder
from sgac_vla.history import ObservationHistory
from sgac_vla.testing.lerobot_policies import count_parameters, make_batch

LEROBOT_CLASSES = {
    "pi0": "PI0Policy",
    "pi05": "PI05Policy",
    "smolvla": "SmolVLAPolicy",
    "dp_ddim": "DiffusionPolicy",
    "dp_ddpm": "DiffusionPolicy",
}


@pytest.mark.parametrize("kind", KINDS)
def test_builders_make_real_lerobot_policies_at_toy_size(kind: str) -> None:
    policy = tiny_policy(kind)
    assert type(policy).__name__ == LEROBOT_CLASSES[kind]
    assert type(policy).__module__.startswith("lerobot.policies.")
    assert count_parameters(policy) < 1_000_000
    assert not policy.training
    policy.reset()
    action = policy.select_action(make_batch(policy, 2, seed=0))
    assert action.shape == (2, policy.config.action_feature.shape[0]) and torch.isfinite(action).all()
    policy.reset()


def test_diffusion_builder_picks_the_scheduler() -> None:
    assert type(tiny_policy("dp_ddim").diffusion.noise_scheduler).__name__ == "DDIMScheduler"
    assert type(tiny_policy("dp_ddpm").diffusion.noise_scheduler).__name__ == "DDPMScheduler"
    from sgac_vla.testing.lerobot_policies import make_tiny_diffusion

    with pytest.raises(ValueError, match="'DDIM' or 'DDPM'"):
        make_tiny_diffusion("PNDM")  # type: ignore[arg-type]


def test_make_batch_matches_the_features_and_leaves_the_global_rng_alone() -> None:
    policy = tiny_policy("pi0")
    torch.manual_seed(0)
    expected_next = torch.rand(1)
    torch.manual_seed(0)
    batch = make_batch(policy, 3, seed=5)
    assert torch.equal(torch.rand(1), expected_next)
    assert batch["observation.images.front"].shape == (3, 3, 32, 32)
    assert batch["observation.state"].shape == (3, 6)
    assert batch["observation.language.tokens"].dtype == torch.long
    assert not bool(batch["observation.language.attention_mask"][0, -1])
    again, other = make_batch(policy, 3, seed=5), make_batch(policy, 3, seed=6)
    assert torch.equal(again["observation.state"], batch["observation.state"])
    assert not torch.equal(other["observation.state"], batch["observation.state"])
    with pytest.raises(ValueError, match="batch_size"):
        make_batch(policy, 0)


def test_stack_rows_puts_the_negative_under_the_current_rows() -> None:
    current = {"x": torch.zeros(2, 3), "task": ["a", "b"], "action": torch.ones(2, 4)}
    negative = {"x": torch.ones(2, 3), "task": ["c", "d"]}
    stacked = stack_rows(current, negative)
    assert torch.equal(stacked["x"], torch.cat([torch.zeros(2, 3), torch.ones(2, 3)]))
    assert stacked["task"] == ["a", "b", "c", "d"]
    assert stacked["action"].shape == (4, 4)  # not in the negative: repeated
    with pytest.raises(ValueError, match="'x'"):
        stack_rows(current, {"x": torch.ones(2, 5)})


def test_tile_rows_repeats_block_wise_and_rejects_non_multiples() -> None:
    batch = {"x": torch.arange(2.0).view(2, 1)}
    assert tile_rows(batch, 6)["x"].flatten().tolist() == [0, 1, 0, 1, 0, 1]
    with pytest.raises(ValueError, match="5 rows"):
        tile_rows(batch, 5)


def test_snapshot_copies_tensors_and_drops_training_targets() -> None:
    batch = {"x": torch.zeros(2), "action": torch.zeros(2, 3)}
    copy = snapshot(batch)
    batch["x"].add_(1)
    assert set(copy) == {"x"} and torch.equal(copy["x"], torch.zeros(2))


def test_kv_cache_rows_and_concatenation() -> None:
    from transformers.cache_utils import DynamicCache

    from sgac_vla.diffusion.kv_cache import cache_rows, cache_signature, concat_caches

    def cache(rows: int, value: float) -> Any:
        layer = torch.full((rows, 2, 5, 4), value)
        return DynamicCache(((layer, layer + 1, None), (layer * 2, layer * 3, None)))

    stacked = concat_caches(cache(2, 1.0), cache(3, 2.0))
    keys = [k for k, _, _ in stacked]
    assert keys[0].shape == (5, 2, 5, 4)
    assert torch.equal(keys[0][2:], torch.full((3, 2, 5, 4), 2.0))
    first = cache_rows(stacked, 2)
    assert cache_signature(first) == cache_signature(cache(1, 0.0))
    assert torch.equal(next(iter(first))[0], torch.full((2, 2, 5, 4), 1.0))
    wrong = DynamicCache(((torch.zeros(1, 2, 6, 4), torch.zeros(1, 2, 6, 4), None),) * 2)
    with pytest.raises(ValueError, match="layer 0"):
        concat_caches(cache(1, 0.0), wrong)


def test_recorder_records_outside_calls_once() -> None:
    recorder = CallRecorder(ObservationHistory(n_obs_steps=1, delta_t=1))
    seen: list[int] = []

    def inner(batch: dict[str, Any]) -> int:
        seen.append(recorder.calls)
        return 0

    wrapped_inner = recorder.wrap(inner)
    outer = recorder.wrap(lambda batch: wrapped_inner(batch))
    outer({"x": torch.zeros(1, 2)})
    assert recorder.calls == 1 and not recorder.has_past()
    outer({"x": torch.ones(1, 2)})
    assert recorder.calls == 2 and recorder.has_past()
    assert seen == [1, 2]
    past = recorder.history.past()
    assert isinstance(past, dict) and torch.equal(past["x"], torch.zeros(1, 2))
    recorder.reset()
    assert recorder.calls == 0


def test_importing_the_package_does_not_import_lerobot() -> None:
    code = (
        "import sys, sgac_vla.diffusion as d; assert 'lerobot' not in sys.modules; print(sorted(d.__all__))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "SGACPolicy" in result.stdout
