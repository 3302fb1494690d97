"""Test fixtures: real LeRobot policies at toy size, built offline: π0, π0.5, SmolVLA and DiffusionPolicy.

Every builder returns LeRobot's own policy class (``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``,
``DiffusionPolicy``) with random weights, in eval mode, small enough for unit tests on one CPU thread and for
the latency benchmark. Nothing is downloaded:

* **π0 / π0.5** only know the ``gemma_300m`` / ``gemma_2b`` variants and a hard-coded So400m SigLIP tower.
  While the policy is constructed (and only then) the builder swaps three module-level names of the
  modeling module -- ``get_gemma_config``, ``PaliGemmaForConditionalGenerationWithPiGemma`` and
  ``PiGemmaForCausalLM`` -- for versions that shrink the configs; the classes built are LeRobot's own.
* **SmolVLA** reads its VLM config and processor from ``vlm_model_name``; :func:`make_tiny_smolvla` writes
  a tiny ``SmolVLMConfig`` plus a ``SmolVLMProcessor`` around a word-level tokenizer into a local directory.
* **DiffusionPolicy** gets a low-dimensional ``observation.environment_state`` input (state-only input is
  rejected by LeRobot) and a small 1-D UNet; ``scheduler`` picks diffusers' DDPM or DDIM.

:func:`make_batch` builds a random observation batch matching a policy's input features (and language
tokens for the VLA policies), with the dict-of-tensors layout LeRobot's ``select_action`` takes.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from sgac_vla.diffusion.base import lerobot_class

__all__ = [
    "BENCHMARK_PI0_SIZES",
    "TinyGemmaSizes",
    "make_tiny_pi0",
    "make_tiny_pi05",
    "make_tiny_smolvla",
    "make_tiny_diffusion",
    "make_batch",
    "count_parameters",
    "tiny_gemma",
    "write_tiny_smolvlm",
]

IMAGE_KEY = "observation.images.front"
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
TOKENS_KEY = "observation.language.tokens"
TOKEN_MASK_KEY = "observation.language.attention_mask"


@dataclass(frozen=True)
class TinyGemmaSizes:
    """Sizes of a shrunken π0 / π0.5 (PaliGemma VLM + Gemma action expert + SigLIP tower).

    The VLM and the expert attend jointly, so they share ``head_dim``, the number of key/value heads and
    depth.

    Attributes:
        vlm_width: hidden size of the Gemma language model of the VLM.
        expert_width: hidden size of the Gemma action expert.
        depth: transformer layers of both (LeRobot needs them equal).
        num_heads: query heads of both (LeRobot's training path hard-codes 8).
        num_kv_heads: key/value heads of both.
        head_dim: width of one attention head.
        vision_width: hidden size of the SigLIP vision tower.
        vision_depth: SigLIP layers.
        vision_heads: SigLIP attention heads.
        patch_size: SigLIP patch size in pixels (``image_size / patch_size`` image tokens per side).
        vocab_size: language vocabulary (token ids fed to the policy must be smaller).
        mlp_ratio: MLP hidden size as a multiple of the width (Gemma and SigLIP).
    """

    vlm_width: int = 64
    expert_width: int = 32
    depth: int = 2
    num_heads: int = 8
    num_kv_heads: int = 2
    head_dim: int = 8
    vision_width: int = 32
    vision_depth: int = 2
    vision_heads: int = 4
    patch_size: int = 8
    vocab_size: int = 128
    mlp_ratio: int = 2


BENCHMARK_PI0_SIZES = TinyGemmaSizes(
    vlm_width=256,
    expert_width=128,
    depth=4,
    num_heads=8,
    num_kv_heads=2,
    head_dim=32,
    vision_width=128,
    vision_depth=4,
    vision_heads=4,
    patch_size=8,
    vocab_size=2048,
    mlp_ratio=4,
)
"""The ~7 M-parameter π0 the benchmark uses (VLM 256×4, expert 128×4, SigLIP 128×4, vocabulary 2048;
use 64 px images)."""


def count_parameters(module: torch.nn.Module) -> int:
    """Number of parameters of ``module``."""
    return sum(p.numel() for p in module.parameters())


# ------------------------------------------------------------------------------------------- π0 / π0.5
@contextlib.contextmanager
def tiny_gemma(modeling: Any, sizes: TinyGemmaSizes) -> Iterator[None]:
    """Inside, a π0 / π0.5 built from ``modeling`` (``lerobot.policies.pi0.modeling_pi0`` or
    ``...pi05.modeling_pi05``) gets the tiny Gemma / SigLIP ``sizes``: the module's ``get_gemma_config``,
    ``PaliGemmaForConditionalGenerationWithPiGemma`` and ``PiGemmaForCausalLM`` are swapped for shrinking
    versions and restored on exit (the classes built are LeRobot's own)."""
    names = ("get_gemma_config", "PaliGemmaForConditionalGenerationWithPiGemma", "PiGemmaForCausalLM")
    saved = {name: getattr(modeling, name) for name in names}
    vlm_class = saved["PaliGemmaForConditionalGenerationWithPiGemma"]
    expert_class = saved["PiGemmaForCausalLM"]
    gemma_config = modeling.GemmaConfig

    def get_gemma_config(variant: str) -> Any:
        width = sizes.expert_width if variant == "gemma_300m" else sizes.vlm_width
        return gemma_config(
            width=width,
            depth=sizes.depth,
            mlp_dim=sizes.mlp_ratio * width,
            num_heads=sizes.num_heads,
            num_kv_heads=sizes.num_kv_heads,
            head_dim=sizes.head_dim,
        )

    def make_vlm(config: Any) -> Any:
        config._vocab_size = sizes.vocab_size  # noqa: SLF001 - PaliGemma's own field
        config.image_token_index = sizes.vocab_size - 1
        config.text_config.vocab_size = sizes.vocab_size
        vision = config.vision_config
        vision.hidden_size = sizes.vision_width
        vision.intermediate_size = sizes.mlp_ratio * sizes.vision_width
        vision.num_hidden_layers = sizes.vision_depth
        vision.num_attention_heads = sizes.vision_heads
        vision.patch_size = sizes.patch_size
        vision.projection_dim = config.text_config.hidden_size
        config.projection_dim = config.text_config.hidden_size
        return vlm_class(config=config)

    def make_expert(config: Any) -> Any:
        config.vocab_size = sizes.vocab_size
        return expert_class(config=config)

    try:
        modeling.get_gemma_config = get_gemma_config
        modeling.PaliGemmaForConditionalGenerationWithPiGemma = make_vlm
        modeling.PiGemmaForCausalLM = make_expert
        yield
    finally:
        for name, value in saved.items():
            setattr(modeling, name, value)


def _pi_features(image_size: int, state_dim: int, action_dim: int) -> tuple[dict[str, Any], dict[str, Any]]:
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        IMAGE_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
        STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
    }
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs


def _build_pi(
    family: Literal["pi0", "pi05"],
    *,
    sizes: TinyGemmaSizes,
    image_size: int,
    state_dim: int,
    action_dim: int,
    chunk_size: int,
    n_action_steps: int | None,
    num_inference_steps: int,
    device: str | torch.device,
    seed: int,
    config_overrides: dict[str, Any],
) -> Any:
    if family == "pi0":
        from lerobot.policies.pi0 import modeling_pi0 as modeling
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config

        policy_class = modeling.PI0Policy
    else:
        from lerobot.policies.pi05 import modeling_pi05 as modeling
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config

        policy_class = modeling.PI05Policy
    inputs, outputs = _pi_features(image_size, state_dim, action_dim)
    max_dim = max(8, state_dim, action_dim)
    config = Config(
        input_features=inputs,
        output_features=outputs,
        chunk_size=chunk_size,
        n_action_steps=chunk_size if n_action_steps is None else n_action_steps,
        num_inference_steps=num_inference_steps,
        max_state_dim=max_dim,
        max_action_dim=max_dim,
        image_resolution=(image_size, image_size),
        device=str(device),
        dtype=torch.float32,
        **config_overrides,
    )
    torch.manual_seed(seed)
    with tiny_gemma(modeling, sizes):
        policy = policy_class(config)
    return policy.to(device).eval()


def make_tiny_pi0(
    *,
    sizes: TinyGemmaSizes | None = None,
    image_size: int = 32,
    state_dim: int = 6,
    action_dim: int = 6,
    chunk_size: int = 10,
    n_action_steps: int | None = 5,
    num_inference_steps: int = 4,
    device: str | torch.device = "cpu",
    seed: int = 0,
    **config_overrides: Any,
) -> Any:
    """A real LeRobot ``PI0Policy`` with random weights at toy size (~0.2 M parameters by default).

    Args:
        sizes: network sizes (:class:`TinyGemmaSizes`; ``BENCHMARK_PI0_SIZES`` gives the ~7 M-param model).
        image_size: side of the single square camera image ``observation.images.front`` (3, S, S), pixels.
        state_dim: length of ``observation.state``.
        action_dim: length of the ``action`` vector.
        chunk_size: actions per chunk H.
        n_action_steps: actions ``select_action`` executes per chunk (``None``: the whole chunk).
        num_inference_steps: Euler steps of the flow-matching sampler.
        device: where the policy lives (``"cpu"``, ``"cuda"``...).
        seed: torch seed for the random weights.
        **config_overrides: any other ``PI0Config`` field (e.g. ``rtc_config=RTCConfig(...)``).

    Returns:
        The ``PI0Policy`` in eval mode on ``device``.
    """
    return _build_pi(
        "pi0",
        sizes=sizes or TinyGemmaSizes(),
        image_size=image_size,
        state_dim=state_dim,
        action_dim=action_dim,
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
        num_inference_steps=num_inference_steps,
        device=device,
        seed=seed,
        config_overrides=config_overrides,
    )


def make_tiny_pi05(
    *,
    sizes: TinyGemmaSizes | None = None,
    image_size: int = 32,
    state_dim: int = 6,
    action_dim: int = 6,
    chunk_size: int = 10,
    n_action_steps: int | None = 5,
    num_inference_steps: int = 4,
    device: str | torch.device = "cpu",
    seed: int = 0,
    **config_overrides: Any,
) -> Any:
    """A real LeRobot ``PI05Policy`` at toy size; arguments as in :func:`make_tiny_pi0`.

    π0.5 reads the (discretised) state from the language tokens, so the batch needs no separate state for
    the model; ``observation.state`` is still a declared input feature.
    """
    return _build_pi(
        "pi05",
        sizes=sizes or TinyGemmaSizes(),
        image_size=image_size,
        state_dim=state_dim,
        action_dim=action_dim,
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
        num_inference_steps=num_inference_steps,
        device=device,
        seed=seed,
        config_overrides=config_overrides,
    )


# ------------------------------------------------------------------------------------------- SmolVLA
def write_tiny_smolvlm(
    directory: str | Path,
    *,
    text_width: int = 64,
    text_depth: int = 4,
    vision_width: int = 32,
    image_size: int = 32,
    patch_size: int = 8,
    vocab_words: int = 32,
) -> Path:
    """Write a tiny ``SmolVLMConfig`` and ``SmolVLMProcessor`` (word-level tokenizer) into ``directory``.

    SmolVLA loads ``AutoConfig`` and ``AutoProcessor`` from its ``vlm_model_name``; pointing it at this
    directory builds a toy VLM offline (~24 KB on disk; :func:`sgac_vla.local_vlm.write_smolvlm`). The tokenizer
    knows ``vocab_words`` words ``w0 … w{n-1}`` plus the SmolVLM special tokens. Returns the directory.
    """
    from sgac_vla.local_vlm import BASE_TOKENS, SMOLVLM_SPECIAL_TOKENS, write_smolvlm

    path = write_smolvlm(directory, [f"w{i}" for i in range(vocab_words)], text_width=text_width,
                         text_depth=text_depth, vision_width=vision_width, vision_depth=2, image_size=image_size,
                         patch_size=patch_size, vision_heads=2, mlp_ratio=2)
    vocab = len(BASE_TOKENS) + len(SMOLVLM_SPECIAL_TOKENS) + vocab_words
    (path / "sgac_tiny.json").write_text(json.dumps({"vocab": vocab, "image_size": image_size}))
    return path


def make_tiny_smolvla(
    tmp_dir: str | Path,
    *,
    image_size: int = 32,
    state_dim: int = 6,
    action_dim: int = 6,
    chunk_size: int = 10,
    n_action_steps: int | None = 5,
    num_steps: int = 4,
    text_width: int = 64,
    text_depth: int = 4,
    device: str | torch.device = "cpu",
    seed: int = 0,
    **config_overrides: Any,
) -> Any:
    """A real LeRobot ``SmolVLAPolicy`` at toy size (~0.4 M parameters), its VLM described in ``tmp_dir``.

    Args:
        tmp_dir: a writable directory; the tiny SmolVLM config and processor go to ``tmp_dir/smolvlm``.
        image_size: side of the square camera image ``observation.images.front``, pixels.
        state_dim, action_dim: lengths of ``observation.state`` and ``action``.
        chunk_size: actions per chunk H.
        n_action_steps: actions ``select_action`` executes per chunk (``None``: the whole chunk).
        num_steps: Euler steps of the flow-matching sampler.
        text_width, text_depth: hidden size and layers of the SmolVLM language model.
        device: where the policy lives.
        seed: torch seed for the random weights.
        **config_overrides: any other ``SmolVLAConfig`` field (e.g. ``rtc_config``).

    Returns:
        The ``SmolVLAPolicy`` in eval mode on ``device``.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    vlm_dir = write_tiny_smolvlm(
        Path(tmp_dir) / "smolvlm", text_width=text_width, text_depth=text_depth, image_size=image_size
    )
    max_dim = max(8, state_dim, action_dim)
    config = SmolVLAConfig(
        input_features={
            IMAGE_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
            STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        chunk_size=chunk_size,
        n_action_steps=chunk_size if n_action_steps is None else n_action_steps,
        num_steps=num_steps,
        max_state_dim=max_dim,
        max_action_dim=max_dim,
        resize_imgs_with_padding=(image_size, image_size),
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        num_vlm_layers=text_depth,
        device=str(device),
        **config_overrides,
    )
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(config)
    return policy.to(device).eval()


# ------------------------------------------------------------------------------------------- DiffusionPolicy
def make_tiny_diffusion(
    scheduler: Literal["DDIM", "DDPM"] = "DDIM",
    *,
    state_dim: int = 4,
    env_state_dim: int = 6,
    action_dim: int = 3,
    horizon: int = 8,
    n_obs_steps: int = 2,
    n_action_steps: int = 4,
    num_inference_steps: int | None = 5,
    down_dims: tuple[int, ...] = (16, 32),
    clip_sample: bool = True,
    image_size: int | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    **config_overrides: Any,
) -> Any:
    """A real LeRobot ``DiffusionPolicy`` (1-D conditional UNet) with low-dimensional inputs.

    Args:
        scheduler: ``"DDIM"`` or ``"DDPM"`` (diffusers' schedulers, as LeRobot's ``noise_scheduler_type``).
        state_dim: length of ``observation.state``.
        env_state_dim: length of ``observation.environment_state`` (DP rejects state-only input).
        action_dim: length of ``action``.
        horizon: actions the UNet denoises (a multiple of ``2 ** (len(down_dims) - 1)``).
        n_obs_steps: observation window the policy conditions on (LeRobot's default, 2).
        n_action_steps: actions per chunk returned by ``predict_action_chunk`` (≤ horizon − n_obs_steps + 1).
        num_inference_steps: denoising steps at inference (``None``: the 100 training timesteps).
        down_dims: UNet channel widths.
        clip_sample: clip the predicted x₀ to [−1, 1] inside the scheduler step.
        image_size: also a camera ``observation.images.front`` (3, S, S) encoded by a randomly initialised
            ResNet-18 (``None``: no camera).
        device: where the policy lives.
        seed: torch seed for the random weights.
        **config_overrides: any other ``DiffusionConfig`` field.

    Returns:
        The ``DiffusionPolicy`` in eval mode on ``device``.
    """
    if scheduler not in ("DDIM", "DDPM"):
        raise ValueError(f"scheduler must be 'DDIM' or 'DDPM', got {scheduler!r}")
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs = {
        STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        ENV_STATE_KEY: PolicyFeature(type=FeatureType.ENV, shape=(env_state_dim,)),
    }
    if image_size is not None:
        inputs[IMAGE_KEY] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
        config_overrides = {"pretrained_backbone_weights": None, "crop_shape": None, **config_overrides}
    config = DiffusionConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        normalization_mapping={
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "VISUAL": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MIN_MAX,
        },
        horizon=horizon,
        n_obs_steps=n_obs_steps,
        n_action_steps=n_action_steps,
        down_dims=down_dims,
        kernel_size=3,
        n_groups=4,
        diffusion_step_embed_dim=16,
        noise_scheduler_type=scheduler,
        num_inference_steps=num_inference_steps,
        clip_sample=clip_sample,
        device=str(device),
        **config_overrides,
    )
    torch.manual_seed(seed)
    policy = DiffusionPolicy(config)
    return policy.to(device).eval()


# ------------------------------------------------------------------------------------------- batches
def _policy_device(policy: Any) -> torch.device:
    return next(policy.parameters()).device


def make_batch(
    policy: Any,
    batch_size: int = 2,
    *,
    seed: int = 0,
    num_tokens: int = 6,
    device: str | torch.device | None = None,
) -> dict[str, Tensor]:
    """A random single-step observation batch for ``policy`` (any of the builders above).

    Keys are the policy's input features with shapes ``(B, *feature.shape)``: images in [0, 1] (B, 3, S, S),
    states ~ N(0, 1) (B, D). For π0 / π0.5 / SmolVLA also ``observation.language.tokens`` (B, L) int64 and
    ``observation.language.attention_mask`` (B, L) bool, L = ``num_tokens`` (the last token of row 0 is
    padding, so masks matter). Draws come from a private generator seeded with ``seed``: torch's global RNG
    is left untouched.

    Args:
        policy: the LeRobot policy the batch is for.
        batch_size: B.
        seed: seed of the private generator (different seeds give different observations).
        num_tokens: language length L.
        device: where the tensors go (default: the policy's device).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size!r}")
    gen = torch.Generator().manual_seed(seed)
    target = _policy_device(policy) if device is None else torch.device(device)
    batch: dict[str, Tensor] = {}
    for key, feature in policy.config.input_features.items():
        shape = (batch_size, *feature.shape)
        if "image" in key:
            batch[key] = torch.rand(shape, generator=gen)
        else:
            batch[key] = torch.randn(shape, generator=gen)
    if lerobot_class(policy, "velocity") is not None:
        vocab = _language_vocab(policy)
        tokens = torch.randint(4, vocab, (batch_size, num_tokens), generator=gen)
        mask = torch.ones(batch_size, num_tokens, dtype=torch.bool)
        if num_tokens > 1:
            mask[0, -1] = False
        batch[TOKENS_KEY] = tokens
        batch[TOKEN_MASK_KEY] = mask
    return {k: v.to(target) for k, v in batch.items()}


def _language_vocab(policy: Any) -> int:
    """Usable token-id range of a π0-family or SmolVLA policy."""
    model = policy.model
    if hasattr(model, "paligemma_with_expert"):
        embed = model.paligemma_with_expert.paligemma.model.language_model.get_input_embeddings()
        return int(embed.num_embeddings) - 1  # the last id is PaliGemma's image token
    embed = model.vlm_with_expert.get_vlm_model().text_model.get_input_embeddings()
    return int(embed.num_embeddings)
