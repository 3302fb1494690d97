"""A SmolVLM backbone described offline: its ``SmolVLMConfig`` and ``SmolVLMProcessor`` with a word-level tokenizer.

SmolVLA builds its VLM from ``AutoConfig`` / ``AutoProcessor`` of its ``vlm_model_name``. Without the model hub, a
folder written by :func:`write_smolvlm` stands in for that name, so a SmolVLA trained from scratch (or a tiny test
model) needs nothing downloaded. The tokenizer is a ``tokenizers`` WordLevel model over the given words, split on
whitespace and punctuation, with ``<pad>`` ``<unk>`` ``<bos>`` ``<eos>`` and SmolVLM's four image tokens
(:data:`SMOLVLM_SPECIAL_TOKENS`) first. The image processor resizes to one ``image_size`` square (no tiling), and the
connector's pixel shuffle merges 2 × 2 patches, so an image is ``(image_size / patch_size)² / 4`` tokens.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

SMOLVLM_SPECIAL_TOKENS: dict[str, str] = {
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "image_token": "<image>",
    "end_of_utterance_token": "<end_of_utterance>",
}
"""SmolVLM's image tokens, by the processor attribute that names each."""

BASE_TOKENS: tuple[str, ...] = ("<pad>", "<unk>", "<bos>", "<eos>")


def write_smolvlm(
    directory: str | Path,
    words: Sequence[str],
    *,
    text_width: int,
    text_depth: int,
    vision_width: int,
    vision_depth: int,
    image_size: int,
    patch_size: int,
    text_heads: int = 4,
    vision_heads: int = 4,
    mlp_ratio: int = 4,
    lowercase: bool = False,
    max_positions: int = 512,
) -> Path:
    """Write a SmolVLM config and processor into ``directory`` (a few tens of KB); returns the folder.

    Args:
        directory: created if missing.
        words: the tokenizer's vocabulary after the special tokens (distinct, none a special token).
        text_width, text_depth: hidden size and layers of the Llama text model (2 key-value heads).
        vision_width, vision_depth: hidden size and layers of the SigLIP vision tower.
        image_size: image side the processor resizes to, pixels; a multiple of ``2 * patch_size``.
        patch_size: SigLIP patch side, pixels.
        text_heads, vision_heads: attention heads (each width divisible by its heads).
        mlp_ratio: feed-forward width over hidden width, both towers.
        lowercase: lower-case text before it is split.
        max_positions: the text model's position limit.
    """
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    if image_size % (2 * patch_size):
        raise ValueError(f"image_size ({image_size}) must be a multiple of 2 × patch_size ({patch_size}): "
                         "SmolVLM's pixel shuffle merges 2 × 2 patches")
    for name, width, heads in (("text", text_width, text_heads), ("vision", vision_width, vision_heads)):
        if width % heads:
            raise ValueError(f"{name}_width ({width}) must be divisible by {name}_heads ({heads})")
    specials = [*BASE_TOKENS, *SMOLVLM_SPECIAL_TOKENS.values()]
    vocab = {token: index for index, token in enumerate([*specials, *words])}
    if len(vocab) != len(specials) + len(words):
        raise ValueError("words must be distinct and must not repeat a special token")
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    if lowercase:
        core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=core, unk_token="<unk>", pad_token="<pad>",
                                        bos_token="<bos>", eos_token="<eos>",
                                        extra_special_tokens=dict(SMOLVLM_SPECIAL_TOKENS))
    config = SmolVLMConfig(
        text_config={
            "model_type": "llama", "hidden_size": text_width, "intermediate_size": mlp_ratio * text_width,
            "num_hidden_layers": text_depth, "num_attention_heads": text_heads, "num_key_value_heads": 2,
            "head_dim": text_width // text_heads, "vocab_size": len(vocab), "max_position_embeddings": max_positions,
            "pad_token_id": vocab["<pad>"],
        },
        vision_config={
            "hidden_size": vision_width, "intermediate_size": mlp_ratio * vision_width,
            "num_hidden_layers": vision_depth, "num_attention_heads": vision_heads,
            "image_size": image_size, "patch_size": patch_size,
        },
        scale_factor=2,
        image_token_id=vocab["<image>"],
        pad_token_id=vocab["<pad>"],
    )
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    config.save_pretrained(path)
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size={"longest_edge": image_size},
                                              max_image_size={"longest_edge": image_size}),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=((image_size // patch_size) ** 2) // 4,
    )
    processor.save_pretrained(path)
    return path
