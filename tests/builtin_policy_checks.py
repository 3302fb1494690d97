"""Shared check of the shipped policies' offline tests: a bound policy, run open loop for a few chunks from a
reset, moves the hand towards the black bowl (every task's first object)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from eval_libero.sim.tasks import ACTION_DIM

BOWL_TO_HAND = "akita_black_bowl_1_to_robot0_eef_pos"


def hand_to_bowl_open_loop(policy: Any, env: Any, obs: dict, chunks: int, chunk_len: int, execute: int = 8,
                           bound: float | None = None) -> tuple[float, float]:
    """Run ``chunks`` chunks of ``policy`` (each ``(1, chunk_len, 7)``, finite, and within ``±bound`` when given),
    executing the first ``execute`` actions of each in ``env`` from ``obs``; returns the hand-to-bowl distance (m)
    before and after."""
    start = float(np.linalg.norm(env.raw_obs[BOWL_TO_HAND]))
    policy.reset()
    torch.manual_seed(0)
    policy.observe(obs)
    for _ in range(chunks):
        chunk = policy(obs)
        assert chunk.shape == (1, chunk_len, ACTION_DIM) and chunk.dtype == torch.float32
        assert torch.isfinite(chunk).all()
        if bound is not None:
            assert chunk.abs().max() <= bound
        for action in chunk[0, :execute].cpu().numpy():
            obs = env.step(action).obs
            policy.observe(obs)
    return start, float(np.linalg.norm(env.raw_obs[BOWL_TO_HAND]))
