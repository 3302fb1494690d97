"""The handle every ``apply_self_guidance`` call returns: one lifecycle for all adapters.

A handle is live from creation until :meth:`GuidanceHandle.remove`. It owns the :class:`~sgac_vla.patching.PatchSet`
with everything its adapter changed, so removing it (or leaving a ``with`` block, also by an exception)
restores the model exactly. :meth:`GuidanceHandle.reset` starts a new episode: the recorded past is
forgotten, so the next call is unguided.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

from sgac_vla.guidance import check_weight
from sgac_vla.patching import PatchSet

__all__ = ["GuidanceHandle", "GuidanceTrace", "GUIDED_MARKER", "guidance_of"]

GUIDED_MARKER = "_sgac_guidance_handle"
"""Instance attribute naming the live handle that guides a model (set by the adapters, undone on remove)."""


@dataclass
class GuidanceTrace:
    """One guided (or deliberately unguided) model call, as every adapter records it.

    Attributes:
        call: index of the call since the last reset (velocity / ε: the recorded observation, 1-based;
            activation steering: the pass through the lowest chosen block, 0-based).
        rows: batch rows of the call.
        w: the guidance weight used.
        path: how the call ran: ``"unguided"``, ``"batched"`` (one 2B pass), ``"cached"`` (reused past
            prefix / activations) or the negative branch's name (``"noised"``, ``"timestep"``, ``"weak"``...).
        guided: whether the output differs from the unguided model's by construction (False for ``w = 0``, the
            first call of an episode, a steering pass whose stored past did not fit).
        layers: blocks actually steered (activation steering; empty otherwise).
        reason: why a call that was asked to be guided was not (``"w=0"``, ``"first call of the episode"``,
            ``"no past yet"``, ``"shape changed: ..."``), else ``None``.
    """

    call: int
    rows: int
    w: float
    path: str
    guided: bool
    layers: list[int] = field(default_factory=list)
    reason: str | None = None


def guidance_of(model: Any) -> GuidanceHandle | None:
    """The live handle guiding ``model`` (through any adapter), or ``None``."""
    handle = getattr(model, "__dict__", {}).get(GUIDED_MARKER)
    return handle if isinstance(handle, GuidanceHandle) and handle.active else None


class GuidanceHandle:
    """Base class of adapter handles.

    Args:
        model: the guided model (kept for ``repr`` and for adapters).
        patches: the reversible changes the adapter made to ``model``.
        w: guidance weight (finite, ≥ 0); settable later through :attr:`w`.
        max_trace: per-call trace entries kept (oldest dropped first).

    Subclasses override :meth:`_reset` for their per-episode state and :meth:`record` a
    :class:`GuidanceTrace` per call.
    """

    method: str = "base"

    def __init__(self, model: Any, patches: PatchSet, w: float, max_trace: int = 10_000) -> None:
        self.model = model
        self.patches = patches
        self._w = check_weight(w)
        self.max_trace = max_trace
        self.trace: list[GuidanceTrace] = []
        self._active = True

    # -------------------------------------------------------------- weight
    @property
    def w(self) -> float:
        """Guidance weight (``0`` makes every call exactly unguided)."""
        return self._w

    @w.setter
    def w(self, value: float) -> None:
        self._w = check_weight(value)

    @property
    def active(self) -> bool:
        """False once :meth:`remove` ran."""
        return self._active

    # -------------------------------------------------------------- lifecycle
    def claim(self, model: Any) -> None:
        """Mark ``model`` as guided by this handle (undone with the other patches).

        Raises:
            ValueError: ``model`` is already guided by a live handle (stacking two would guide the negative
                half again, or steer already-steered activations); ``remove()`` that handle first.
        """
        existing = guidance_of(model)
        if existing is not None:
            raise ValueError(
                f"{type(model).__name__} is already guided by {existing!r}; call remove() on that handle first"
            )
        self.patches.setattr(model, GUIDED_MARKER, self)

    def record(self, entry: GuidanceTrace) -> GuidanceTrace:
        """Append one trace entry (bounded by ``max_trace``); returns it."""
        self.trace.append(entry)
        if len(self.trace) > self.max_trace:
            del self.trace[: len(self.trace) - self.max_trace]
        return entry

    def reset(self) -> None:
        """Start a new episode: forget the past so the next call is unguided; clears the trace."""
        self.trace.clear()
        self._reset()

    def _reset(self) -> None:
        """Per-adapter episode state (history, caches)."""

    def remove(self) -> None:
        """Undo every patch and hook; idempotent. The model then behaves exactly as before ``apply``."""
        if not self._active:
            return
        self._active = False
        try:
            self._reset()
        finally:
            self.patches.restore()

    def __enter__(self) -> GuidanceHandle:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.remove()

    def __repr__(self) -> str:
        state = "active" if self._active else "removed"
        return f"{type(self).__name__}(method={self.method!r}, w={self._w}, {state}, model={type(self.model).__name__})"
