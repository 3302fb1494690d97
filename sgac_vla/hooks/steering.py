"""Activation-steering self-guidance: at chosen transformer blocks ``T^i``,

    A^{i+1}_t ← T^i(A^i_t) + w·(T^i(A^i_t) − T^i(A^i_{t−1}))

(the paper's OpenVLA-OFT variant of SG: guidance in feature space instead of in the denoiser's output). The
combination is :func:`sgac_vla.guidance.guide`, so ``w = 0`` leaves every block output untouched, bit for bit.

Two ways to get the past activation ``T^i(A^i_{t−1})``:

``mode="batched"`` (the paper's form)
    The caller runs the model on ``2B`` rows stacking the current inputs (rows ``[0, B)``) and the past inputs
    (rows ``[B, 2B)``; see :func:`sgac_vla.hooks.current_past.stack_current_past`). At every chosen block the
    current rows become ``out_c + w·(out_c − out_p)``; the past rows are left as they are, so they carry the
    plain, unsteered model on the past input through the whole stack. Take the current half of the result
    with :func:`sgac_vla.hooks.current_past.current_half`. Cost: one forward at batch ``2B``.

``mode="cached"`` (the default; batch-1 cost)
    Each call stores the chosen blocks' outputs *before* steering, and the call ``delta_t`` calls later uses
    them as the past activation. One forward at batch ``B``, plus a copy of the steered tokens per chosen
    block. The first call of an episode (after creation or :meth:`~sgac_vla.handle.GuidanceHandle.reset`),
    and any block whose output shape, dtype or device differs from the stored one, is exactly unsteered; the
    handle's trace says which and why. ``reset(rows=[...])`` restarts some rows of a batch only (N robots or
    environments sharing one model): each of those rows takes its own present as its past on its next call
    (unsteered, up to the tap's one rounding) and reaches no further back than that call afterwards, while the
    other rows keep their past.

    *One chosen block*: the input of the block, ``A^i_{t−1}``, is computed by unsteered blocks in both modes,
    so cached mode at call t equals batched mode at call t whose past rows hold call t−1's input.
    *Several chosen blocks* ``i < j``: block ``i`` still matches batched mode, but the stored output of block
    ``j`` was computed from call t−1's *steered* activations (steered at ``i``, and at ``j``'s lower chosen
    blocks), whereas batched mode's past rows are never steered. Cached mode is therefore batched mode in
    which the past rows are themselves steered by their own past: exactly the activations the previous call
    produced (tested in ``tests/test_hooks_steering.py``).

A *call* is one pass through the lowest chosen block: its hook opens a trace entry and the higher blocks
of the same pass add to it. A model that runs the stack several times per prediction (e.g. a diffusion
head re-running the LLM every denoising step) therefore advances the cache every pass.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

import torch
from torch import Tensor, nn

from sgac_vla.guidance import NEGATIVES, NegativeBranch, PastObservation, check_negative, guide
from sgac_vla.handle import GuidanceHandle, GuidanceTrace
from sgac_vla.history import rows_mask
from sgac_vla.hooks.blocks import BlockStack, resolve_blocks, select_layers
from sgac_vla.hooks.positions import PositionSpec, TokenPositions
from sgac_vla.hooks.taps import TAP_KINDS, default_tap, install_tap
from sgac_vla.patching import PatchSet

__all__ = ["SteeringMode", "MODES", "ActivationSteeringHandle", "apply_activation_steering"]

SteeringMode = Literal["batched", "cached"]
"""The type of ``mode=``: ``batched`` (the caller stacks [current; past] into 2B rows) or ``cached`` (one B forward,
the previous call's block outputs stored and used as the past)."""
MODES: tuple[str, ...] = ("batched", "cached")
"""The activation-steering modes (:data:`SteeringMode`); ``cached`` is the default."""

_handle_ids = itertools.count()


@dataclass(frozen=True)
class _StoredOutput:
    """A block's pre-steering output from one call: the steered tokens only, plus the full output's layout."""

    call: int
    shape: torch.Size
    dtype: torch.dtype
    device: torch.device
    tokens: Tensor


class ActivationSteeringHandle(GuidanceHandle):
    """Handle of an activation-steering installation (see the module docstring).

    Attributes:
        stack: where the steered blocks live (``stack.path``, ``stack.blocks``).
        layers: indices of the steered blocks, ascending.
        mode: ``"batched"`` or ``"cached"``.
        positions: the token selection steered at each block.
        delta_t: cached mode's lag in calls.
        tap: how block outputs are read and rewritten (:mod:`sgac_vla.hooks.taps`).
        trace: one :class:`~sgac_vla.handle.GuidanceTrace` per call: ``call`` (index since reset),
            ``path`` (the mode), ``rows`` (batch rows seen), ``guided`` (some block was steered), ``layers``
            (blocks actually steered) and ``reason`` (why a chosen block was not steered: ``"w=0"``,
            ``"first call of the episode"``, ``"shape changed: ..."``, ``"the previous call raised ..."``;
            else None).
    """

    method = "activation"

    def __init__(
        self,
        model: Any,
        patches: PatchSet,
        w: float,
        *,
        stack: BlockStack,
        layers: tuple[int, ...],
        mode: SteeringMode,
        positions: TokenPositions,
        delta_t: int,
        tap: str,
    ) -> None:
        super().__init__(model, patches, w)
        self.stack = stack
        self.layers = layers
        self.mode = mode
        self.positions = positions
        self.delta_t = delta_t
        self.tap = tap
        self.name = f"activation-steering#{next(_handle_ids)}"
        self._first_layer = layers[0]
        self._call = -1
        self._entry: GuidanceTrace | None = None
        self._seen: set[int] = set()  # chosen blocks the current call has passed
        # one more than Δt: a call that raised mid-stack is dropped without losing the past the next call needs
        self._stored: dict[int, deque[_StoredOutput]] = {i: deque(maxlen=delta_t + 1) for i in layers}
        self._row_start: dict[int, int] = {}  # row -> its first call after reset(rows=...) (cached mode)
        self._rows_seen: int | None = None  # batch rows of the last call

    # -------------------------------------------------------------- introspection
    @property
    def hook_labels(self) -> list[str]:
        """Names of the hooks this handle installed (empty after :meth:`remove`)."""
        return [label for label in self.patches.labels if label.startswith(f"{self.name}:")]

    def label(self, layer: int) -> str:
        """Name of the hook(s) on block ``layer``."""
        return f"{self.name}:{self.stack.path}[{layer}]"

    def reset(self, rows: Sequence[int] | Tensor | None = None) -> None:
        """Start a new episode for all rows (``None``: the next call is unsteered; clears the trace), or only for
        ``rows`` (indices or a bool mask over the last call's rows). In cached mode those rows' next call takes its
        own present as its past, so they get exactly the unsteered output while the other rows stay steered, and a
        later call reaches no further back than the row's restart (Δt > 1). Batched mode keeps no past: the caller
        stacks each row's own past, so there is nothing to forget.

        Raises:
            ValueError: ``rows`` fractional, negative or out of range of the last call's batch, or a mask of another
                shape.
        """
        if rows is None:
            super().reset()
            return
        mask = rows_mask(rows, self._rows_seen)  # no call yet (None): nothing to forget, the rows are still checked
        for row in mask.nonzero().flatten().tolist():
            self._row_start[int(row)] = self._call + 1

    def _reset(self) -> None:
        self._call = -1
        self._entry = None
        self._seen = set()
        self._row_start.clear()
        self._rows_seen = None
        for stored in self._stored.values():
            stored.clear()

    # -------------------------------------------------------------- per-call bookkeeping
    def _open_call(self, layer: int, rows: int) -> GuidanceTrace:
        if layer == self._first_layer or self._entry is None:
            self._drop_incomplete_call()
            self._call += 1
            self._seen = set()
            self._entry = self.record(
                GuidanceTrace(call=self._call, rows=rows, w=self._w, path=self.mode, guided=False)
            )
        self._seen.add(layer)
        return self._entry

    def _drop_incomplete_call(self) -> None:
        """A pass that stopped before its last chosen block (the forward raised mid-stack) never happened:
        its stored outputs are dropped and its index reused, so every block's past stays the same call."""
        if self._entry is None or self._seen == set(self.layers):
            return
        missing = sorted(set(self.layers) - self._seen)
        for stored in self._stored.values():
            while stored and stored[-1].call == self._call:
                stored.pop()
        self._entry.guided, self._entry.layers = False, []
        self._entry.reason = f"the call raised before block(s) {missing}; its activations were discarded"
        self._call -= 1

    @staticmethod
    def _not_steered(entry: GuidanceTrace, reason: str) -> None:
        if entry.reason is None:
            entry.reason = reason

    @staticmethod
    def _steered(entry: GuidanceTrace, layer: int) -> None:
        entry.guided = True
        entry.layers.append(layer)

    # -------------------------------------------------------------- steering
    def _steer_output(self, layer: int, hidden: Tensor) -> Tensor | None:
        """New hidden states ``(rows, tokens, hidden)`` for block ``layer``, or None to keep them."""
        if hidden.dim() < 2:
            raise ValueError(
                f"{self.label(layer)}: block output has shape {tuple(hidden.shape)}; "
                "expected (rows, tokens, hidden)"
            )
        if self.mode == "batched":
            return self._steer_batched(layer, hidden)
        return self._steer_cached(layer, hidden)

    def _steer_batched(self, layer: int, hidden: Tensor) -> Tensor | None:
        rows = hidden.shape[0]
        if rows % 2:
            raise ValueError(
                f"{self.label(layer)}: batched activation steering needs 2B rows (current rows, then past "
                f"rows), got an odd batch of {rows} rows; stack inputs with "
                "sgac_vla.hooks.current_past.stack_current_past"
            )
        entry = self._open_call(layer, rows)
        if self._w == 0:
            self._not_steered(entry, "w=0")
            return None
        half = rows // 2
        index = self.positions.index(hidden.shape[1], hidden.device)
        self._steered(entry, layer)
        if self.positions.everything:
            current, past = hidden[:half], hidden[half:]
            return torch.cat([guide(current, past, self._w), past], dim=0)
        steered = hidden.clone()
        steered[:half, index] = guide(hidden[:half, index], hidden[half:, index], self._w)
        return steered

    def _restarted_past(self, layer: int, past: Tensor, target: int) -> Tensor:
        """``past`` with the rows restarted after call ``target`` taken from their own restart (their own present
        on the call they restart at)."""
        late = {row: start for row, start in self._row_start.items() if start > target and row < past.shape[0]}
        if not late:
            return past
        out = past.clone()
        for row, start in late.items():
            source = next(s for s in self._stored[layer] if s.call == min(start, self._call))
            out[row] = source.tokens[row]
        return out

    def _steer_cached(self, layer: int, hidden: Tensor) -> Tensor | None:
        entry = self._open_call(layer, hidden.shape[0])
        self._rows_seen = int(hidden.shape[0])
        index = self.positions.index(hidden.shape[1], hidden.device)
        tokens = hidden if self.positions.everything else hidden[:, index]
        stored = self._stored[layer]
        target = max(self._call - self.delta_t, 0)
        if layer == self._first_layer:  # restarts that reach no further back than Δt are plain past now
            self._row_start = {r: s for r, s in self._row_start.items() if s > target}
        past = next((s for s in stored if s.call == target), None)
        stored.append(
            _StoredOutput(self._call, hidden.shape, hidden.dtype, hidden.device, tokens.detach().clone())
        )
        if self._call == 0:
            self._not_steered(entry, "first call of the episode")
            return None
        if past is None:
            self._not_steered(entry, f"block {layer} has no stored output from call {target}")
            return None
        if (past.shape, past.dtype, past.device) != (hidden.shape, hidden.dtype, hidden.device):
            self._not_steered(
                entry,
                f"shape changed at block {layer}: {tuple(past.shape)} {past.dtype} {past.device} -> "
                f"{tuple(hidden.shape)} {hidden.dtype} {hidden.device}",
            )
            return None
        if self._w == 0:
            self._not_steered(entry, "w=0")
            return None
        self._steered(entry, layer)
        past_tokens = self._restarted_past(layer, past.tokens, target)
        if self.positions.everything:
            return guide(hidden, past_tokens, self._w)
        steered = hidden.clone()
        steered[:, index] = guide(tokens, past_tokens, self._w)
        return steered

    def __repr__(self) -> str:
        state = "active" if self.active else "removed"
        return (
            f"{type(self).__name__}({self.name}, mode={self.mode!r}, w={self._w}, layers={list(self.layers)} "
            f"of {self.stack.path} ({len(self.stack.blocks)} blocks), positions={self.positions.spec!r}, "
            f"{state})"
        )


def _check_negative(negative: str | NegativeBranch, delta_t: int | None) -> int:
    """The lag Δt; activation steering's negative is the block's own past activation, so only the ``past``
    branch applies: another registered branch (another observation, timestep or model) has no activation to
    steer against."""
    if isinstance(negative, PastObservation):
        if delta_t is not None and delta_t != negative.delta_t:
            raise ValueError(f"delta_t={delta_t} contradicts negative={negative!r}")
        return negative.delta_t
    if negative == "past":
        return 1 if delta_t is None else PastObservation(delta_t=delta_t).delta_t
    if isinstance(negative, str):
        if negative not in NEGATIVES:
            raise ValueError(f"unknown negative branch {negative!r}; registered: {sorted(NEGATIVES)}")
        name, kind = negative, getattr(NEGATIVES[negative], "kind", "")
    else:
        name, kind = check_negative(negative).name, negative.kind
    raise ValueError(
        "activation steering's negative is the block's past activation, so it takes negative='past' only; "
        f"negative {name!r} (kind {kind!r}) cannot apply: use velocity or epsilon guidance"
    )


def apply_activation_steering(
    model: nn.Module,
    *,
    w: float,
    layers: int | Sequence[int] | slice | range | str | None,
    mode: str = "cached",
    positions: PositionSpec = None,
    blocks: nn.ModuleList | nn.Sequential | Sequence[nn.Module] | None = None,
    negative: str | NegativeBranch = "past",
    delta_t: int | None = None,
    tap: str | None = None,
) -> ActivationSteeringHandle:
    """Install activation-steering self-guidance on ``model``'s transformer blocks.

    Args:
        model: a module holding a block stack (see :func:`sgac_vla.hooks.blocks.find_blocks`), or any module
            when ``blocks`` is given.
        w: guidance weight, finite and ≥ 0 (``0``: outputs bit-identical to the plain model).
        layers: which blocks to steer: an int, negative ints, a list, a slice, a range or ``"all"``.
        mode: ``"cached"`` (default; batch-1 cost, the previous call's activations are the past) or
            ``"batched"`` (the caller stacks current and past inputs into ``2B`` rows). Cached is the default
            because it is correct for any call; batched mode would silently pair rows of an even batch that
            was not stacked as ``[current; past]``.
        positions: token positions (dim 1) to steer; ``None`` steers every token. For OpenVLA-OFT pass the
            action-token slots.
        blocks: the block container to use instead of discovery.
        negative: must be ``"past"`` (or a :class:`~sgac_vla.guidance.PastObservation`).
        delta_t: cached mode's lag in calls (default 1); in batched mode the stacked past rows set the lag.
        tap: ``"output"`` or ``"residual_mlp"`` (see :mod:`sgac_vla.hooks.taps`); by default chosen from the
            stack's path.

    Returns:
        An :class:`ActivationSteeringHandle`; ``remove()`` (or leaving its ``with`` block, also by an
        exception) removes exactly its own hooks.

    Raises:
        ValueError: bad ``w``, ``mode``, ``layers``, ``positions``, ``negative``, ``delta_t`` or ``tap``,
            or no block stack found (the message lists the paths tried).
        TypeError: ``blocks`` is not a module container, or ``model`` is not an ``nn.Module``.
    """
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is not one of {MODES}")
    lag = _check_negative(negative, delta_t)
    if mode == "batched" and lag != 1:
        raise ValueError(
            f"delta_t={lag} applies to mode='cached'; in batched mode the past rows you stack decide the lag"
        )
    stack = resolve_blocks(model, blocks)
    chosen = select_layers(layers, len(stack.blocks))
    tap_kind = default_tap(stack.path) if tap is None else tap
    if tap_kind not in TAP_KINDS:
        raise ValueError(f"tap={tap_kind!r} is not one of {TAP_KINDS}")
    token_positions = TokenPositions(positions)
    patches = PatchSet(f"activation-steering:{stack.path}")
    handle = ActivationSteeringHandle(
        model,
        patches,
        w,
        stack=stack,
        layers=chosen,
        mode=mode,  # type: ignore[arg-type]
        positions=token_positions,
        delta_t=lag,
        tap=tap_kind,
    )
    with patches.installing():
        handle.claim(model)
        for layer in chosen:
            install_tap(
                tap_kind,
                stack.blocks[layer],
                partial(handle._steer_output, layer),
                patches,
                handle.label(layer),
            )
    return handle
