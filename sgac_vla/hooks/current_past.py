"""Stacking the current and the past input into one batch, and taking the current half of an output.

Batched activation steering runs the model once on a batch of ``2B`` rows: rows ``[0, B)`` hold the current
inputs and rows ``[B, 2B)`` the past ones (s_{t−Δt}). :func:`stack_current_past` builds that batch from two
inputs of the same structure (a tensor, a mapping such as ``{"input_ids", "attention_mask", "pixel_values"}``,
or a list/tuple of those); :func:`current_half` and :func:`split_halves` take an output of the ``2B`` batch
apart again (tensors, tuples, dicts, HF ``ModelOutput`` objects, NumPy arrays).

Steering is position-wise (token ``j`` of a current row is steered by token ``j`` of the matching past
row), so the current and past inputs must have the same shapes: same prompt length and padding, same image
size.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["stack_current_past", "current_half", "split_halves"]


def _stack(current: Any, past: Any, where: str) -> Any:
    if isinstance(current, Tensor):
        if not isinstance(past, Tensor):
            raise TypeError(f"{where}: current is a Tensor but past is {type(past).__name__}")
        if current.dim() == 0:
            raise ValueError(f"{where}: cannot stack 0-d tensors along the batch dimension")
        if current.shape != past.shape:
            raise ValueError(
                f"{where}: current shape {tuple(current.shape)} != past shape {tuple(past.shape)}; steering "
                "pairs tokens position by position, so both inputs need the same shape (same prompt length "
                "and padding)"
            )
        if current.dtype != past.dtype or current.device != past.device:
            raise ValueError(
                f"{where}: current is {current.dtype} on {current.device}, "
                f"past is {past.dtype} on {past.device}"
            )
        return torch.cat([current, past], dim=0)
    if isinstance(current, np.ndarray):
        if not isinstance(past, np.ndarray) or current.shape != past.shape:
            raise ValueError(f"{where}: current and past arrays differ ({current.shape} vs {np.shape(past)})")
        return np.concatenate([current, past], axis=0)
    if isinstance(current, Mapping):
        if not isinstance(past, Mapping) or set(current) != set(past):
            past_keys = sorted(past) if isinstance(past, Mapping) else type(past).__name__
            raise ValueError(f"{where}: current keys {sorted(current)} != past keys {past_keys}")
        return {key: _stack(current[key], past[key], f"{where}[{key!r}]") for key in current}
    if isinstance(current, (list, tuple)):
        if not isinstance(past, (list, tuple)) or len(current) != len(past):
            raise ValueError(f"{where}: current and past sequences differ in type or length")
        if current and all(isinstance(v, (str, int, float)) for v in current):
            return [*current, *past]  # per-row metadata (e.g. task strings): rows concatenate
        return type(current)(
            _stack(c, p, f"{where}[{i}]") for i, (c, p) in enumerate(zip(current, past, strict=True))
        )
    if current is None and past is None:
        return None
    if current == past:
        return current  # a shared scalar/flag (e.g. use_cache=False) is the same for both halves
    raise TypeError(f"{where}: cannot stack values of type {type(current).__name__} that differ")


def stack_current_past(current: Any, past: Any) -> Any:
    """One batch of ``2B`` rows: ``current`` rows first, then ``past`` rows, stacked along dim 0.

    Args:
        current: the inputs at time t, a tensor ``(B, ...)``, an array, a mapping or a list/tuple of those;
            attention masks are stacked like any other tensor. Lists of strings/numbers (per-row metadata
            such as task texts) are concatenated; other equal non-tensor values are passed through.
        past: the inputs at time t − Δt, with exactly the same structure and shapes.

    Returns:
        The same structure with every tensor of shape ``(2B, ...)``.

    Raises:
        ValueError / TypeError: structures, keys or shapes differ; the message names the offending entry.
    """
    return _stack(current, past, "input")


def _rows(value: Any) -> int | None:
    if isinstance(value, (Tensor, np.ndarray)) and value.ndim > 0:
        return int(value.shape[0])
    return None


def _take(value: Any, which: int, where: str) -> Any:
    rows = _rows(value)
    if rows is not None:
        if rows % 2:
            raise ValueError(f"{where}: batch of {rows} rows is odd; a current/past batch has 2B rows")
        size = rows // 2
        return value[which * size : (which + 1) * size]
    if isinstance(value, Mapping):
        taken = {key: _take(v, which, f"{where}[{key!r}]") for key, v in value.items()}
        try:
            return type(value)(**taken)  # HF ModelOutput / dataclass-like mappings
        except TypeError:
            return taken
    if isinstance(value, tuple) and hasattr(value, "_fields"):
        return type(value)(
            *(_take(v, which, f"{where}.{name}") for name, v in zip(value._fields, value, strict=True))
        )
    if isinstance(value, (list, tuple)):
        return type(value)(_take(v, which, f"{where}[{i}]") for i, v in enumerate(value))
    return value  # scalars, None, caches: shared by both halves


def current_half(output: Any) -> Any:
    """Rows ``[0, B)`` (the current observation) of every tensor/array in the output of a ``2B`` batch.

    Works on tensors, arrays, tuples/lists, dicts and HF ``ModelOutput`` objects; non-tensor leaves (``None``,
    numbers, KV caches) are returned as they are.

    Raises:
        ValueError: a tensor has an odd number of rows.
    """
    return _take(output, 0, "output")


def split_halves(output: Any) -> tuple[Any, Any]:
    """``(current, past)``: rows ``[0, B)`` and ``[B, 2B)`` of every tensor/array in ``output``.

    Raises:
        ValueError: a tensor has an odd number of rows.
    """
    return _take(output, 0, "output"), _take(output, 1, "output")
