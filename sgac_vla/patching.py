"""Reversible patches: attribute swaps and torch hooks that are always undone, in reverse order.

Adapters never monkey-patch by hand. They record every change in a :class:`PatchSet` and undo it with
:meth:`PatchSet.restore`, which also runs when installing fails half-way, so an exception never leaves a model
half-patched.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from torch.utils.hooks import RemovableHandle

__all__ = ["PatchSet"]

_MISSING = object()


class PatchSet:
    """Ordered record of reversible changes made to objects.

    Args:
        name: a label naming who made the patches (shown in ``repr`` and errors).
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._undo: list[tuple[str, Callable[[], None]]] = []

    def __len__(self) -> int:
        return len(self._undo)

    def __repr__(self) -> str:
        return f"PatchSet({self.name!r}, {[label for label, _ in self._undo]})"

    def setattr(self, obj: Any, attr: str, value: Any) -> None:
        """``setattr(obj, attr, value)``, remembering whether ``attr`` was an instance attribute before."""
        before = obj.__dict__.get(attr, _MISSING) if hasattr(obj, "__dict__") else getattr(obj, attr)

        def undo() -> None:
            if before is _MISSING:
                if attr in obj.__dict__:
                    delattr(obj, attr)
            else:
                setattr(obj, attr, before)

        setattr(obj, attr, value)
        self._undo.append((f"{type(obj).__name__}.{attr}", undo))

    def hook(self, label: str, handle: RemovableHandle) -> None:
        """Remember a torch hook handle (``register_forward_hook`` & co.) under ``label``."""
        self._undo.append((label, handle.remove))

    def on_restore(self, label: str, fn: Callable[[], None]) -> None:
        """Run ``fn`` when restoring (any other undo action)."""
        self._undo.append((label, fn))

    @property
    def labels(self) -> list[str]:
        return [label for label, _ in self._undo]

    def restore(self) -> None:
        """Undo everything, newest first. Idempotent; every undo runs even if one of them raises."""
        errors: list[BaseException] = []
        while self._undo:
            _, undo = self._undo.pop()
            try:
                undo()
            except Exception as err:  # pragma: no cover - keep undoing, report after
                errors.append(err)
        if errors:
            raise RuntimeError(f"{self.name}: {len(errors)} patch(es) failed to undo: {errors}")

    @contextmanager
    def installing(self) -> Iterator[PatchSet]:
        """Context for installing: on an exception inside, everything recorded so far is undone."""
        try:
            yield self
        except BaseException:
            self.restore()
            raise
