"""Tiny real LeRobot policies for an SO-101 (6 joints, one 32×32 ``front`` camera) saved as checkpoints.

A checkpoint directory holds what ``lerobot-rollout --policy.path=DIR`` loads: ``config.json``, the
weights and the pre/post-processor pipelines with the dataset statistics. Nothing is downloaded:

* **π0** comes from :func:`sgac_vla.testing.lerobot_policies.make_tiny_pi0`. Its processor's PaliGemma
  tokenizer is a hub download, so :func:`offline_paligemma_tokenizer` makes
  ``AutoTokenizer.from_pretrained`` return a word-level tokenizer whose ids fit the tiny vocabulary.
  Reloading a saved tiny π0 with ``from_pretrained`` would build the full-size model (its config names
  ``gemma_2b``), so :func:`serve_in_memory_policy` makes the rollout's loader return the in-memory policy.
* **DiffusionPolicy** takes the joint state and the camera image (a small ResNet-18 with random weights and a
  small UNet); it saves and reloads for real.

Action statistics are in the arm's units (degrees; gripper 0–100) and deliberately narrow for
``q01``/``q99``, so the clamp has something to do.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from sgac_vla.testing.patcher import Patcher

__all__ = [
    "SO101_JOINTS",
    "ACTION_NAMES",
    "so101_stats",
    "build_tiny_so101_diffusion",
    "build_tiny_so101_pi0",
    "save_checkpoint",
    "offline_paligemma_tokenizer",
    "serve_in_memory_policy",
]

SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
ACTION_NAMES = tuple(f"{j}.pos" for j in SO101_JOINTS)
IMAGE_KEY = "observation.images.front"
IMAGE_SIZE = 32


def so101_stats() -> dict[str, dict[str, torch.Tensor]]:
    """Dataset statistics for ``observation.state``, ``action`` and the image (robot units)."""
    joint = {
        "min": torch.tensor([-40.0, -40.0, -40.0, -40.0, -40.0, 0.0]),
        "max": torch.tensor([40.0, 40.0, 40.0, 40.0, 40.0, 60.0]),
        "mean": torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 30.0]),
        "std": torch.tensor([10.0, 10.0, 10.0, 10.0, 10.0, 10.0]),
        "q01": torch.tensor([-2.0, -2.0, -2.0, -2.0, -2.0, 28.0]),
        "q99": torch.tensor([2.0, 2.0, 2.0, 2.0, 2.0, 32.0]),
    }
    image = {
        "min": torch.zeros(3, 1, 1),
        "max": torch.ones(3, 1, 1),
        "mean": torch.full((3, 1, 1), 0.5),
        "std": torch.full((3, 1, 1), 0.25),
    }
    return {"observation.state": dict(joint), "action": dict(joint), IMAGE_KEY: image}


def _features() -> tuple[dict[str, Any], dict[str, Any]]:
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(len(SO101_JOINTS),)),
        IMAGE_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE_SIZE, IMAGE_SIZE)),
    }
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(len(SO101_JOINTS),))}
    return inputs, outputs


def build_tiny_so101_pi0(**overrides: Any) -> Any:
    """A tiny ``PI0Policy`` for the SO-101 (chunk 10, 5 actions per chunk, 4 Euler steps)."""
    from sgac_vla.testing.lerobot_policies import make_tiny_pi0

    return make_tiny_pi0(image_size=IMAGE_SIZE, state_dim=6, action_dim=6, **overrides)


def build_tiny_so101_diffusion(**overrides: Any) -> Any:
    """A tiny ``DiffusionPolicy`` for the SO-101: state + image, ResNet-18 (random), UNet (16, 32), DDIM 4
    steps."""
    from lerobot.configs.types import NormalizationMode
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = _features()
    params: dict[str, Any] = {
        "input_features": inputs,
        "output_features": outputs,
        "normalization_mapping": {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        },
        "horizon": 8,
        "n_obs_steps": 2,
        "n_action_steps": 4,
        "pretrained_backbone_weights": None,
        "use_group_norm": True,
        "spatial_softmax_num_keypoints": 8,
        "down_dims": (16, 32),
        "kernel_size": 3,
        "n_groups": 4,
        "diffusion_step_embed_dim": 16,
        "noise_scheduler_type": "DDIM",
        "num_inference_steps": 4,
        "device": "cpu",
    }
    params.update(overrides)
    torch.manual_seed(0)
    return DiffusionPolicy(DiffusionConfig(**params)).eval()


def save_checkpoint(policy: Any, directory: Path) -> Path:
    """Save ``policy`` with its processors (built from :func:`so101_stats`) as a rollout checkpoint."""
    from lerobot.policies import make_pre_post_processors

    directory.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(directory)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=so101_stats())
    pre.save_pretrained(directory)
    post.save_pretrained(directory)
    return directory


def _word_tokenizer(vocab_size: int) -> Any:
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = ["<pad>", "<unk>", "<bos>", "<eos>", *(f"w{i}" for i in range(vocab_size - 4))]
    core = Tokenizer(models.WordLevel(vocab={w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(
        tokenizer_object=core, unk_token="<unk>", pad_token="<pad>", bos_token="<bos>", eos_token="<eos>"
    )


def offline_paligemma_tokenizer(patcher: Patcher, vocab_size: int = 64) -> None:
    """Make LeRobot's ``TokenizerProcessorStep`` load a local word-level tokenizer (ids < ``vocab_size``)."""
    import lerobot.processor.tokenizer_processor as tokenizer_processor

    tokenizer = _word_tokenizer(vocab_size)

    class OfflineAutoTokenizer:
        @staticmethod
        def from_pretrained(name: str, *args: Any, **kwargs: Any) -> Any:
            return tokenizer

    patcher.setattr(tokenizer_processor, "AutoTokenizer", OfflineAutoTokenizer)


def serve_in_memory_policy(patcher: Patcher, policy: Any) -> None:
    """Make ``lerobot.rollout``'s checkpoint loader return ``policy`` (config and processors still load)."""
    import lerobot.rollout.context as rollout_context

    patcher.setattr(rollout_context, "_load_pretrained_policy", lambda config: policy)
