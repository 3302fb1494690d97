"""Token positions activation steering is restricted to: dim 1 of a block output ``(rows, tokens, hidden)``.

``positions`` may be ``None`` (every token), a ``slice`` or ``range`` of token indices, an int, a sequence of
ints, a 1-D integer tensor of indices, or a 1-D boolean mask over the tokens. For OpenVLA-OFT these are the
action-token slots (see ``docs/activation_steering.md``). The sequence length is only known when the block
runs, so :class:`TokenPositions` checks the selection against it then and caches the resolved index per
``(length, device)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["PositionSpec", "TokenPositions"]

PositionSpec = slice | range | int | Sequence[int] | Tensor | None
"""Which tokens (dim 1 of a block output ``(B, T, C)``) to steer: ``None`` = all, a slice or range, one index, a
sequence of indices, an index tensor or a boolean mask of length T (:class:`TokenPositions` resolves it per T)."""


class TokenPositions:
    """A validated ``positions=`` selection.

    Args:
        spec: see the module docstring.

    Raises:
        ValueError: a spec of another type, a non-integer/non-boolean tensor, a tensor that is not 1-D, or an
            empty selection.
    """

    def __init__(self, spec: PositionSpec) -> None:
        self.spec = spec
        self._resolved: dict[tuple[int, torch.device], slice | Tensor] = {}
        if spec is None or isinstance(spec, slice):
            return
        if isinstance(spec, bool):
            raise ValueError(f"positions={spec!r}: give token indices, a slice or a boolean mask, not a bool")
        if isinstance(spec, int):
            self._indices: Tensor = torch.tensor([spec], dtype=torch.long)
            return
        if isinstance(spec, Tensor):
            if spec.dim() != 1 or not (spec.dtype == torch.bool or not spec.is_floating_point()):
                raise ValueError(
                    f"positions tensor must be 1-D integer indices or a 1-D boolean mask, "
                    f"got dtype {spec.dtype} shape {tuple(spec.shape)}"
                )
            self._indices = spec.detach().cpu()
        elif isinstance(spec, (range, Sequence)) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in spec
        ):
            self._indices = torch.tensor(list(spec), dtype=torch.long)
        else:
            raise ValueError(
                f"positions={spec!r} is not understood: give a slice, ints, or an index/mask tensor"
            )
        if self._indices.numel() == 0:
            raise ValueError(f"positions={spec!r} selects no token")

    @property
    def everything(self) -> bool:
        """True when every token is steered (``positions=None``)."""
        return self.spec is None

    def index(self, num_tokens: int, device: torch.device) -> slice | Tensor:
        """The index to apply on dim 1 of a block output with ``num_tokens`` tokens on ``device``.

        Raises:
            ValueError: the selection is empty for this length, or an index/mask does not fit it.
        """
        key = (num_tokens, device)
        if key in self._resolved:
            return self._resolved[key]
        if self.spec is None:
            resolved: slice | Tensor = slice(None)
        elif isinstance(self.spec, slice):
            if not range(num_tokens)[self.spec]:
                raise ValueError(
                    f"positions={self.spec!r} selects no token of a sequence of {num_tokens} tokens"
                )
            resolved = self.spec
        elif self._indices.dtype == torch.bool:
            if self._indices.numel() != num_tokens:
                raise ValueError(
                    f"positions mask has {self._indices.numel()} entries but the sequence has "
                    f"{num_tokens} tokens"
                )
            resolved = self._indices.nonzero().flatten().to(device)
            if resolved.numel() == 0:
                raise ValueError("positions mask selects no token")
        else:
            bad = self._indices[(self._indices < -num_tokens) | (self._indices >= num_tokens)]
            if bad.numel():
                raise ValueError(
                    f"positions {bad.tolist()} are out of range for a sequence of {num_tokens} tokens"
                )
            resolved = self._indices.to(device=device, dtype=torch.long)
        self._resolved[key] = resolved
        return resolved

    def __repr__(self) -> str:
        return f"TokenPositions({self.spec!r})"
