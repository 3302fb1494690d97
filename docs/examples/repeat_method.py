"""A new evaluation method in one file: ``repeat`` executes each chunk's first action ``k`` times, then queries.

Dropped into ``eval_libero/methods/`` (the package imports every module in it), it is a method like the built-in
ones: ``sgac-eval --methods repeat``, ``methods: {repeat: {k: 3}}`` in a YAML config, ``--sweep repeat.k=1,2,4``,
its records and keys (``repeat{"k": 3}``). ``tests/test_methods.py`` runs this file through ``sgac-eval``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from torch import Tensor

from eval_libero.methods import Method, method, param
from sgac_vla.execution.rules import Merge, RowState, Rule


@dataclass(frozen=True)
class RepeatFirstRule(Rule):
    """Query when the plan is empty; plan the new chunk's first action ``k`` times (``(k, D)``)."""

    name: ClassVar[str] = "repeat"
    k: int = 2

    def wants(self, row: RowState, expected_delay: int) -> bool:
        return row.left <= 0

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        row.plan = new[:1].repeat(self.k, 1)
        return Merge(replanned=True)


@method("repeat", executor=None)  # its own rule, not a library executor
class RepeatFirstMethod(Method):
    """``repeat``: the first action of every chunk, ``k`` times."""

    k: int = param(2)

    def validate(self) -> None:
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
            raise ValueError(f"methods.repeat.k must be an int >= 1, got {self.k!r}")
        super().validate()

    def rule(self, action_stats: object = None) -> Rule:
        return RepeatFirstRule(k=self.k)
