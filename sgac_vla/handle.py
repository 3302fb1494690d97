"""The handle every ``apply_self_guidance`` call returns: one lifecycle for all adapters.

A handle is live from creation until :meth:`GuidanceHandle.remove`. It owns the :class:`~sgac_vla.patching.PatchSet`
with everything its adapter changed, so removing it (or leaving a ``with`` block, also by an exception)
restores the model exactly. :meth:`GuidanceHandle.reset` starts a new episode: the recorded past is
forgotten, so the next call is unguided.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any
from weakref import WeakSet

from sgac_vla.guidance import check_weight
from sgac_vla.patching import PatchSet

__all__ = ["GuidanceHandle", "GuidanceTrace", "guidance_of"]

_GUIDED: weakref.WeakKeyDictionary[Any, GuidanceHandle] = weakref.WeakKeyDictionary()
"""The registry of guided models: model → the live handle guiding it (registered by :meth:`GuidanceHandle.claim`,
dropped on remove). Nothing is written onto the model; a model that is garbage-collected leaves the registry."""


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
    """The live handle guiding ``model`` (through any adapter), or ``None``. For refusing a second guidance on
    the same model; code that runs a guided model is handed its handle explicitly (a composition's ``attach``)."""
    try:
        handle = _GUIDED.get(model)
    except TypeError:  # not weak-referenceable: it was never registered
        return None
    return handle if handle is not None and handle.active else None


_LIVE: WeakSet[GuidanceHandle] = WeakSet()
"""Every live handle (added by :meth:`GuidanceHandle.claim`, dropped on remove): what :func:`overlapping_guidance`
walks."""


def _submodules(model: Any) -> list[tuple[str, Any]]:
    """``(path, module)`` of every module inside ``model`` (itself excluded); none for a non-``nn.Module``."""
    import torch

    if not isinstance(model, torch.nn.Module):
        return []
    return [(name, module) for name, module in model.named_modules() if module is not model]


def overlapping_guidance(model: Any) -> str | None:
    """Why guiding ``model`` would conflict with a live handle on a model that contains it or that it contains
    (e.g. velocity guidance on a π0 and activation steering on its inner language model: the steered activations
    would feed both halves of the velocity guidance, and removing one handle would not restore the model), or
    ``None`` when there is no such handle. A handle on ``model`` itself is :func:`guidance_of`'s case."""
    for handle in list(_LIVE):
        other = handle.model
        if not handle.active or other is model:
            continue
        inside = next((name for name, module in _submodules(other) if module is model), None)
        if inside is not None:
            return (
                f"{type(model).__name__} is part of {type(other).__name__} (its {inside!r}), which {handle!r} "
                "already guides"
            )
        contained = next((name for name, module in _submodules(model) if module is other), None)
        if contained is not None:
            return f"its submodule {contained!r} ({type(other).__name__}) is already guided by {handle!r}"
    return None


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
        """Register ``model`` as guided by this handle (dropped with the other patches on remove).

        Raises:
            ValueError: ``model`` is already guided by a live handle (stacking two would guide the negative
                half again, or steer already-steered activations), or a module inside it or a model containing
                it is (:func:`overlapping_guidance`); ``remove()`` that handle first.
        """
        existing = guidance_of(model)
        if existing is not None:
            raise ValueError(
                f"{type(model).__name__} is already guided by {existing!r}; call remove() on that handle first"
            )
        conflict = overlapping_guidance(model)
        if conflict is not None:
            raise ValueError(
                f"cannot guide {type(model).__name__}: {conflict}; one model takes one guidance at a time "
                "(two would guide each other's outputs), so remove() that handle first"
            )
        _LIVE.add(self)
        self.patches.on_restore("live handles", lambda: _LIVE.discard(self))
        _GUIDED[model] = self
        ref = weakref.ref(model)

        def unregister() -> None:
            target = ref()
            if target is not None and _GUIDED.get(target) is self:
                del _GUIDED[target]

        self.patches.on_restore("guidance registry", unregister)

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
