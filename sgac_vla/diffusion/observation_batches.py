"""Observation batches for one guided pass: snapshots, stacking [current; negative] and row tiling.

A LeRobot observation batch is a dict whose tensors share a leading batch dimension ``B`` (images
(B, 3, S, S), state (B, D), language tokens (B, L), ...); non-tensor entries (a ``"task"`` list of B strings)
travel alongside. Self-guidance evaluates the policy once on the 2B batch ``[current; negative]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

__all__ = [
    "NOT_RECORDED",
    "IMAGES_KEY",
    "batch_size",
    "snapshot",
    "stack_rows",
    "repeat_rows",
    "signature",
    "tile_rows",
    "stack_cameras",
]

NOT_RECORDED = frozenset({"action", "action_is_pad"})
"""Batch keys that are not part of the observation (training targets in offline batches)."""


def batch_size(batch: Mapping[str, Any]) -> int:
    """The leading dimension ``B`` shared by the batch's tensors.

    Raises:
        ValueError: no tensor with a batch dimension, or tensors disagree on ``B``.
    """
    if not isinstance(batch, Mapping):
        raise TypeError(f"expected an observation dict, got {type(batch).__name__}")
    sizes = {k: v.shape[0] for k, v in batch.items() if isinstance(v, Tensor) and v.dim() > 0}
    if not sizes:
        raise ValueError(f"observation batch has no tensor with a batch dimension (keys {sorted(batch)})")
    if len(set(sizes.values())) != 1:
        raise ValueError(f"observation tensors disagree on the batch size: {sizes}")
    return next(iter(sizes.values()))


def snapshot(batch: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of the observation part of ``batch`` (tensors cloned, lists copied, targets dropped)."""
    out: dict[str, Any] = {}
    for key, value in batch.items():
        if key in NOT_RECORDED:
            continue
        if isinstance(value, Tensor):
            out[key] = value.detach().clone()
        elif isinstance(value, list):
            out[key] = list(value)
        else:
            out[key] = value
    return out


def signature(batch: Mapping[str, Any]) -> dict[str, tuple[Any, ...]]:
    """Shape, dtype and device of every tensor in ``batch`` (what must agree for two batches to stack)."""
    return {
        k: (tuple(v.shape), v.dtype, v.device)
        for k, v in batch.items()
        if isinstance(v, Tensor) and k not in NOT_RECORDED
    }


def repeat_rows(value: Any, times: int = 2) -> Any:
    """A tensor (B, ...) repeated block-wise on dim 0 → (times·B, ...); lists repeat the same way."""
    if isinstance(value, Tensor):
        return torch.cat([value] * times, dim=0)
    if isinstance(value, list):
        return value * times
    return value


def tile_rows(batch: Mapping[str, Any], rows: int) -> dict[str, Any]:
    """``batch`` (b rows) repeated block-wise to ``rows`` rows (a multiple of b), as :func:`repeat_rows` does.

    Used when a caller samples several chunks per observation in one call (BID: N copies of each row, sample
    major) while the recorded history holds one row per environment.

    Raises:
        ValueError: ``rows`` is not a multiple of the batch size.
    """
    have = batch_size(batch)
    if rows == have:
        return dict(batch)
    if rows % have:
        raise ValueError(f"a call with {rows} rows cannot use a recorded past of {have} rows")
    return {k: repeat_rows(v, rows // have) for k, v in batch.items()}


def stack_rows(current: Mapping[str, Any], negative: Mapping[str, Any]) -> dict[str, Any]:
    """The 2B batch ``[current; negative]``, key by key.

    Keys of ``current`` missing from ``negative`` (e.g. a training target) are repeated from ``current``.
    Tensors are moved to the device of ``current``'s entry.

    Raises:
        ValueError: an entry's per-row shape differs between the two batches (the message names the key).
    """
    out: dict[str, Any] = {}
    for key, value in current.items():
        if key not in negative:
            out[key] = repeat_rows(value)
            continue
        other = negative[key]
        if isinstance(value, Tensor):
            if not isinstance(other, Tensor) or other.shape != value.shape:
                got = tuple(other.shape) if isinstance(other, Tensor) else type(other).__name__
                raise ValueError(
                    f"observation {key!r}: current has shape {tuple(value.shape)} but the negative "
                    f"branch has {got}"
                )
            out[key] = torch.cat([value, other.to(device=value.device, dtype=value.dtype)], dim=0)
        elif isinstance(value, list) and isinstance(other, list):
            out[key] = value + other
        else:
            out[key] = value
    return out


IMAGES_KEY = "observation.images"
"""DiffusionPolicy's key for all cameras stacked."""


def stack_cameras(batch: Mapping[str, Any], image_keys: list[str], *, windowed: bool = False) -> dict[str, Any]:
    """``batch`` plus DiffusionPolicy's camera stack under :data:`IMAGES_KEY` (as its ``select_action`` builds it).

    Per-camera images (B, 3, S, S) stack to (B, N_cam, 3, S, S); with ``windowed``, observation windows
    (B, T, 3, S, S) stack to (B, T, N_cam, 3, S, S) (a single frame (B, 3, S, S) counts as T = 1). No
    ``image_keys``: ``batch`` unchanged (a copy).
    """
    out = dict(batch)
    if image_keys:
        frames = [out[k].unsqueeze(1) if windowed and out[k].dim() == 4 else out[k] for k in image_keys]
        out[IMAGES_KEY] = torch.stack(frames, dim=-4)
    return out
