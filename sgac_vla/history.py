"""Observation history: what self-guidance needs to form the past condition s_{t-Δt}.

An :class:`ObservationHistory` records one frame per control step (a dict of tensors with a leading batch
dimension ``B``, as in a LeRobot batch, or a bare tensor) and hands back

* :meth:`frame` -- the single frame recorded ``lag`` steps ago, shape ``(B, ...)``;
* :meth:`window` -- the ``n_obs_steps`` frames ending ``lag`` steps ago, stacked on dim 1,
  shape ``(B, n_obs_steps, ...)`` (what a diffusion policy with an observation window conditions on).

It keeps ``n_obs_steps + delta_t`` frames, so both the current window (lag 0) and the window one guidance
step older (lag ``delta_t``) can always be formed.

**Warm-up rule.** Each batch row counts the frames recorded since its last reset. A request that reaches
further back than a row has frames is clamped to that row's oldest frame (LeRobot fills its observation
queues the same way). Hence, before ``delta_t`` frames of history exist, the past *equals* the current
observation and self-guidance, ``cond + w·(cond − past)``, is exactly the unguided prediction at the first
step of an episode. Rows reset independently (``reset(rows=...)``), so a vectorised batch of episodes can
restart one row without disturbing the others.

Non-tensor entries (e.g. a LeRobot ``"task"`` list of strings) are recorded too and returned from the
lagged frame as they were, without per-row clamping.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["ObservationHistory", "rows_mask"]

_BARE = "__tensor__"


def _as_dict(obs: Mapping[str, Any] | Tensor) -> tuple[dict[str, Any], bool]:
    if isinstance(obs, Tensor):
        return {_BARE: obs}, True
    if isinstance(obs, Mapping):
        return dict(obs), False
    raise TypeError(f"observation must be a Tensor or a mapping of tensors, got {type(obs).__name__}")


def _batch_size(frame: Mapping[str, Any]) -> int:
    sizes = {k: v.shape[0] for k, v in frame.items() if isinstance(v, Tensor) and v.dim() > 0}
    if not sizes:
        raise ValueError("observation has no tensor with a batch dimension")
    distinct = set(sizes.values())
    if len(distinct) != 1:
        raise ValueError(f"observation tensors disagree on the batch size: {sizes}")
    return distinct.pop()


def rows_mask(rows: Sequence[int] | Tensor | None, batch: int | None) -> Tensor:
    """``rows`` (integer indices or a ``(batch,)`` bool mask; ``None``: all) as a ``(batch,)`` bool mask (CPU).

    ``batch=None``: the batch is not known yet (a handle that has seen no call): the rows are still checked, and the
    mask is as long as they need (a mask's own length, or the largest index + 1).

    Raises:
        ValueError: fractional (or complex) values, a mask of another shape, or indices out of range.
    """
    if batch is None:
        idx = torch.as_tensor([] if rows is None else rows)
        integral = not (idx.dtype == torch.bool or idx.is_floating_point() or idx.is_complex())
        batch = int(idx.max()) + 1 if integral and idx.numel() else idx.numel() if not integral else 0
    mask = torch.zeros(batch, dtype=torch.bool)
    if rows is None:
        mask[:] = True
        return mask
    idx = torch.as_tensor(rows)
    if idx.dtype == torch.bool:
        if idx.shape != (batch,):
            raise ValueError(f"row mask has shape {tuple(idx.shape)}, expected ({batch},)")
        return idx.clone().cpu()
    if idx.is_floating_point() or idx.is_complex():
        raise ValueError(f"rows must be integer row indices or a ({batch},) bool mask, got {rows!r}")
    idx = idx.long().flatten()
    if idx.numel() and (idx.min() < 0 or idx.max() >= batch):
        raise ValueError(f"rows {idx.tolist()} out of range for batch size {batch}")
    mask[idx] = True
    return mask


class ObservationHistory:
    """Ring buffer of observation frames with per-row episode starts.

    Args:
        n_obs_steps: observation window length the policy conditions on (1 for π0/SmolVLA, 2 for DP).
        delta_t: guidance lag Δt in control steps (≥ 1); the past condition is the window ending Δt steps ago.
        capacity: frames kept; defaults to ``n_obs_steps + delta_t``. Larger values allow larger lags.
    """

    def __init__(self, n_obs_steps: int = 1, delta_t: int = 1, capacity: int | None = None) -> None:
        if not isinstance(n_obs_steps, int) or n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be an int >= 1, got {n_obs_steps!r}")
        if not isinstance(delta_t, int) or delta_t < 1:
            raise ValueError(f"delta_t must be an int >= 1, got {delta_t!r}")
        need = n_obs_steps + delta_t
        capacity = need if capacity is None else capacity
        if capacity < need:
            raise ValueError(f"capacity {capacity} < n_obs_steps + delta_t = {need}")
        self.n_obs_steps = n_obs_steps
        self.delta_t = delta_t
        self.capacity = capacity
        self._frames: deque[dict[str, Any]] = deque(maxlen=capacity)
        self._count: Tensor | None = None  # (B,) frames recorded per row since its reset
        self._bare = False
        self._signature: dict[str, tuple[Any, ...]] | None = None

    # ------------------------------------------------------------------ recording
    def push(self, obs: Mapping[str, Any] | Tensor) -> None:
        """Record the observation of the current step (shapes ``(B, ...)``; keys must match earlier frames)."""
        frame, bare = _as_dict(obs)
        batch = _batch_size(frame)
        signature = {
            k: (tuple(v.shape), v.dtype) if isinstance(v, Tensor) else ("non-tensor",) for k, v in frame.items()
        }
        if self._signature is not None and self._frames:
            if set(signature) != set(self._signature):
                missing = sorted(set(self._signature) - set(signature))
                extra = sorted(set(signature) - set(self._signature))
                raise ValueError(
                    f"observation keys differ from the recorded past: missing {missing}, unexpected {extra}; "
                    "call reset() between episodes with different inputs"
                )
            for k, sig in signature.items():
                if sig != self._signature[k]:
                    raise ValueError(
                        f"observation {k!r} has shape/dtype {sig} but the recorded past has {self._signature[k]}; "
                        "call reset() between episodes with different inputs"
                    )
        else:
            self._bare = bare
        self._signature = signature
        stored = {k: (v.detach() if isinstance(v, Tensor) else v) for k, v in frame.items()}
        self._frames.append(stored)
        if self._count is None or self._count.shape[0] != batch:
            self._count = torch.zeros(batch, dtype=torch.long)
        self._count = torch.clamp(self._count + 1, max=self.capacity)

    def reset(self, rows: Sequence[int] | Tensor | None = None) -> None:
        """Forget the history of all rows, or only of ``rows`` (indices or a boolean mask of shape ``(B,)``)."""
        if rows is None or self._count is None:
            self._frames.clear()
            self._count = None
            self._signature = None
            return
        # The row's newest frame becomes its first: the next push starts the row at count 1.
        self._count[rows_mask(rows, self._count.shape[0])] = 0

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return len(self._frames)

    @property
    def batch(self) -> int | None:
        """Rows of the recorded frames (``None`` before the first push / after a full reset)."""
        return None if self._count is None else int(self._count.shape[0])

    def rows_with_past(self, lag: int | None = None) -> Tensor:
        """``(B,)`` bool: rows with a genuine frame ``lag`` (default Δt) steps back (empty before any push)."""
        lag = self.delta_t if lag is None else lag
        return torch.zeros(0, dtype=torch.bool) if self._count is None else self._count > lag

    def has_past(self, lag: int | None = None) -> bool:
        """True when every row has a genuine frame ``lag`` (default Δt) steps back (no warm-up clamping)."""
        return self._count is not None and bool(self.rows_with_past(lag).all())

    def _check_lag(self, lag: int, span: int) -> None:
        if not self._frames:
            raise RuntimeError("history is empty: push() an observation first")
        if lag < 0 or lag + span > self.capacity:
            raise ValueError(f"lag {lag} with window {span} exceeds the history capacity {self.capacity}")

    def _gather(self, offsets: Sequence[int]) -> dict[str, Any]:
        """Frames at ``offsets`` steps back (0 = newest) per row, clamped to each row's oldest frame."""
        assert self._count is not None
        n = len(self._frames)
        frames = list(self._frames)
        oldest = torch.clamp(self._count - 1, min=0)  # (B,) max offset per row
        out: dict[str, Any] = {}
        for key, newest in frames[-1].items():
            if not isinstance(newest, Tensor):
                out[key] = [frames[n - 1 - min(o, n - 1)][key] for o in offsets]
                continue
            stack = torch.stack([f[key] for f in frames], dim=1)  # (B, n, ...) oldest → newest
            picked = []
            for o in offsets:
                off = torch.minimum(torch.full_like(oldest, o), oldest)
                pos = (n - 1 - off).to(stack.device)
                index = pos.view(-1, *([1] * (stack.dim() - 1))).expand(-1, 1, *stack.shape[2:])
                picked.append(torch.gather(stack, 1, index).squeeze(1))
            out[key] = picked
        return out

    def frame(self, lag: int = 0) -> Mapping[str, Any] | Tensor:
        """The frame recorded ``lag`` steps ago, per row clamped to its oldest frame; shapes ``(B, ...)``."""
        self._check_lag(lag, 1)
        got = {k: v[0] for k, v in self._gather([lag]).items()}
        return got[_BARE] if self._bare else got

    def past(self) -> Mapping[str, Any] | Tensor:
        """The single frame Δt steps ago: s_{t−Δt} for policies with ``n_obs_steps == 1``."""
        return self.frame(self.delta_t)

    def window(self, lag: int = 0) -> Mapping[str, Any] | Tensor:
        """``n_obs_steps`` frames ending ``lag`` steps ago, oldest first, stacked: ``(B, n_obs_steps, ...)``."""
        self._check_lag(lag, self.n_obs_steps)
        offsets = [lag + self.n_obs_steps - 1 - j for j in range(self.n_obs_steps)]
        got: dict[str, Any] = {}
        for k, v in self._gather(offsets).items():
            got[k] = torch.stack(v, dim=1) if isinstance(v[0], Tensor) else v
        return got[_BARE] if self._bare else got
