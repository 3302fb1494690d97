"""Finding a model's transformer block stack and choosing which of its blocks to steer.

:func:`find_blocks` walks a fixed list of attribute paths (:data:`BLOCK_PATHS`), first on the model itself and
then under a PEFT wrapper's ``base_model.model.`` prefix, and returns the first non-empty ``nn.ModuleList``
(or ``nn.Sequential``) it finds together with the path that reached it. The paths cover HF decoder-only
models (Llama, Gemma, Qwen2: ``model.layers``), bare decoders (``layers``), OpenVLA / OpenVLA-OFT's
``OpenVLAForActionPrediction`` (``language_model.model.layers``), transformers-5 composite VLMs such as
PaliGemma (``model.language_model.layers``), and the VLM inside LeRobot's π0 / π0.5 and SmolVLA policies.

:func:`select_layers` turns the user's ``layers=`` (an int, negative ints, a sequence, a slice, a ``range`` or
``"all"``) into sorted, distinct, non-negative block indices.

Only torch is imported here: :mod:`sgac_vla.adapters` calls :func:`find_blocks` to decide whether the
activation adapter applies to a model, and that check must not import transformers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

from torch import nn

__all__ = ["BLOCK_PATHS", "PEFT_PREFIX", "BlockStack", "find_blocks", "resolve_blocks", "select_layers"]

BLOCK_PATHS: tuple[str, ...] = (
    "model.layers",  # HF *ForCausalLM (Llama, Gemma, Qwen2, Mistral, ...)
    "layers",  # a bare HF decoder (LlamaModel, GemmaModel, ...)
    "language_model.model.layers",  # OpenVLA / OpenVLA-OFT OpenVLAForActionPrediction
    "language_model.layers",  # composite models whose language_model is a bare decoder
    "model.language_model.layers",  # transformers-5 PaliGemma / LLaVA-style *ForConditionalGeneration
    "model.text_model.layers",  # SmolVLM / Idefics3-style models
    "transformer.h",  # GPT-2 style
    "model.paligemma_with_expert.paligemma.model.language_model.layers",  # LeRobot PI0Policy / PI05Policy
    "model.vlm_with_expert.vlm.model.text_model.layers",  # LeRobot SmolVLAPolicy
)
"""Attribute paths :func:`find_blocks` tries, in order (relative to the model)."""

PEFT_PREFIX = "base_model.model."
"""Where a PEFT ``PeftModel`` keeps the wrapped model (``peft_model.base_model.model``)."""


class BlockStack(NamedTuple):
    """A model's transformer blocks and where they live.

    Attributes:
        path: dotted attribute path from the model to the container (``"blocks="`` when given explicitly).
        blocks: the container; ``blocks[i]`` is block ``T^i``.
    """

    path: str
    blocks: nn.ModuleList | nn.Sequential


def _lookup(model: nn.Module, path: str) -> Any:
    obj: Any = model
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj


def _candidate_paths() -> list[str]:
    return [*BLOCK_PATHS, *(PEFT_PREFIX + path for path in BLOCK_PATHS)]


def find_blocks(model: Any) -> BlockStack:
    """Locate the transformer block stack of ``model``.

    Args:
        model: an ``nn.Module``: an HF decoder or causal LM, an OpenVLA-style VLA, a PEFT-wrapped model,
            or a LeRobot π0 / π0.5 / SmolVLA policy.

    Returns:
        ``(path, blocks)``: the first non-empty ``nn.ModuleList`` / ``nn.Sequential`` found along
        :data:`BLOCK_PATHS` (then the same paths under :data:`PEFT_PREFIX`).

    Raises:
        TypeError: ``model`` is not an ``nn.Module``.
        ValueError: no path leads to a block stack; the message lists every path tried.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"find_blocks needs an nn.Module, got {type(model).__name__}")
    tried = _candidate_paths()
    for path in tried:
        found = _lookup(model, path)
        if isinstance(found, (nn.ModuleList, nn.Sequential)) and len(found) > 0:
            return BlockStack(path, found)
    raise ValueError(
        f"no transformer block stack found in {type(model).__name__}; tried {', '.join(tried)}. "
        "Pass blocks=<the nn.ModuleList of blocks> explicitly."
    )


def resolve_blocks(
    model: Any, blocks: nn.ModuleList | nn.Sequential | Sequence[nn.Module] | None
) -> BlockStack:
    """The block stack to steer: ``blocks`` when given (any sequence of modules), else :func:`find_blocks`.

    Raises:
        TypeError: ``blocks`` is neither a module container nor a sequence of modules.
        ValueError: ``blocks`` is empty, or none was given and none could be found.
    """
    if blocks is None:
        return find_blocks(model)
    if isinstance(blocks, (nn.ModuleList, nn.Sequential)):
        stack = blocks
    elif isinstance(blocks, Sequence) and all(isinstance(b, nn.Module) for b in blocks):
        stack = nn.ModuleList(blocks)
    else:
        raise TypeError(
            f"blocks= must be an nn.ModuleList or a sequence of nn.Module, got {type(blocks).__name__}"
        )
    if len(stack) == 0:
        raise ValueError("blocks= is empty: there is no block to steer")
    return BlockStack("blocks=", stack)


def _as_index(value: Any, num_blocks: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"layer indices must be ints, got {value!r} ({type(value).__name__})")
    if not -num_blocks <= value < num_blocks:
        raise ValueError(
            f"layer {value} is out of range for a stack of {num_blocks} blocks "
            f"(valid: {-num_blocks} .. {num_blocks - 1})"
        )
    return value % num_blocks


def select_layers(
    layers: int | Sequence[int] | slice | range | str | None, num_blocks: int
) -> tuple[int, ...]:
    """Normalise a ``layers=`` selection to sorted, distinct, non-negative block indices.

    Args:
        layers: an int (negative counts from the end), a sequence of ints, a ``slice``, a ``range`` or
            ``"all"``.
        num_blocks: number of blocks in the stack (> 0).

    Raises:
        ValueError: ``layers`` is missing, of another type, empty, has duplicates, or has an index outside
            ``[-num_blocks, num_blocks)``; the message names the value and the block count.
    """
    if layers is None:
        raise ValueError(
            f"activation steering needs layers=: an int, a list of ints, a slice or 'all' "
            f"(the stack has {num_blocks} blocks)"
        )
    if isinstance(layers, str):
        if layers != "all":
            raise ValueError(f"layers={layers!r} is not understood; the only string accepted is 'all'")
        return tuple(range(num_blocks))
    if isinstance(layers, slice):
        chosen = list(range(num_blocks))[layers]
        if not chosen:
            raise ValueError(f"layers={layers!r} selects no block of a stack of {num_blocks} blocks")
        return tuple(chosen)
    if isinstance(layers, int) and not isinstance(layers, bool):
        return (_as_index(layers, num_blocks),)
    if isinstance(layers, (Sequence, range)):
        indices = [_as_index(v, num_blocks) for v in layers]
        if not indices:
            raise ValueError(f"layers={layers!r} is empty (the stack has {num_blocks} blocks)")
        if len(set(indices)) != len(indices):
            raise ValueError(f"layers={layers!r} names a block twice (the stack has {num_blocks} blocks)")
        return tuple(sorted(indices))
    raise ValueError(
        f"layers={layers!r} is not understood: give an int, a list of ints, a slice or 'all' "
        f"(the stack has {num_blocks} blocks)"
    )
