"""A reference VLA with OpenVLA-OFT's structure, on a tiny transformers decoder with random weights.

OpenVLA-OFT (Kim et al., 2025) decodes a whole action chunk in one forward pass: the prompt is followed by
``K·D`` placeholder action tokens (their input embeddings zeroed) and a stop token; the image patches are
spliced in after ``<BOS>``; the last-layer hidden states at the action slots go through an MLP regression
head (trained with an L1 loss) that outputs the ``(K, D)`` chunk. This module rebuilds that structure so
activation steering can be tested, documented and benchmarked without the 7 B checkpoint:

* :class:`PrismaticCore` — ``vision_backbone`` (patch embedding), ``projector`` (2-layer MLP) and
  ``language_model`` (a transformers ``LlamaForCausalLM``, ``GemmaForCausalLM`` or ``Qwen2ForCausalLM``),
  the same attribute names as OpenVLA's ``PrismaticForConditionalGeneration``, so the decoder blocks sit at
  ``language_model.model.layers``; it builds the multimodal sequence and returns the action hidden states.
* :class:`ReferenceVLA` — the core plus its own ``proprio_projector`` and :class:`L1RegressionActionHead`;
  batched :meth:`ReferenceVLA.predict_action` → ``(B, K, D)`` normalised actions.
* the OFT stand-in for tests, :class:`sgac_vla.testing.oft_standin.OFTStandIn`, adds the real model's
  attribute layout, vocabulary size and ``predict_action`` calling convention (it does not carry the real
  class's name, so nothing can mistake it for OpenVLA-OFT).

Sequence layout (``P`` = patch tokens incl. the proprio token, ``L`` = prompt length incl. ``<BOS>``)::

    [<BOS>] [P patch tokens] [L − 1 prompt tokens] [K·D action placeholders] [<stop>]

and, like OFT, the action head reads the hidden states at positions ``[P + L − 1, P + L − 1 + K·D)``
(:meth:`PrismaticCore.action_positions`): the last prompt token and the first ``K·D − 1`` placeholders, the
one-token shift of a causal LM. Differences from the real model: one 3-channel image stack instead of fused
SigLIP + DINOv2 towers, stock causal attention (OFT patches Llama for bidirectional attention), and random
weights; none of these changes where blocks or action tokens are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn
from transformers import (
    GemmaConfig,
    GemmaForCausalLM,
    LlamaConfig,
    LlamaForCausalLM,
    PretrainedConfig,
    PreTrainedModel,
    Qwen2Config,
    Qwen2ForCausalLM,
)

__all__ = [
    "Backbone",
    "BACKBONES",
    "ReferenceVLAConfig",
    "PatchVisionBackbone",
    "MLPProjector",
    "L1RegressionActionHead",
    "PrismaticCore",
    "ReferenceVLA",
    "reference_inputs",
]

Backbone = Literal["llama", "gemma", "qwen2"]
BACKBONES: dict[str, tuple[type[PretrainedConfig], type[PreTrainedModel]]] = {
    "llama": (LlamaConfig, LlamaForCausalLM),
    "gemma": (GemmaConfig, GemmaForCausalLM),
    "qwen2": (Qwen2Config, Qwen2ForCausalLM),
}

@dataclass(frozen=True)
class ReferenceVLAConfig:
    """Sizes of a reference VLA.

    Attributes:
        backbone: decoder family (``"llama"`` as in OpenVLA, or ``"gemma"`` / ``"qwen2"``).
        hidden_size, num_layers, num_heads, num_kv_heads, intermediate_size, vocab_size: decoder sizes.
        image_size, patch_size: square images of ``image_size`` px cut into ``patch_size`` px patches.
        num_images: images per observation (OFT on LIBERO: 2, third-person + wrist), stacked on channels.
        vision_dim: width of the patch features before the projector.
        proprio_dim: proprioceptive state size (one extra token after the patches); 0 = none.
        action_dim, chunk_size: ``D`` and ``K`` (OFT on LIBERO: 7 and 8).
        stop_token_id, placeholder_token_id: ids appended after the prompt (OFT: 2 and 1).
        empty_token_id: appended to prompts not ending with it (the real model: 29871); None = never.
        max_positions: the decoder's maximum sequence length.
    """

    backbone: Backbone = "llama"
    hidden_size: int = 64
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    intermediate_size: int = 128
    vocab_size: int = 256
    image_size: int = 32
    patch_size: int = 8
    num_images: int = 1
    vision_dim: int = 32
    proprio_dim: int = 8
    action_dim: int = 7
    chunk_size: int = 8
    stop_token_id: int = 2
    placeholder_token_id: int = 1
    empty_token_id: int | None = None
    max_positions: int = 2048

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone={self.backbone!r} is not one of {sorted(BACKBONES)}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}"
            )
        if self.hidden_size % self.num_heads or self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"hidden_size {self.hidden_size}, num_heads {self.num_heads} and num_kv_heads "
                f"{self.num_kv_heads} must divide evenly"
            )

    @property
    def num_action_tokens(self) -> int:
        """``K·D`` placeholder tokens, one per action dimension per chunk step."""
        return self.action_dim * self.chunk_size

    @property
    def num_patches(self) -> int:
        """Tokens spliced in after ``<BOS>``: image patches of every image, plus the proprio token."""
        per_image = (self.image_size // self.patch_size) ** 2
        return self.num_images * per_image + (1 if self.proprio_dim else 0)

    def text_config(self) -> PretrainedConfig:
        """The transformers config of the decoder."""
        config_cls, _ = BACKBONES[self.backbone]
        return config_cls(
            vocab_size=self.vocab_size,
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_layers,
            num_attention_heads=self.num_heads,
            num_key_value_heads=self.num_kv_heads,
            head_dim=self.hidden_size // self.num_heads,
            max_position_embeddings=self.max_positions,
            pad_token_id=0,
            bos_token_id=1,
            eos_token_id=self.stop_token_id,
        )


class PatchVisionBackbone(nn.Module):
    """Patch embedding of ``num_images`` RGB images stacked on channels.

    ``(B, 3·num_images, S, S)`` pixels → ``(B, num_images·(S/p)², vision_dim)`` patch features.
    """

    def __init__(self, config: ReferenceVLAConfig) -> None:
        super().__init__()
        self.num_images = config.num_images
        self.embed_dim = config.vision_dim
        self.featurizer = nn.Conv2d(
            3, config.vision_dim, kernel_size=config.patch_size, stride=config.patch_size
        )

    def forward(self, pixel_values: Tensor) -> Tensor:
        images = torch.split(pixel_values, 3, dim=1)
        if len(images) != self.num_images:
            raise ValueError(
                f"pixel_values has {pixel_values.shape[1]} channels; expected {3 * self.num_images} "
                f"({self.num_images} RGB images)"
            )
        patches = [self.featurizer(image).flatten(2).transpose(1, 2) for image in images]
        return torch.cat(patches, dim=1)


class MLPProjector(nn.Module):
    """``Linear → GELU → Linear``, ``in_dim`` → ``out_dim`` (OpenVLA's projector and proprio projector)."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, out_dim)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(out_dim, out_dim)

    def forward(self, features: Tensor) -> Tensor:
        return self.fc2(self.act_fn1(self.fc1(features)))


class L1RegressionActionHead(nn.Module):
    """OFT's continuous action head: ``(B, K·D, H)`` action hidden states → ``(B, K, D)`` actions.

    The ``D`` hidden states of one chunk step are concatenated (``D·H``) and mapped by
    ``LayerNorm → Linear → GELU → Linear`` to that step's ``D`` action values (normalised to about [-1, 1]).
    """

    def __init__(self, hidden_size: int, action_dim: int, chunk_size: int, width: int | None = None) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.chunk_size = chunk_size
        width = hidden_size if width is None else width
        self.model = nn.Sequential(
            nn.LayerNorm(action_dim * hidden_size),
            nn.Linear(action_dim * hidden_size, width),
            nn.GELU(),
            nn.Linear(width, action_dim),
        )

    def predict_action(self, actions_hidden_states: Tensor) -> Tensor:
        """``(B, K·D, H)`` → ``(B, K, D)``."""
        batch = actions_hidden_states.shape[0]
        grouped = actions_hidden_states.reshape(batch, self.chunk_size, -1)
        return self.model(grouped)

    def forward(self, actions_hidden_states: Tensor) -> Tensor:
        return self.predict_action(actions_hidden_states)


class PrismaticCore(nn.Module):
    """Vision backbone, projector and decoder with OpenVLA's attribute names; builds OFT's input sequence."""

    def __init__(self, config: ReferenceVLAConfig) -> None:
        super().__init__()
        self.vla_config = config
        self.vision_backbone = PatchVisionBackbone(config)
        self.projector = MLPProjector(config.vision_dim, config.hidden_size)
        _, model_cls = BACKBONES[config.backbone]
        self.language_model = model_cls(config.text_config())

    def action_positions(self, prompt_len: int) -> slice:
        """Positions of the action hidden states in the multimodal sequence of a prompt of ``prompt_len``
        tokens (incl. ``<BOS>`` and, for the real model, the appended empty token): what to pass as
        ``positions=`` to steer only the action-token slots."""
        start = self.vla_config.num_patches + prompt_len - 1
        return slice(start, start + self.vla_config.num_action_tokens)

    def _complete_prompt(self, input_ids: Tensor) -> Tensor:
        empty = self.vla_config.empty_token_id
        if empty is None or bool(torch.all(input_ids[:, -1] == empty)):
            return input_ids
        column = torch.full((input_ids.shape[0], 1), empty, dtype=input_ids.dtype, device=input_ids.device)
        return torch.cat([input_ids, column], dim=1)

    def action_hidden_states(
        self,
        input_ids: Tensor,
        pixel_values: Tensor,
        attention_mask: Tensor | None = None,
        proprio: Tensor | None = None,
        proprio_projector: nn.Module | None = None,
    ) -> Tensor:
        """Run the decoder once on ``[<BOS>, patches, prompt, K·D placeholders, <stop>]``.

        Args:
            input_ids: ``(B, L)`` prompt token ids starting with ``<BOS>``.
            pixel_values: ``(B, 3·num_images, S, S)`` images.
            attention_mask: ``(B, L)`` prompt mask (1 = attend); all ones when None.
            proprio: ``(B, proprio_dim)`` state; used with ``proprio_projector``.
            proprio_projector: maps ``proprio`` to one token appended after the patches.

        Returns:
            ``(B, K·D, H)`` last-layer hidden states at :meth:`action_positions`.
        """
        config = self.vla_config
        input_ids = self._complete_prompt(input_ids)
        batch, prompt_len = input_ids.shape
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        elif attention_mask.shape[1] != prompt_len:
            attention_mask = torch.cat([attention_mask, attention_mask.new_ones(batch, 1)], dim=1)
        device = input_ids.device
        suffix = torch.full((batch, config.num_action_tokens + 1), config.placeholder_token_id, device=device)
        suffix[:, -1] = config.stop_token_id
        ids = torch.cat([input_ids, suffix.to(input_ids.dtype)], dim=1)
        mask = torch.cat(
            [attention_mask, attention_mask.new_ones(batch, config.num_action_tokens + 1)], dim=1
        )

        embeddings = self.language_model.get_input_embeddings()(ids)
        is_action = torch.zeros(ids.shape[1], dtype=torch.bool, device=device)
        is_action[prompt_len : prompt_len + config.num_action_tokens] = True
        embeddings = embeddings * ~is_action[None, :, None]  # OFT zeroes the action placeholders' embeddings

        patches = self.projector(self.vision_backbone(pixel_values))
        if proprio is not None and proprio_projector is not None:
            proprio = proprio.to(device=patches.device, dtype=patches.dtype).reshape(batch, -1)
            patches = torch.cat([patches, proprio_projector(proprio)[:, None]], dim=1)
        if patches.shape[1] != config.num_patches:
            raise ValueError(
                f"{patches.shape[1]} patch tokens but the config expects {config.num_patches} "
                "(is proprio given exactly when proprio_dim > 0?)"
            )
        sequence = torch.cat([embeddings[:, :1], patches.to(embeddings.dtype), embeddings[:, 1:]], dim=1)
        sequence_mask = torch.cat([mask[:, :1], mask.new_ones(batch, patches.shape[1]), mask[:, 1:]], dim=1)
        output = self.language_model(
            inputs_embeds=sequence,
            attention_mask=sequence_mask,
            use_cache=False,
            output_hidden_states=True,
            return_dict=True,
        )
        return output.hidden_states[-1][:, self.action_positions(prompt_len)]


class ReferenceVLA(PrismaticCore):
    """OFT-structured VLA that owns its proprio projector and L1 regression head (batched, tensors out).

    Example::

        vla = ReferenceVLA(ReferenceVLAConfig())
        obs = reference_inputs(vla.vla_config, batch=1)
        chunk = vla.predict_action(**obs)                     # (1, K, D)
    """

    def __init__(self, config: ReferenceVLAConfig) -> None:
        super().__init__(config)
        self.proprio_projector = (
            MLPProjector(config.proprio_dim, config.hidden_size) if config.proprio_dim else None
        )
        self.action_head = L1RegressionActionHead(config.hidden_size, config.action_dim, config.chunk_size)

    def forward(
        self,
        input_ids: Tensor,
        pixel_values: Tensor,
        attention_mask: Tensor | None = None,
        proprio: Tensor | None = None,
    ) -> Tensor:
        """``(B, K, D)`` normalised actions (inputs as in :meth:`PrismaticCore.action_hidden_states`)."""
        hidden = self.action_hidden_states(
            input_ids, pixel_values, attention_mask, proprio, self.proprio_projector
        )
        return self.action_head.predict_action(hidden)

    @torch.no_grad()
    def predict_action(
        self,
        input_ids: Tensor,
        pixel_values: Tensor,
        attention_mask: Tensor | None = None,
        proprio: Tensor | None = None,
    ) -> Tensor:
        """One action chunk per row, ``(B, K, D)``, decoded in a single forward pass without gradients."""
        return self.forward(input_ids, pixel_values, attention_mask, proprio)


def reference_inputs(
    config: ReferenceVLAConfig,
    batch: int = 1,
    prompt_len: int = 12,
    seed: int = 0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> dict[str, Tensor]:
    """Random inputs for a reference VLA: ``input_ids`` ``(B, L)`` starting with ``<BOS>`` = 1,
    ``attention_mask`` ``(B, L)`` of ones, ``pixel_values`` ``(B, 3·num_images, S, S)`` and, when the config
    has one, ``proprio`` ``(B, proprio_dim)``. Draws from a private generator seeded with ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    high = min(config.vocab_size, 32000)
    input_ids = torch.randint(3, high, (batch, prompt_len), generator=gen)
    input_ids[:, 0] = 1
    inputs = {
        "input_ids": input_ids,
        "attention_mask": torch.ones(batch, prompt_len, dtype=torch.long),
        "pixel_values": torch.randn(
            batch, 3 * config.num_images, config.image_size, config.image_size, generator=gen
        ),
    }
    if config.proprio_dim:
        inputs["proprio"] = torch.randn(batch, config.proprio_dim, generator=gen)
    return {
        key: value.to(device=device, dtype=dtype) if value.is_floating_point() else value.to(device)
        for key, value in inputs.items()
    }
