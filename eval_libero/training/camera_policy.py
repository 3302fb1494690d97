"""The built-in camera policy: LeRobot's ``SmolVLAPolicy`` built from scratch, with a tokenizer made here.

SmolVLA was chosen by measured training cost (``benchmarks/bench_vla_training.py``: 4.1× cheaper per step than PI0
and PI05 at the same size, docs/camera_policy.md). No weights or tokenizers come from a hub: SmolVLA reads its
VLM's architecture and processor from ``vlm_model_name``, and :func:`write_vlm` writes both into a folder —

- a ``SmolVLMConfig`` (a Llama text model ``text_width`` × ``text_depth``, a SigLIP vision tower ``vision_width`` ×
  ``vision_depth`` on ``image_size`` px images cut into ``patch_size`` patches, pixel shuffle 2, so a 64 px image
  becomes 16 tokens), trained from random weights (``load_vlm_weights=False``, nothing frozen);
- a ``SmolVLMProcessor`` around a word-level tokenizer whose vocabulary is the words of the ten LIBERO-Spatial
  instructions (lower-cased, split on whitespace and punctuation) plus SmolVLM's special tokens: the language is
  seen exactly, and a word outside the ten instructions is ``<unk>``.

Inputs (:func:`camera_policy_config`): ``observation.images.image`` and ``.image2`` (3, S, S) in [0, 1], and
``observation.state`` (23,) = LeRobot's 8-d LIBERO state and the five objects' positions (the ``lerobot_objects``
convention), the task text; output ``action`` (7,) in chunks of ``chunk_size`` with ``n_action_steps`` executed
per chunk (open loop). The flow-matching sampler integrates ``num_steps`` Euler steps.

The default sizes give 3.09 M parameters (12.4 MB in float32), so the checkpoint and its early snapshot (the weak
model) fit the issue's 30 MB with their processors; 192 × 96 would be 4.05 M and 256 × 128 6.78 M.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

__all__ = ["CameraPolicySizes", "IMAGE_KEYS", "camera_policy_config", "instruction_words", "write_vlm"]

IMAGE_KEYS: tuple[str, str] = ("observation.images.image", "observation.images.image2")
STATE_DIM = 23
ACTION_DIM = 7


@dataclass(frozen=True)
class CameraPolicySizes:
    """Architecture of the camera policy (recorded with its training settings).

    Attributes:
        text_width, text_depth: hidden size and layers of the VLM's Llama text model (the action expert has
            0.75 × the width and the same depth, SmolVLA's defaults).
        vision_width, vision_depth: hidden size and layers of the SigLIP vision tower.
        patch_size: vision patch side, pixels.
        image_size: camera side, pixels (the policy pads/resizes to it).
        chunk_size: actions per predicted chunk.
        n_action_steps: actions executed per chunk in open loop.
        num_steps: Euler steps of the flow-matching sampler.
    """

    text_width: int = 160
    text_depth: int = 4
    vision_width: int = 96
    vision_depth: int = 4
    patch_size: int = 8
    image_size: int = 64
    chunk_size: int = 16
    n_action_steps: int = 8
    num_steps: int = 10

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"sizes.{name} must be an int >= 1, got {value!r}")
        if self.text_width % 4 or self.vision_width % 4:
            raise ValueError(f"sizes.text_width and sizes.vision_width must be multiples of 4 (attention heads), got "
                             f"{self.text_width} and {self.vision_width}")
        if self.image_size % (2 * self.patch_size):
            raise ValueError(f"sizes.image_size ({self.image_size}) must be a multiple of 2 × sizes.patch_size "
                             f"({self.patch_size}): SmolVLM's pixel shuffle merges 2 × 2 patches")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"sizes.n_action_steps ({self.n_action_steps}) must not exceed sizes.chunk_size "
                             f"({self.chunk_size})")


def instruction_words(instructions: list[str] | None = None) -> list[str]:
    """The sorted, lower-cased words of ``instructions`` (default: the ten LIBERO-Spatial task instructions)."""
    if instructions is None:
        from eval_libero.sim.env import task_language

        instructions = [task_language(task) for task in range(10)]
    return sorted({word for text in instructions for word in re.findall(r"\w+|[^\w\s]", text.lower())})


def write_vlm(directory: str | Path, words: list[str], sizes: CameraPolicySizes) -> Path:
    """Write the VLM's ``SmolVLMConfig`` and ``SmolVLMProcessor`` (word-level, lower-casing tokenizer over
    ``words``; :func:`sgac_vla.local_vlm.write_smolvlm`) to ``directory`` (a few tens of KB); returns it."""
    from sgac_vla.local_vlm import write_smolvlm

    path = write_smolvlm(directory, words, text_width=sizes.text_width, text_depth=sizes.text_depth,
                         vision_width=sizes.vision_width, vision_depth=sizes.vision_depth,
                         image_size=sizes.image_size, patch_size=sizes.patch_size, lowercase=True)
    (path / "sgac_vlm.json").write_text(json.dumps({"sizes": asdict(sizes), "words": words}, indent=1) + "\n")
    return path


def camera_policy_config(
    vlm_dir: str | Path,
    sizes: CameraPolicySizes,
    lr: float = 1e-4,
    warmup_steps: int = 500,
    decay_steps: int = 20_000,
    device: str = "cpu",
) -> Any:
    """The ``SmolVLAConfig`` of the camera policy (inputs and outputs as in the module docstring).

    Args:
        vlm_dir: a folder written by :func:`write_vlm` with the same ``sizes``.
        sizes: the architecture.
        lr: peak learning rate of SmolVLA's AdamW preset.
        warmup_steps, decay_steps: SmolVLA's cosine-decay-with-warm-up preset (decay to 2.5e-6 over
            ``decay_steps``).
        device: torch device.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    side = sizes.image_size
    inputs = {key: PolicyFeature(type=FeatureType.VISUAL, shape=(3, side, side)) for key in IMAGE_KEYS}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    return SmolVLAConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        chunk_size=sizes.chunk_size,
        n_action_steps=sizes.n_action_steps,
        num_steps=sizes.num_steps,
        max_state_dim=32,
        max_action_dim=32,
        resize_imgs_with_padding=(side, side),
        vlm_model_name=str(Path(vlm_dir).resolve()),
        load_vlm_weights=False,
        num_vlm_layers=sizes.text_depth,
        freeze_vision_encoder=False,
        train_expert_only=False,
        optimizer_lr=float(lr),
        scheduler_warmup_steps=int(warmup_steps),
        scheduler_decay_steps=int(decay_steps),
        device=device,
        push_to_hub=False,
    )
