"""Self-guidance for LeRobot's generative policies (diffusion ε and flow-matching velocities), and the SGAC wrapper.

The package is named as the design card names it, ``sgac_vla.diffusion``; flow matching is at home here too: π0's
Euler steps integrate a velocity field along a noise-to-action path as a DDIM sampler walks ε along its
schedule, and self-guidance is the same extrapolation of either (:func:`sgac_vla.guidance.guide`).

==================================  =========================================================================
:func:`apply_velocity_guidance`     π0 / π0.5 / SmolVLA (flow matching): guided velocity at every Euler step
:func:`apply_epsilon_guidance`      DiffusionPolicy (DDPM / DDIM): guided ε at every denoising step
:class:`SGACPolicy`                 a LeRobot-compatible policy: SG + a chunk executor (AC by default)
``LeRobotChunks``                   the chunk source SGACPolicy and the harness share (:mod:`.source`)
==================================  =========================================================================

Importing this package is cheap: LeRobot (5–9 s, ~1 GB) is imported only when one of the names above is used.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "apply_velocity_guidance",
    "apply_epsilon_guidance",
    "VelocityGuidanceHandle",
    "EpsilonGuidanceHandle",
    "SGACPolicy",
    "LeRobotChunks",
]

_WHERE = {
    "apply_velocity_guidance": "sgac_vla.diffusion.velocity",
    "VelocityGuidanceHandle": "sgac_vla.diffusion.velocity",
    "apply_epsilon_guidance": "sgac_vla.diffusion.epsilon",
    "EpsilonGuidanceHandle": "sgac_vla.diffusion.epsilon",
    "SGACPolicy": "sgac_vla.diffusion.sgac_policy",
    "LeRobotChunks": "sgac_vla.diffusion.source",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'sgac_vla.diffusion' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
