"""Render settings of the offscreen cameras: what the MuJoCo scene draws, and what it costs on this CPU.

MuJoCo renders LIBERO's cameras through OpenGL; on a machine without a GPU that is Mesa's llvmpipe (software
rasterisation), where a control step with both 128 px cameras costs ~0.37 s against ~0.03 s without cameras
(``benchmarks/bench_camera_render.py``). The cost is per triangle, not per pixel, so the resolution hardly matters;
the reflection pass draws the scene a second time.

=================  ======================  ==========================================================  ===========
setting            MuJoCo                  effect                                                      measured
=================  ======================  ==========================================================  ===========
``reflections``    ``mat_reflectance``     the floor and table mirror the scene (a second pass)         1.65× off
``shadows``        ``vis.quality.shadowsize``  shadow maps of the lights                                    ~1.0× off
``msaa``           ``vis.quality.offsamples``  multisample anti-aliasing of the offscreen buffer            ~1.0× off
=================  ======================  ==========================================================  ===========

:data:`PARITY` (all on) is LIBERO's scene exactly, what LeRobot's and OFT's checkpoints were trained on (their
convention's default); :data:`FAST` (all off) is the cheapest scene in which the task stays visible (same objects,
same lights, flat shading of reflections), for policies trained on it. Settings are applied after every reset
(a hard reset rebuilds the MuJoCo model), before the first observation is rendered.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["FAST", "PARITY", "RENDER_PRESETS", "RenderSettings"]


@dataclass(frozen=True)
class RenderSettings:
    """Which optional render passes the offscreen cameras draw (all on: LIBERO's own scene).

    Attributes:
        reflections: keep the materials' reflectance (``False``: every ``mat_reflectance`` set to 0).
        shadows: keep the lights' shadow maps (``False``: ``vis.quality.shadowsize = 0``).
        msaa: keep multisample anti-aliasing (``False``: ``vis.quality.offsamples = 0``).
    """

    reflections: bool = True
    shadows: bool = True
    msaa: bool = True

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, bool):
                raise ValueError(f"env.render.{name} must be true or false, got {value!r}")

    @property
    def is_parity(self) -> bool:
        """All passes on: LIBERO's scene as its checkpoints saw it."""
        return self == PARITY

    def apply(self, model: Any) -> None:
        """Switch the passes off on a MuJoCo model (``sim.model``) where this says so; on is left as loaded."""
        if not self.reflections:
            model.mat_reflectance[:] = 0.0
        if not self.shadows:
            model.vis.quality.shadowsize = 0
        if not self.msaa:
            model.vis.quality.offsamples = 0

    def to_dict(self) -> dict[str, bool]:
        """Plain data (for the run setup)."""
        return asdict(self)


PARITY = RenderSettings()
FAST = RenderSettings(reflections=False, shadows=False, msaa=False)
RENDER_PRESETS: dict[str, RenderSettings] = {"parity": PARITY, "fast": FAST}
"""Named settings (``env.render: fast``)."""
