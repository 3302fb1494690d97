"""Taps: how a steering function reads and rewrites the output of one transformer block.

A *steer function* takes the block's hidden states ``T^i(A^i)`` of shape ``(rows, tokens, hidden)`` and
returns the tensor that should replace them, or ``None`` to leave the output untouched (bit for bit).

``"output"`` (default)
    A forward hook on the block itself. Blocks that return a tensor (transformers-5 decoder layers) or a tuple
    whose first element is the hidden states (older HF layers, many custom blocks) are both handled; the
    rest of a tuple is passed through. The hook is registered with ``prepend=True`` so it runs before any
    other forward hook on the block: hooks registered later — including transformers' own
    ``output_hidden_states`` recorders — see the steered output.

``"residual_mlp"``
    For stacks whose owner never calls the block's ``forward`` and instead runs its submodules directly
    (LeRobot's ``SmolVLMWithExpertModel``: ``o_proj`` → residual → ``post_attention_layernorm`` → ``mlp`` →
    residual, inline). A forward pre-hook on ``post_attention_layernorm`` records the residual stream ``r``
    entering it, and a forward hook on ``mlp`` sees the block output ``T = mlp(·) + r``; when steering it
    returns ``steered − r``, so the caller's residual add produces the steered output (up to one rounding).

:data:`DEFAULT_TAPS` names the stacks that need a tap other than ``"output"``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

from torch import Tensor, nn

from sgac_vla.patching import PatchSet

__all__ = ["TapKind", "SteerFn", "TAP_KINDS", "DEFAULT_TAPS", "default_tap", "install_tap"]

TapKind = Literal["output", "residual_mlp"]
"""How a block's output is read and rewritten: ``output`` (a forward hook on the block) or ``residual_mlp`` (for
owners that run the block's attention and MLP inline and never call ``block.forward``)."""
SteerFn = Callable[[Tensor], Tensor | None]
"""``steer(out) -> new_out | None``: given a block output ``(B, T, C)``, the rewritten output, or ``None`` to leave
it unchanged."""

TAP_KINDS: tuple[str, ...] = ("output", "residual_mlp")
"""The tap kinds :func:`install_tap` knows (:data:`TapKind`)."""

DEFAULT_TAPS: dict[str, TapKind] = {
    # SmolVLMWithExpertModel.forward runs the VLM layers' attention and MLP inline, never layer.forward.
    "model.vlm_with_expert.vlm.model.text_model.layers": "residual_mlp",
}
"""The tap a block-stack path needs when it is not ``output``: block-stack path → :data:`TapKind`
(:func:`default_tap` reads it)."""


def default_tap(path: str) -> TapKind:
    """The tap a block stack found at ``path`` needs (``"output"`` unless listed in :data:`DEFAULT_TAPS`)."""
    return DEFAULT_TAPS.get(path, "output")


def _install_output_tap(block: nn.Module, steer: SteerFn, patches: PatchSet, label: str) -> None:
    def steer_block_output(module: nn.Module, args: tuple[Any, ...], output: Any) -> Any:
        if isinstance(output, Tensor):
            return steer(output)
        if isinstance(output, tuple) and output and isinstance(output[0], Tensor):
            steered = steer(output[0])
            return None if steered is None else (steered, *output[1:])
        raise TypeError(
            f"{label}: block {type(module).__name__} returned {type(output).__name__}; activation steering "
            "needs a Tensor or a tuple whose first element is the hidden states"
        )

    patches.hook(label, block.register_forward_hook(steer_block_output, prepend=True))


def _install_residual_mlp_tap(block: nn.Module, steer: SteerFn, patches: PatchSet, label: str) -> None:
    norm = getattr(block, "post_attention_layernorm", None)
    mlp = getattr(block, "mlp", None)
    if not isinstance(norm, nn.Module) or not isinstance(mlp, nn.Module):
        raise ValueError(
            f"{label}: tap='residual_mlp' needs a block with post_attention_layernorm and mlp submodules; "
            f"{type(block).__name__} has {'no post_attention_layernorm' if norm is None else 'no mlp'}"
        )
    residual: list[Tensor | None] = [None]

    def record_residual(module: nn.Module, args: tuple[Any, ...]) -> None:
        residual[0] = args[0]

    def steer_mlp_output(module: nn.Module, args: tuple[Any, ...], output: Tensor) -> Tensor | None:
        stream, residual[0] = residual[0], None
        if stream is None:
            raise RuntimeError(
                f"{label}: the block's mlp ran without its post_attention_layernorm first; "
                "tap='residual_mlp' does not fit this block"
            )
        block_output = output + stream
        steered = steer(block_output)
        return None if steered is None else steered - stream

    patches.hook(f"{label}.residual", norm.register_forward_pre_hook(record_residual, prepend=True))
    patches.hook(f"{label}.mlp", mlp.register_forward_hook(steer_mlp_output, prepend=True))


def install_tap(kind: str, block: nn.Module, steer: SteerFn, patches: PatchSet, label: str) -> None:
    """Attach ``steer`` to ``block`` with tap ``kind``; every hook is recorded in ``patches`` under ``label``.

    Raises:
        ValueError: unknown ``kind``, or a block that lacks what the tap needs.
    """
    if kind == "output":
        _install_output_tap(block, steer, patches, label)
    elif kind == "residual_mlp":
        _install_residual_mlp_tap(block, steer, patches, label)
    else:
        raise ValueError(f"unknown tap {kind!r}; known taps: {TAP_KINDS}")
