"""Row operations on a transformers ``DynamicCache`` (the prefix KV cache of π0 / π0.5 / SmolVLA).

The prefix cache holds, per layer, keys and values of shape ``(B, num_kv_heads, prefix_len, head_dim)``.
Self-guidance stacks the caches of the current and the past observation on the batch dimension so that the
action expert runs once at batch 2B; cached mode keeps the current rows for the next call.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["cache_rows", "concat_caches", "repeat_cache", "cache_signature"]


def _layers(cache: Any) -> list[tuple[Tensor, Tensor, Any]]:
    try:
        layers = list(cache)
    except TypeError as err:
        raise TypeError(f"expected a transformers DynamicCache, got {type(cache).__name__}") from err
    return [(keys, values, extra) for keys, values, extra in layers]


def _build(layers: list[tuple[Tensor, Tensor, Any]]) -> Any:
    from transformers.cache_utils import DynamicCache

    return DynamicCache(tuple(layers))


def cache_rows(cache: Any, stop: int) -> Any:
    """A new cache holding copies of rows ``[0, stop)`` of every layer (shapes ``(stop, H_kv, P, d)``)."""
    return _build([(k[:stop].clone(), v[:stop].clone(), extra) for k, v, extra in _layers(cache)])


def concat_caches(first: Any, second: Any) -> Any:
    """A new cache whose rows are ``first``'s then ``second``'s (same layers, heads, prefix length, head
    size).

    Raises:
        ValueError: the caches differ in depth or in any per-row shape.
    """
    a, b = _layers(first), _layers(second)
    if len(a) != len(b):
        raise ValueError(f"cannot stack KV caches of {len(a)} and {len(b)} layers")
    out = []
    for index, ((ka, va, extra), (kb, vb, _)) in enumerate(zip(a, b, strict=True)):
        if ka.shape[1:] != kb.shape[1:] or va.shape[1:] != vb.shape[1:]:
            raise ValueError(
                f"KV cache layer {index}: per-row shapes differ, {tuple(ka.shape[1:])} vs "
                f"{tuple(kb.shape[1:])}"
            )
        out.append((torch.cat([ka, kb], dim=0), torch.cat([va, vb], dim=0), extra))
    return _build(out)


def repeat_cache(cache: Any) -> Any:
    """The cache stacked on itself: rows ``[r_0 … r_{B−1}, r_0 … r_{B−1}]``."""
    return concat_caches(cache, cache)


def cache_signature(cache: Any) -> tuple[tuple[int, ...], ...]:
    """Per-layer key shapes without the batch dimension (two caches stack iff their signatures match)."""
    return tuple(tuple(k.shape[1:]) + tuple(v.shape[1:]) for k, v, _ in _layers(cache))
