"""LIBERO-Spatial's constants and its task suite (loaded once), shared by the environment and the conventions."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np

from eval_libero.sim.libero_config import prepare_libero

__all__ = [
    "ACTION_DIM",
    "ENV_STATE_DIM",
    "MAX_STEPS",
    "NOOP_ACTION",
    "NUM_INIT_STATES",
    "NUM_TASKS",
    "NUM_WAIT_STEPS",
    "OBJECT_NAMES",
    "STATE_DIM",
    "check_task",
]

NUM_TASKS = 10
NUM_INIT_STATES = 50
NUM_WAIT_STEPS = 10
MAX_STEPS = 220
ACTION_DIM = 7
STATE_DIM = 9
OBJECT_NAMES: tuple[str, ...] = (
    "akita_black_bowl_1",
    "akita_black_bowl_2",
    "cookies_1",
    "glazed_rim_porcelain_ramekin_1",
    "plate_1",
)
ENV_STATE_DIM = 7 * len(OBJECT_NAMES) + NUM_TASKS
NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
"""The wait-step action: no motion, gripper open."""

def check_task(task: int) -> int:
    """Validate a LIBERO-Spatial task index (an int in [0, 10))."""
    if isinstance(task, bool) or not isinstance(task, (int, np.integer)) or not 0 <= int(task) < NUM_TASKS:
        raise ValueError(f"LIBERO-Spatial task index must be an int in [0, {NUM_TASKS}), got {task!r}")
    return int(task)


@cache
def _suite() -> Any:
    prepare_libero()
    from libero.libero import benchmark

    return benchmark.get_benchmark_dict()["libero_spatial"]()


