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


def save_tiny_lowdim_checkpoint(folder: Path) -> Path:
    """A random tiny LeRobot DiffusionPolicy in the harness's low-dim layout (9-d state, 45-d environment state,
    7-d action, H = 16, 3 DDIM steps), saved with its processors into ``folder`` like a trained checkpoint."""
    import torch
    from lerobot.policies.factory import make_pre_post_processors

    from eval_libero.sim.tasks import ACTION_DIM, ENV_STATE_DIM, STATE_DIM
    from sgac_vla.testing.lerobot_policies import make_tiny_diffusion

    policy = make_tiny_diffusion(state_dim=STATE_DIM, env_state_dim=ENV_STATE_DIM, action_dim=ACTION_DIM,
                                 horizon=16, n_action_steps=8, num_inference_steps=3)
    stats = {
        key: {"mean": torch.zeros(dim), "std": torch.ones(dim) * 0.5, "min": -torch.ones(dim), "max": torch.ones(dim)}
        for key, dim in (("observation.state", STATE_DIM), ("observation.environment_state", ENV_STATE_DIM),
                         ("action", ACTION_DIM))
    }
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(folder)
    return folder
