"""The handle every ``apply_self_guidance`` call returns: one lifecycle for all adapters.

A handle is live from creation until :meth:`GuidanceHandle.remove`. It owns the :class:`~sgac_vla.patching.PatchSet`
with everything its adapter changed, so removing it (or leaving a ``with`` block, also by an exception)
restores the model exactly. :meth:`GuidanceHandle.reset` starts a new episode: the recorded past is
forgotten, so the next call is unguided.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

from sgac_vla.guidance import check_weight
from sgac_vla.patching import PatchSet

__all__ = ["GuidanceHandle"]


class GuidanceHandle:
    """Base class of adapter handles.

    Args:
        model: the guided model (kept for ``repr`` and for adapters).
        patches: the reversible changes the adapter made to ``model``.
        w: guidance weight (finite, ≥ 0); settable later through :attr:`w`.
        max_trace: per-call trace entries kept (oldest dropped first).

    Subclasses override :meth:`_reset` for their per-episode state and append dicts to :attr:`trace`.
    """

    method: str = "base"

    def __init__(self, model: Any, patches: PatchSet, w: float, max_trace: int = 10_000) -> None:
        self.model = model
        self.patches = patches
        self._w = check_weight(w)
        self.max_trace = max_trace
        self.trace: list[dict[str, Any]] = []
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
    def record(self, **entry: Any) -> None:
        """Append one trace entry (bounded by ``max_trace``)."""
        self.trace.append(entry)
        if len(self.trace) > self.max_trace:
            del self.trace[: len(self.trace) - self.max_trace]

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
