"""The moving-target perturbation: the plate slides across the table at a constant speed.

Perturbation level ``P`` is the plate's speed in **cm/s** of simulated time. The control rate is 20 Hz, so the
plate moves ``P · 0.05`` cm = ``P · 0.5`` mm per control step. ``P = 0`` is the static LIBERO-Spatial benchmark.

Each episode draws a heading uniformly in [0, 2π) from its seed. The plate is teleported before every control
step (free-joint ``qpos`` shifted in x/y, its velocity zeroed), which tracks the commanded path to a fraction
of a millimetre. It stays inside a reachable rectangle of the table (world x ∈ [−0.20, 0.10] m,
y ∈ [0.00, 0.32] m by default): at an edge the heading reflects like a billiard ball, so the speed stays
constant. A reflection keeps the plate inside only while one step is no longer than the rectangle's narrower
side, so P is bounded by :func:`max_plate_speed` (600 cm/s for the default rectangle); faster is refused.
Motion starts at the first control step (``start="first_step"``) or once the bowl is lifted 2 cm off its resting
height (``start="grasp"``), and stops for good once the bowl touches the plate — a plate that keeps sliding would
leave a placed bowl behind and undo a success.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = [
    "CONTROL_PERIOD_S",
    "DEFAULT_LEVELS",
    "Bounds",
    "MovingTarget",
    "StartRule",
    "heading_from_seed",
    "max_plate_speed",
]

CONTROL_PERIOD_S = 0.05
"""Seconds of simulated time per control step (LIBERO runs its OSC controller at 20 Hz)."""

DEFAULT_LEVELS: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0, 5.0)
"""Default perturbation levels P in cm/s."""

StartRule = Literal["first_step", "grasp"]

_LIFT_START_M = 0.02


@dataclass(frozen=True)
class Bounds:
    """Axis-aligned rectangle (world frame, metres) the plate centre is kept inside."""

    x_min: float = -0.20
    x_max: float = 0.10
    y_min: float = 0.00
    y_max: float = 0.32

    def __post_init__(self) -> None:
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError(f"empty bounds: {self}")


def max_plate_speed(bounds: Bounds) -> float:
    """The fastest plate speed P (cm/s) the scene holds: one control step may not carry the plate further than the
    narrower side of ``bounds`` (else the bounce at an edge lands it past the opposite edge, off the table).

    ``100 · min(x_max − x_min, y_max − y_min) / CONTROL_PERIOD_S``: 600 cm/s for the default 0.30 × 0.32 m bounds.
    """
    return 100.0 * min(bounds.x_max - bounds.x_min, bounds.y_max - bounds.y_min) / CONTROL_PERIOD_S


def heading_from_seed(seed: int) -> float:
    """The episode's plate heading in radians, in [0, 2π), drawn from ``seed`` with a private generator."""
    return float(np.random.default_rng([int(seed), 0x5EED]).uniform(0.0, 2.0 * math.pi))


@dataclass
class MovingTarget:
    """Moves one free-joint object (the plate) at ``speed_cm_s`` along a seeded heading.

    Args:
        speed_cm_s: P, the speed in cm/s (≥ 0, finite).
        heading: direction in radians (world frame, 0 = +x).
        start: ``"first_step"`` or ``"grasp"`` (see module docstring).
        bounds: rectangle the plate centre stays in.
        object_name: LIBERO object to move (``"plate_1"`` in every LIBERO-Spatial task).
        carried_name: the object whose lift starts the motion (``start="grasp"``) and whose contact stops it.

    Attributes:
        moving: the plate is currently being moved.
        stopped: motion has ended for this episode (bowl touched the plate).
        displacement: total x/y displacement applied so far, metres, shape (2,).
    """

    speed_cm_s: float
    heading: float
    start: StartRule = "first_step"
    bounds: Bounds = field(default_factory=Bounds)
    object_name: str = "plate_1"
    carried_name: str = "akita_black_bowl_1"
    moving: bool = field(init=False, default=False)
    stopped: bool = field(init=False, default=False)
    displacement: np.ndarray = field(init=False, default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        speed = self.speed_cm_s
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not math.isfinite(speed) or speed < 0:
            raise ValueError(f"perturbation level P (plate speed, cm/s) must be a finite number >= 0, got {speed!r}")
        if speed > max_plate_speed(self.bounds):
            raise ValueError(
                f"perturbation level P (plate speed, cm/s) must be <= {max_plate_speed(self.bounds):g} cm/s, the "
                f"most the plate bounds {self.bounds} hold in one {CONTROL_PERIOD_S * 1000:g} ms control step, "
                f"got {speed!r}"
            )
        if self.start not in ("first_step", "grasp"):
            raise ValueError(f"moving-target start must be 'first_step' or 'grasp', got {self.start!r}")
        self.speed_cm_s = float(speed)
        self._direction = np.array([math.cos(self.heading), math.sin(self.heading)])
        self._env = None
        self._joint = ""
        self._carried_rest_z = 0.0

    @property
    def step_length_m(self) -> float:
        """Distance moved per control step, metres (``P · 0.05 s / 100``)."""
        return self.speed_cm_s * CONTROL_PERIOD_S / 100.0

    def attach(self, raw_env) -> None:  # noqa: ANN001 - a robosuite/LIBERO environment
        """Bind to a freshly reset LIBERO env (the inner robosuite env, ``ControlEnv.env``)."""
        self._env = raw_env
        self._joint = raw_env.objects_dict[self.object_name].joints[-1]
        self._carried_rest_z = float(self._body_pos(self.carried_name)[2])
        self.moving = self.speed_cm_s > 0 and self.start == "first_step"
        self.stopped = self.speed_cm_s == 0
        self.displacement = np.zeros(2)
        self._direction = np.array([math.cos(self.heading), math.sin(self.heading)])

    def _body_pos(self, name: str) -> np.ndarray:
        assert self._env is not None
        obj = self._env.objects_dict[name]
        return np.array(self._env.sim.data.body_xpos[self._env.obj_body_id[obj.name]])

    def _touching(self) -> bool:
        assert self._env is not None
        return bool(self._env.check_contact(self._env.objects_dict[self.carried_name],
                                            self._env.objects_dict[self.object_name]))

    def before_step(self) -> None:
        """Advance the plate by one control step's displacement (call right before ``env.step``)."""
        if self._env is None:
            raise RuntimeError("MovingTarget.before_step called before attach(env)")
        if self.stopped:
            return
        if self._touching():
            self.moving = False
            self.stopped = True
            return
        if not self.moving:
            lifted = self._body_pos(self.carried_name)[2] - self._carried_rest_z
            if lifted < _LIFT_START_M:
                return
            self.moving = True
        sim = self._env.sim
        qpos = np.array(sim.data.get_joint_qpos(self._joint))
        xy = qpos[:2] + self._direction * self.step_length_m
        b = self.bounds
        for axis, lo, hi in ((0, b.x_min, b.x_max), (1, b.y_min, b.y_max)):
            if xy[axis] < lo or xy[axis] > hi:
                xy[axis] = 2 * lo - xy[axis] if xy[axis] < lo else 2 * hi - xy[axis]
                self._direction[axis] = -self._direction[axis]
        self.displacement += xy - qpos[:2]
        qpos[:2] = xy
        sim.data.set_joint_qpos(self._joint, qpos)
        sim.data.set_joint_qvel(self._joint, np.zeros(6))
        sim.forward()

    def describe(self) -> dict[str, object]:
        """Parameters for result logs."""
        return {"P_cm_s": self.speed_cm_s, "heading_rad": self.heading, "start": self.start}
