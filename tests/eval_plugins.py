"""``py:eval_plugins:...`` policies for the harness tests (this folder is on ``sys.path`` under pytest; subprocess
runs add it to ``PYTHONPATH``): a policy that crashes, one that crashes until a marker file exists, and one that
logs every load (factory call) with its process id."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import Tensor

from eval_libero.constant_policy import ConstantPolicy


class _Crashing(ConstantPolicy):
    def __init__(self, message: str, unless: str | None) -> None:
        super().__init__()
        self.message = message
        self.unless = unless

    def __call__(self, obs: Mapping[str, Any]) -> Tensor:
        if self.unless is None or not Path(self.unless).exists():
            raise RuntimeError(self.message)
        return super().__call__(obs)


def crashing(message: str = "the policy crashed", unless: str | None = None) -> ConstantPolicy:
    """A constant policy whose every call raises ``RuntimeError(message)`` — until the file ``unless`` exists."""
    return _Crashing(message, unless)


def counting(log: str, horizon: int = 16) -> ConstantPolicy:
    """A constant no-op policy; each call of this factory (a policy load) appends this process's id to ``log``."""
    with open(log, "a", encoding="utf-8") as stream:
        stream.write(f"{os.getpid()}\n")
    return ConstantPolicy(horizon=horizon)
