"""A constant-action chunk policy, as a ``py:`` plugin: ``--policy py:eval_libero.constant_policy:make_policy``.

It returns the same action at every step (by default a no-op with the gripper open), so an evaluation with it
measures the harness and simulator alone: the throughput benchmark uses it, and it is the smallest example of
the plugin interface (see :mod:`eval_libero.policies`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from eval_libero.sim.tasks import ACTION_DIM, NOOP_ACTION

__all__ = ["ConstantPolicy", "make_policy"]


class ConstantPolicy:
    """Chunk policy returning ``action`` repeated: ``(1, horizon, 7)``.

    Args:
        action: the 7-d action (default: no motion, gripper open).
        horizon: chunk length H (also the ``horizon`` attribute, so the harness checks executors against it).
    """

    obs_mode = "lowdim"

    def __init__(self, action: Sequence[float] | None = None, horizon: int = 16) -> None:
        values = list(NOOP_ACTION if action is None else action)
        if len(values) != ACTION_DIM:
            raise ValueError(f"action must have {ACTION_DIM} values, got {len(values)}")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
        self.horizon = horizon
        self._chunk = torch.tensor(values, dtype=torch.float32).expand(1, horizon, ACTION_DIM).clone()

    def __call__(self, obs: Mapping[str, Any]) -> Tensor:
        return self._chunk


def make_policy(action: Sequence[float] | None = None, horizon: int = 16) -> ConstantPolicy:
    """Plugin factory (keyword arguments come from the config's ``policy.options``)."""
    return ConstantPolicy(action=action, horizon=horizon)
