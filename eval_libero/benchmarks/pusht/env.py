"""Push-T as Diffusion Policy's low-dim task, with BID's two perturbations, on ``gym_pusht``'s simulator.

A thin wrapper over ``gym_pusht.envs.pusht.PushTEnv`` (pinned 0.1.8): its pymunk scene (512 × 512 px arena, a
kinematic disc agent of radius 15 px driven by a PD controller towards the commanded target, a T block of
bar 120 × 30 px and stem 30 × 90 px, goal pose (256, 256, π/4)), its 10 physics steps of 10 ms per control step
(10 Hz control) and its coverage (area of block ∩ goal T / area of the goal T, shapely). What it changes:

* **Initial states** (``initial_state="dp"``, the default) are Diffusion Policy's: ``RandomState(seed)`` draws agent
  x, y ∈ randint(50, 450), block x, y ∈ randint(100, 400), angle = randn·2π − π, set in the legacy order (position,
  then angle, then one 10 ms physics step) — DP's ``pusht_lowdim`` eval uses ``legacy_test: True``, and this is the
  order ``gym_pusht``'s ``reset_to_state`` uses. So seed ``s`` here is DP's/BID's seed ``s`` (DP tests on 100000+,
  BID's ``eval_bid.py`` on 20000+). ``initial_state="gym"`` uses ``gym_pusht``'s own sampler instead.
* **Observation** (20,) float32, exactly DP's ``PushTKeypointsEnv`` with ``agent_keypoints=False`` as its
  ``PushTKeypointsRunner`` feeds the policy (``obs[..., :Do]``, the visibility mask dropped; visible rate 1):
  ``[kp0_x, kp0_y, …, kp8_x, kp8_y, agent_x, agent_y]`` — the 9 block keypoints first (18 numbers), the agent
  position last (2), all in pixels of the pymunk frame (x right, y down in the rendered image). DP's keypoints are
  9 points of the T in its body frame, found once by farthest-point sampling (``default_rng(0)``, first point
  random) over the pixels of the T drawn at pose (256, 300, 0), plus a U(0, 1) px shift each
  (``PymunkKeypointManager.create_from_pusht_env``); :data:`DP_BLOCK_KEYPOINTS` holds that result (reproduced by
  :func:`derive_dp_block_keypoints`, checked in the tests), and a keypoint's image position is
  ``R(angle) · k + block.position``, as DP's ``AffineTransform(translation=position, rotation=angle)``.
* **Success** is coverage ≥ 0.95 (``gym_pusht`` and DP test ``>``; the difference has measure zero), and an
  episode is done at success or after ``max_steps`` control steps (300; 400 under a perturbation, as
  ``eval_bid.py``). DP/BID score an episode by its maximum of ``clip(coverage / 0.95, 0, 1)``.

Perturbations (:class:`Perturbation`):

* ``move`` with level P ≥ 0 (BID's ``perturb_level``, ``eval_bid.py --perturb``): after each control step's 10
  physics steps and before the coverage and the observation are computed, the block is translated by (+P, +P)
  pixels — BID's ``pusht_env.py`` ``step``: ``if self.perturb > 0: self.block.position += Vec2d(self.perturb,
  self.perturb)``, once per control step (not per physics step), i.e. P·√2 px per 0.1 s towards the bottom-right
  of the image, whatever the contacts. The teleport leaves velocities alone; the scene has ``damping = 0``,
  which in pymunk multiplies every velocity by 0**dt = 0 each physics step, so an untouched block stays where
  the drift puts it.
BID's other perturbation, correlated action noise, acts on the executed actions, not on the scene: the harness
applies it on every benchmark (:mod:`eval_libero.benchmarks.noise`, ``sgac-eval --noise``).

Determinism: the scene is rebuilt at every reset and pymunk is deterministic, so the same seed and the same
actions reproduce every observation and coverage bit for bit (tested). Cost on one core (the machine's other core
busy): 55–85 ms of CPU per 100 control steps, coverage included (55 ms with little contact, 86 ms for random
targets that keep hitting the block; ``move`` recomputes the coverage: 109 ms); ``render(96)`` ≈ 2.7 ms.
:meth:`PushTEnv.render` draws pymunk's shapes as cached at the last physics step, so under ``move`` the picture
lags the state by one drift (as in BID's videos); the observation and the coverage use the drifted pose.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from gym_pusht.envs.pusht import PushTEnv as _GymPushTEnv  # noqa: E402

__all__ = [
    "DP_BLOCK_KEYPOINTS",
    "GOAL_POSE",
    "MAX_STEPS",
    "MAX_STEPS_PERTURBED",
    "OBS_DIM",
    "SUCCESS_COVERAGE",
    "Perturbation",
    "PushTEnv",
    "StepResult",
    "block_keypoints",
    "derive_dp_block_keypoints",
    "dp_initial_state",
]

GOAL_POSE = np.array([256.0, 256.0, math.pi / 4])  # x px, y px, angle rad: where the T must go
SUCCESS_COVERAGE = 0.95
MAX_STEPS = 300  # control steps, DP's pusht_lowdim eval
MAX_STEPS_PERTURBED = 400  # control steps, eval_bid.py under --perturb
OBS_DIM = 20

# DP's 9 block keypoints in the T's body frame (px; bar along y ∈ [0, 30], stem along y ∈ [30, 120]), in DP's
# order. Output of derive_dp_block_keypoints() with gym_pusht 0.1.8 / pygame 2.6.1 / numpy 2.2.6.
DP_BLOCK_KEYPOINTS = np.array(
    [
        [9.2697867138, 90.0409735239],
        [-60.9834723645, -1.1867297608],
        [60.9127555773, -1.3933642242],
        [-0.2705034390, 25.5436249915],
        [-14.0649275762, 122.8158535541],
        [39.0027385002, 32.8574042766],
        [-39.9664144247, 32.7296554464],
        [-16.8243443794, 62.8631789223],
        [23.5414612202, -1.7002881095],
    ]
)


def derive_dp_block_keypoints(n_keypoints: int = 9, seed: int = 0) -> np.ndarray:
    """Recompute DP's block keypoints the way ``PymunkKeypointManager.create_from_pusht_env`` does.

    Draws the T alone at pose (256, 300, 0) with ``gym_pusht``'s pygame debug drawer (DP's), takes every non-white
    pixel's centre (x = column, y = row) in the body frame, runs farthest-point sampling from a
    ``default_rng(seed).choice`` start, then adds ``rng.uniform(0, 1)`` px to each coordinate.

    Returns:
        (n_keypoints, 2) float64, px in the T's body frame.
    """
    import pygame
    import pymunk
    from gym_pusht.envs.pymunk_override import DrawOptions

    space = pymunk.Space()
    _GymPushTEnv.add_tee(space, (256, 300), 0)
    screen = pygame.Surface((512, 512))
    screen.fill(pygame.Color("white"))
    space.debug_draw(DrawOptions(screen))
    img = np.uint8(pygame.surfarray.array3d(screen).transpose(1, 0, 2))
    mask = (img != 255).any(axis=-1)
    rows, cols = np.nonzero(mask)
    points = np.stack([cols, rows], axis=-1).astype(np.float64) - np.array([256.0, 300.0])
    rng = np.random.default_rng(seed)
    chosen = [points[rng.choice(len(points))]]
    min_dist = np.linalg.norm(points - chosen[0], axis=-1)
    for _ in range(n_keypoints - 1):
        chosen.append(points[int(np.argmax(min_dist))])
        min_dist = np.minimum(min_dist, np.linalg.norm(points - chosen[-1], axis=-1))
    return np.array(chosen) + rng.uniform(0, 1, size=(n_keypoints, 2))


def block_keypoints(pose: np.ndarray, local: np.ndarray = DP_BLOCK_KEYPOINTS) -> np.ndarray:
    """Image positions of body-frame points of a T at ``pose``.

    Args:
        pose: (..., 3) x px, y px, angle rad (pymunk's ``block.position`` and ``block.angle``).
        local: (K, 2) body-frame points, px.

    Returns:
        (..., K, 2) float64 px: ``R(angle) · local + position``.
    """
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    x = c * local[:, 0] - s * local[:, 1] + pose[..., 0:1]
    y = s * local[:, 0] + c * local[:, 1] + pose[..., 1:2]
    return np.stack([x, y], axis=-1)


def dp_initial_state(seed: int) -> np.ndarray:
    """DP's ``PushTEnv.reset`` draw for ``seed``: (5,) float64 agent x, y, block x, y (px), block angle (rad)."""
    rs = np.random.RandomState(seed=seed)
    return np.array(
        [
            rs.randint(50, 450),
            rs.randint(50, 450),
            rs.randint(100, 400),
            rs.randint(100, 400),
            rs.randn() * 2 * np.pi - np.pi,
        ],
        dtype=np.float64,
    )


@dataclass(frozen=True)
class Perturbation:
    """The scene's perturbation: ``none`` or ``move`` (level = P px per control step on each axis).
    ``parse("move:1")``. (Action noise is the harness's, on every benchmark: :mod:`eval_libero.benchmarks.noise`.)"""

    kind: Literal["none", "move"] = "none"
    level: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("none", "move"):
            raise ValueError(f"unknown perturbation kind {self.kind!r}: none or move (action noise is sgac-eval's "
                             "--noise)")
        if not (self.level >= 0.0 and math.isfinite(self.level)):
            raise ValueError(f"perturbation level must be finite and >= 0, got {self.level}")

    @classmethod
    def parse(cls, spec: str) -> Perturbation:
        """``"none"`` or ``"move:P"``."""
        kind, *rest = spec.split(":")
        if kind == "none" and not rest:
            return cls()
        if kind == "move" and len(rest) == 1:
            return cls("move", float(rest[0]))
        raise ValueError(f"bad perturbation {spec!r}: none or move:P (action noise is sgac-eval's --noise)")

    @property
    def active(self) -> bool:
        """True when the perturbation changes anything (a kind other than ``none`` with a level > 0)."""
        return self.kind != "none" and self.level > 0.0

    @property
    def default_max_steps(self) -> int:
        """BID's episode limit: 400 control steps under ``move`` (``eval_bid.py``), else DP's 300."""
        return MAX_STEPS_PERTURBED if self.kind == "move" and self.active else MAX_STEPS


class StepResult(NamedTuple):
    """What :meth:`PushTEnv.step` returns: ``obs`` (20,) float32, ``coverage`` in [0, 1], ``done``."""

    obs: np.ndarray
    coverage: float
    done: bool


class PushTEnv:
    """Push-T with DP's observation and BID's perturbations (see the module docstring for every convention).

    Args:
        perturbation: a :class:`Perturbation` or its string form; ``None`` = none.
        max_steps: control steps per episode; ``None`` = the perturbation's default (300, or 400 under ``move``).
        initial_state: ``"dp"`` (DP's seeded sampler, the default) or ``"gym"`` (``gym_pusht``'s).
    """

    def __init__(
        self,
        perturbation: Perturbation | str | None = None,
        max_steps: int | None = None,
        initial_state: Literal["dp", "gym"] = "dp",
    ) -> None:
        if isinstance(perturbation, str):
            perturbation = Perturbation.parse(perturbation)
        self.perturbation = perturbation or Perturbation()
        self.max_steps = int(max_steps) if max_steps is not None else self.perturbation.default_max_steps
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if initial_state not in ("dp", "gym"):
            raise ValueError(f"initial_state must be 'dp' or 'gym', got {initial_state!r}")
        self.initial_state = initial_state
        self._env = _GymPushTEnv(obs_type="state", render_mode="rgb_array")
        self._move = self.perturbation.level if self.perturbation.kind == "move" else 0.0
        self.steps = 0
        self.coverage = 0.0
        self.seed: int | None = None

    # -- episode ---------------------------------------------------------------------------------------------------

    def reset(self, seed: int) -> np.ndarray:
        """Start the episode of ``seed``; returns the observation (20,) float32."""
        self.seed = int(seed)
        if self.initial_state == "dp":
            self._env.reset(seed=self.seed, options={"reset_to_state": dp_initial_state(self.seed)})
        else:
            self._env.reset(seed=self.seed)
        self.steps = 0
        self.coverage = float(self._env._get_coverage())
        return self.observation()

    def step(self, action: np.ndarray) -> StepResult:
        """One control step (0.1 s = 10 physics steps) towards ``action``.

        Args:
            action: (2,) absolute agent target, px in [0, 512] (not clipped, as in DP).

        Returns:
            :class:`StepResult`: the observation after the step, its coverage, and whether the episode is done
            (coverage ≥ 0.95 or ``max_steps`` reached).
        """
        if self.seed is None:
            raise RuntimeError("call reset(seed) first")
        if self.done:
            raise RuntimeError("episode is done; call reset(seed)")
        action = np.asarray(action, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        _, _, _, _, info = self._env.step(action)
        if self._move > 0.0:
            block = self._env.block
            block.position = (block.position.x + self._move, block.position.y + self._move)
            self.coverage = float(self._env._get_coverage())
        else:
            self.coverage = float(info["coverage"])
        self.steps += 1
        return StepResult(self.observation(), self.coverage, self.done)

    @property
    def success(self) -> bool:
        """Coverage of the latest step ≥ 0.95."""
        return self.coverage >= SUCCESS_COVERAGE

    @property
    def done(self) -> bool:
        """Success, or ``max_steps`` control steps taken."""
        return self.success or self.steps >= self.max_steps

    # -- state -----------------------------------------------------------------------------------------------------

    def observation(self) -> np.ndarray:
        """DP's low-dim observation (20,) float32: 9 block keypoints (x, y) then the agent position, px."""
        kps = block_keypoints(self.block_pose)
        return np.concatenate([kps.reshape(-1), self.agent_pos]).astype(np.float32)

    @property
    def agent_pos(self) -> np.ndarray:
        """(2,) float64 agent centre, px."""
        return np.array(self._env.agent.position, dtype=np.float64)

    @property
    def agent_vel(self) -> np.ndarray:
        """(2,) float64 agent velocity, px/s."""
        return np.array(self._env.agent.velocity, dtype=np.float64)

    @property
    def block_pose(self) -> np.ndarray:
        """(3,) float64 block ``position`` x, y (px; the body origin = middle of the bar's top edge) and its
        unwrapped ``angle`` (rad)."""
        block = self._env.block
        return np.array([block.position.x, block.position.y, block.angle], dtype=np.float64)

    @property
    def block_vel(self) -> np.ndarray:
        """(3,) float64 block velocity vx, vy (px/s) and angular velocity (rad/s)."""
        block = self._env.block
        return np.array([block.velocity.x, block.velocity.y, block.angular_velocity], dtype=np.float64)

    def render(self, size: int = 96) -> np.ndarray:
        """The scene (goal T, block, agent) as a (size, size, 3) uint8 RGB image, x right, y down."""
        screen = self._env._draw()
        return np.ascontiguousarray(self._env._get_img(screen, width=size, height=size, render_action=False))

    def close(self) -> None:
        """Release pygame resources (none are held in ``rgb_array`` mode)."""
        self._env.close()
