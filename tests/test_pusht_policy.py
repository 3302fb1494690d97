"""The built-in Push-T policy: shipped checkpoint and weak snapshot load offline and act, the demo conversion
round-trips, and training resumes bit for bit (docs/pusht_policy.md)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from eval_libero.benchmarks.pusht import dataset as pusht_dataset
from eval_libero.benchmarks.pusht.policy import POLICY_DIR, evaluate_open_loop, load_policy

DEMOS = Path(__file__).resolve().parents[1] / "data" / "pusht_demos_v1"
WEIGHTS_SHA256 = "f9b77807c511b7b00e6339b74ac4881a50f195aa5758cf9d029847060269c29b"
WEAK_WEIGHTS_SHA256 = "0cbe9bd8424019931f8b2bcb57c9025932dfcf9ac809f33c7c2b4d41ca8fc841"
MAX_BYTES = 10 * 2**20


@pytest.fixture(autouse=True)
def _offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(1)


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())


def test_shipped_checkpoint_is_pinned_and_small() -> None:
    weights, weak = POLICY_DIR / "model.safetensors", POLICY_DIR / "weak" / "model.safetensors"
    assert hashlib.sha256(weights.read_bytes()).hexdigest() == WEIGHTS_SHA256
    assert hashlib.sha256(weak.read_bytes()).hexdigest() == WEAK_WEIGHTS_SHA256
    assert _folder_bytes(POLICY_DIR) <= MAX_BYTES
    assert _folder_bytes(POLICY_DIR / "weak") <= MAX_BYTES
    assert not (POLICY_DIR / "training_state.pt").exists()


def test_shipped_policy_acts_open_loop() -> None:
    policy = load_policy()
    config = policy.policy.config
    assert (config.horizon, config.n_obs_steps, config.noise_scheduler_type) == (16, 2, "DDIM")
    history = np.stack([np.zeros(20, np.float32) + 256.0] * 2)
    chunk = policy.sample(history, n=2)
    assert chunk.shape == (2, 15, 2) and np.isfinite(chunk).all()
    outcome = evaluate_open_loop(policy, [0], steps=8, max_steps=40)[0]
    assert outcome.steps <= 40 and outcome.queries == -(-outcome.steps // 8)
    assert 0.0 <= outcome.final_coverage <= outcome.max_coverage <= 1.0
    stats = policy.action_stats
    assert (stats["min"] >= 0).all() and (stats["max"] <= 512).all()


def test_weak_snapshot_loads_and_samples() -> None:
    weak = load_policy(weak=True, num_inference_steps=2)
    assert weak.path == POLICY_DIR / "weak" and weak.policy.config.num_inference_steps == 2
    chunk = weak.sample(np.full((2, 20), 200.0, np.float32))
    assert chunk.shape == (1, 15, 2) and np.isfinite(chunk).all()


def _two_shards() -> list[Path]:
    return pusht_dataset.kept_shards(DEMOS)[:2]


@pytest.fixture(scope="module")
def two_shard_dataset(tmp_path_factory: pytest.TempPathFactory) -> pusht_dataset.BuildSummary:
    return pusht_dataset.build_dataset(DEMOS, tmp_path_factory.mktemp("pusht") / "ds", shards=_two_shards())


def test_dataset_conversion_round_trips(two_shard_dataset: pusht_dataset.BuildSummary) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    shards, summary = _two_shards(), two_shard_dataset
    assert summary.rebuilt and summary.episodes == 2
    again = pusht_dataset.build_dataset(DEMOS, summary.root, shards=shards)
    assert not again.rebuilt and again.fingerprint == summary.fingerprint
    data = LeRobotDataset(pusht_dataset.REPO_ID, root=summary.root)
    assert data.meta.fps == 10 and data.meta.total_episodes == 2
    table = data.hf_dataset.with_format("numpy")
    obs = np.concatenate([np.load(p)["obs"] for p in shards])
    action = np.concatenate([np.load(p)["action"] for p in shards])
    coverage = np.concatenate([np.load(p)["coverage"] for p in shards])
    assert summary.frames == len(obs) == len(table)
    joined = pusht_dataset.join_observation({k: np.stack(table[k]) for k in (pusht_dataset.STATE_KEY,
                                                                          pusht_dataset.ENV_STATE_KEY)})
    np.testing.assert_array_equal(joined, obs)
    np.testing.assert_array_equal(np.stack(table["action"]), action)
    np.testing.assert_array_equal(np.stack(table["next.reward"]).reshape(-1), coverage)
    lengths = [len(np.load(p)["action"]) for p in shards]
    np.testing.assert_array_equal(np.stack(table["episode_index"]).ravel(), np.repeat([0, 1], lengths))


class _Killed(Exception):
    pass


def test_training_resumes_bit_for_bit(
    two_shard_dataset: pusht_dataset.BuildSummary, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from safetensors.torch import load_file

    from eval_libero.benchmarks.pusht.train import PushTTrainSettings, train_pusht_policy
    from eval_libero.training.train_default_policy import DemoWindows

    root = two_shard_dataset.root
    settings = PushTTrainSettings(steps=4, batch_size=8, warmup_steps=1, save_every=2, log_every=1,
                                  snapshot_every=None, down_dims=(16, 32), inference_steps=2, device="cpu")
    train_pusht_policy(root, tmp_path / "whole", settings)

    gather = DemoWindows.gather
    calls = {"n": 0}

    def dying_gather(self: DemoWindows, index: torch.Tensor) -> dict[str, torch.Tensor]:
        calls["n"] += len(index) == settings.batch_size  # training batches (check_against gathers single frames)
        if calls["n"] > 2:  # killed after step 2 (its save is done)
            raise _Killed
        return gather(self, index)

    monkeypatch.setattr(DemoWindows, "gather", dying_gather)
    with pytest.raises(_Killed):
        train_pusht_policy(root, tmp_path / "split", settings)
    monkeypatch.setattr(DemoWindows, "gather", gather)
    summary = train_pusht_policy(root, tmp_path / "split", settings, resume=True)
    assert summary.steps_done == 4
    whole = load_file(tmp_path / "whole" / "model.safetensors")
    split = load_file(tmp_path / "split" / "model.safetensors")
    assert whole.keys() == split.keys()
    for key in whole:
        assert torch.equal(whole[key], split[key]), key
    a = torch.load(tmp_path / "whole" / "training_state.pt", weights_only=True)
    b = torch.load(tmp_path / "split" / "training_state.pt", weights_only=True)
    for key in a["policy"]:
        assert torch.equal(a["policy"][key], b["policy"][key]), key
    assert [e["loss"] for e in a["log"]["loss"]] == [e["loss"] for e in b["log"]["loss"]]


def test_a_second_stage_starts_from_a_checkpoint_of_the_same_shape_only(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    from eval_libero.training.train_default_policy import load_initial_weights

    source = torch.nn.Linear(3, 2)
    save_file(source.state_dict(), str(tmp_path / "model.safetensors"))
    target = torch.nn.Linear(3, 2)
    info = load_initial_weights(target, tmp_path)
    assert torch.equal(target.weight, source.weight) and len(info["sha256"]) == 64
    with pytest.raises(ValueError, match=r"does not fit this config \(missing \[\], extra \[\], other shape \['bias'"):
        load_initial_weights(torch.nn.Linear(3, 4), tmp_path)
