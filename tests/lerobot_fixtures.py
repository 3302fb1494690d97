"""Tiny real LeRobot policies for tests, built once per session (LeRobot's import alone costs 5-9 s).

Two ways to get them:

* ``tiny_policy(kind)`` -- a cached builder, usable anywhere (``kind`` in :data:`KINDS`);
* the session fixtures ``tiny_pi0``, ``tiny_pi05``, ``tiny_smolvla``, ``tiny_dp_ddim``, ``tiny_dp_ddpm``
  (import them into a test module: ``from lerobot_fixtures import tiny_pi0  # noqa: F401``).

The policies are shared: a test that patches one must undo it (use the guidance handle as a context manager,
or ``handle.remove()`` in ``finally``) and must call ``policy.reset()`` before relying on queue state.
"""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import tempfile
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

KINDS = ("pi0", "pi05", "smolvla", "dp_ddim", "dp_ddpm")
FLOW_KINDS = ("pi0", "pi05", "smolvla")
DP_KINDS = ("dp_ddim", "dp_ddpm")


@functools.cache
def _smolvla_dir() -> str:
    path = tempfile.mkdtemp(prefix="sgac_tiny_smolvla_")
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


@functools.cache
def tiny_policy(kind: str, **overrides: Any) -> Any:
    """The tiny LeRobot policy ``kind`` (built once per distinct ``overrides``, then shared)."""
    from sgac_vla.testing import lerobot_policies as tp

    torch.set_num_threads(1)
    if kind == "pi0":
        return tp.make_tiny_pi0(**overrides)
    if kind == "pi05":
        return tp.make_tiny_pi05(**overrides)
    if kind == "smolvla":
        return tp.make_tiny_smolvla(_smolvla_dir(), **overrides)
    if kind == "dp_ddim":
        return tp.make_tiny_diffusion("DDIM", **overrides)
    if kind == "dp_ddpm":
        return tp.make_tiny_diffusion("DDPM", **overrides)
    raise ValueError(f"unknown tiny policy kind {kind!r}; known: {KINDS}")


@pytest.fixture(scope="session")
def tiny_pi0() -> Any:
    """A ~0.15 M-parameter LeRobot ``PI0Policy`` (chunk 10, 4 Euler steps, 32 px image, state/action 6)."""
    return tiny_policy("pi0")


@pytest.fixture(scope="session")
def tiny_pi05() -> Any:
    """A ~0.16 M-parameter LeRobot ``PI05Policy`` (same sizes as ``tiny_pi0``)."""
    return tiny_policy("pi05")


@pytest.fixture(scope="session")
def tiny_smolvla() -> Any:
    """A ~0.4 M-parameter LeRobot ``SmolVLAPolicy`` with a generated offline SmolVLM."""
    return tiny_policy("smolvla")


@pytest.fixture(scope="session")
def tiny_dp_ddim() -> Any:
    """A ~50 k-parameter LeRobot ``DiffusionPolicy`` with a DDIM scheduler (5 steps, n_obs_steps 2)."""
    return tiny_policy("dp_ddim")


@pytest.fixture(scope="session")
def tiny_dp_ddpm() -> Any:
    """As ``tiny_dp_ddim`` with diffusers' DDPM scheduler."""
    return tiny_policy("dp_ddpm")
