"""What the fixtures that swap LeRobot module attributes take: anything with ``setattr(target, name, value)``
that undoes it later — pytest's ``monkeypatch`` in tests, a :class:`~sgac_vla.patching.PatchSet` in the
benchmarks (``patches.restore()`` undoes it)."""

from __future__ import annotations

from typing import Any, Protocol

__all__ = ["Patcher"]


class Patcher(Protocol):
    """An undoable attribute setter (``pytest.MonkeyPatch``, :class:`~sgac_vla.patching.PatchSet`)."""

    def setattr(self, target: Any, name: str, value: Any) -> None: ...
