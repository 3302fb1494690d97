"""LIBERO-Spatial as the harness runs it: OpenVLA-OFT conventions plus the moving-target perturbation.

One :class:`LiberoSpatialEnv` wraps one of the 10 LIBERO-Spatial tasks (all "pick up the black bowl … and place it
on the plate"). Conventions (OpenVLA-OFT's LIBERO evaluation): 50 fixed init states per task, 10 no-op wait steps
after loading one (objects settle ~7 cm), at most 220 control steps for libero_spatial, success = LIBERO's
``check_success`` (the goal ``On(akita_black_bowl_1, plate_1)``). Control runs at 20 Hz; actions are 7-d
(OSC pose deltas in [−1, 1]: xyz, axis-angle rotation, then the gripper: −1 open, +1 close).

The observation dict returned by :meth:`LiberoSpatialEnv.reset` and :meth:`LiberoSpatialEnv.step` follows the
env's observation ``convention`` (:mod:`eval_libero.sim.conventions`): ``lowdim`` (below, the default), ``lerobot``
(exactly what LeRobot's LIBERO env and processor hand a policy) or ``oft`` (OpenVLA-OFT's inputs). The ``lowdim``
dict (numpy, unbatched):

=================================  ==========  =====================================================================
key                                shape       content
=================================  ==========  =====================================================================
``observation.state``              (9,)        end-effector position (m, world) 3, quaternion (xyzw) 4, finger qpos 2
``observation.environment_state``  (45,)       per object pos 3 + quat 4 (bowl 1, bowl 2, cookies, ramekin, plate),
                                               then the task id one-hot (10)
``task``                           str         the task's language instruction
``task_index``                     int         0 … 9
``observation.images.agentview``   (S, S, 3)   ``obs_mode="camera"`` only: uint8 RGB, upright (LIBERO renders
``observation.images.wrist``                   images upside down; they are rotated 180° here, as OFT does)
=================================  ==========  =====================================================================
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

import numpy as np

from eval_libero.sim.conventions import (
    CONVENTION_DEFAULTS,
    LEROBOT_CONVENTIONS,
    Convention,
    LeRobotObservation,
    check_convention,
    lowdim_observation,
    oft_observation,
)
from eval_libero.sim.moving_target import MovingTarget
from eval_libero.sim.render import PARITY, RenderSettings
from eval_libero.sim.tasks import (
    ACTION_DIM,
    NOOP_ACTION,
    NUM_WAIT_STEPS,
    OBJECT_NAMES,
    _suite,
    check_task,
)

__all__ = [
    "LiberoSpatialEnv",
    "ObsMode",
    "SimulationError",
    "StepResult",
    "task_language",
]

ObsMode = Literal["lowdim", "camera"]


class SimulationError(RuntimeError):
    """The simulation produced non-finite values (the episode is recorded as a failure)."""


def task_language(task: int) -> str:
    """The language instruction of LIBERO-Spatial task ``task``."""
    return str(_suite().get_task(check_task(task)).language)


@cache
def _init_states(task: int) -> np.ndarray:
    return np.asarray(_suite().get_task_init_states(task))


@dataclass(frozen=True)
class StepResult:
    """One control step's outcome."""

    obs: dict[str, Any]
    success: bool
    done: bool


class LiberoSpatialEnv:
    """One LIBERO-Spatial task, offline, without stdin prompts.

    Args:
        task: task index in [0, 10).
        obs_mode: ``"lowdim"`` (no rendering; the CPU default) or ``"camera"`` (adds agentview and wrist RGB).
            The ``lerobot`` and ``oft`` conventions always render: they need ``"camera"``.
        image_size: camera height = width in pixels; ``None``: the convention's (128 lowdim, 360 lerobot,
            256 oft).
        max_steps: control steps per episode after the wait steps; ``None``: the convention's (220 lowdim and
            oft, as OFT's libero_spatial setting; 280 lerobot, as LeRobot's).
        num_wait_steps: no-op steps after loading an init state (not counted in ``max_steps``).
        convention: the observation layout (:mod:`eval_libero.sim.conventions`).
        render: the cameras' optional render passes (:mod:`eval_libero.sim.render`; default LIBERO's own scene).

    Attributes:
        steps: control steps taken in the current episode (wait steps excluded).
        target: the episode's :class:`MovingTarget`, or ``None`` when static.
        convention: the observation convention.
    """

    def __init__(
        self,
        task: int,
        obs_mode: ObsMode = "lowdim",
        image_size: int | None = None,
        max_steps: int | None = None,
        num_wait_steps: int = NUM_WAIT_STEPS,
        convention: Convention = "lowdim",
        render: RenderSettings = PARITY,
    ) -> None:
        self.task = check_task(task)
        if not isinstance(render, RenderSettings):
            raise ValueError(f"render must be RenderSettings, got {render!r}")
        self.render = render
        self.convention: Convention = check_convention(convention, "convention")
        defaults = CONVENTION_DEFAULTS[convention]
        if obs_mode not in ("lowdim", "camera"):
            raise ValueError(f"obs_mode must be 'lowdim' or 'camera', got {obs_mode!r}")
        if defaults.renders and obs_mode != "camera":
            raise ValueError(f"the {convention!r} observation convention renders both cameras: obs_mode must be "
                             f"'camera', got {obs_mode!r}")
        image_size = defaults.render_size if image_size is None else image_size
        max_steps = defaults.max_steps if max_steps is None else max_steps
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 8:
            raise ValueError(f"image_size must be an int >= 8 (pixels), got {image_size!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
        if not isinstance(num_wait_steps, int) or num_wait_steps < 0:
            raise ValueError(f"num_wait_steps must be an int >= 0, got {num_wait_steps!r}")
        self.obs_mode: ObsMode = obs_mode
        self.image_size = image_size
        self.max_steps = max_steps
        self.num_wait_steps = num_wait_steps
        suite = _suite()
        from libero.libero import get_libero_path
        from libero.libero.envs.env_wrapper import ControlEnv

        info = suite.get_task(self.task)
        self.language = str(info.language)
        bddl = os.path.join(get_libero_path("bddl_files"), info.problem_folder, info.bddl_file)
        camera = obs_mode == "camera"
        self._env = ControlEnv(
            bddl_file_name=bddl,
            use_camera_obs=camera,
            has_renderer=False,
            has_offscreen_renderer=camera,
            camera_heights=image_size,
            camera_widths=image_size,
        )
        self._init_states = _init_states(self.task)
        self._lerobot = (
            LeRobotObservation(self.task, self._env, image_size, objects=convention == "lerobot_objects")
            if convention in LEROBOT_CONVENTIONS else None
        )
        self.steps = 0
        self.target: MovingTarget | None = None
        self._last_raw: dict[str, Any] = {}

    # ------------------------------------------------------------------ access for experts and perturbations
    @property
    def raw(self) -> Any:
        """The inner robosuite/LIBERO environment (``sim``, ``objects_dict``, ``check_contact``)."""
        return self._env.env

    @property
    def sim(self) -> Any:
        """The MuJoCo sim wrapper of the current episode."""
        return self._env.env.sim

    @property
    def raw_obs(self) -> dict[str, Any]:
        """LIBERO's own observation dict from the last reset/step."""
        return self._last_raw

    @property
    def num_init_states(self) -> int:
        return int(self._init_states.shape[0])

    def check_success(self) -> bool:
        """LIBERO's success predicate for the current sim state."""
        return bool(self._env.check_success())

    def save_state(self) -> dict[str, Any]:
        """Snapshot of the simulation, the gripper's smoothed command and the episode bookkeeping.

        For look-ahead planning (the scripted expert rehearses grasps); see :meth:`restore_state`.
        """
        import mujoco

        data = self.sim.data._data
        copy = mujoco.MjData(self.sim.model._model)
        mujoco.mj_copyData(copy, self.sim.model._model, data)
        return {
            "mjdata": copy,
            "raw_obs": dict(self._last_raw),
            "steps": self.steps,
            "timestep": self.raw.timestep,
            "target": self.target,
            "grippers": [np.array(robot.gripper.current_action) for robot in self.raw.robots],
        }

    def restore_state(self, state: dict[str, Any]) -> None:
        """Return exactly to a :meth:`save_state` snapshot (all of MuJoCo's data, warm starts included, so the
        continuation is bit-identical)."""
        import mujoco

        mujoco.mj_copyData(self.sim.data._data, self.sim.model._model, state["mjdata"])
        self._last_raw = state["raw_obs"]
        self.steps = state["steps"]
        self.raw.timestep = state["timestep"]
        self.target = state["target"]
        for robot, action in zip(self.raw.robots, state["grippers"], strict=True):
            robot.gripper.current_action = np.array(action)

    # ------------------------------------------------------------------ episode
    def reset(self, init_index: int | None, seed: int = 0, target: MovingTarget | None = None) -> dict[str, Any]:
        """Load init state ``init_index``, run the wait steps, attach the moving ``target``; returns the obs.

        ``init_index=None`` loads none of LIBERO's 50 fixed init states: the object placements are sampled from the
        task's BDDL regions by LIBERO's own placement samplers, seeded by ``seed`` (so the scene is reproducible).
        Training demonstrations use these, so that every fixed init state stays held out for evaluation.
        """
        if init_index is not None:
            if isinstance(init_index, bool) or not isinstance(init_index, (int, np.integer)):
                raise ValueError(f"init_index must be an int or None, got {init_index!r}")
            if not 0 <= int(init_index) < self.num_init_states:
                raise ValueError(f"init_index must lie in [0, {self.num_init_states}), got {init_index!r}")
        self._env.seed(int(seed))
        if init_index is None:
            np.random.seed(int(seed) % (2**32))  # robosuite's placement samplers draw from numpy's global generator
        raw = self._env.reset()
        if not self.render.is_parity:  # a hard reset rebuilt the model: switch the passes off, then render anew
            self.render.apply(self.sim.model)
            if self.obs_mode == "camera":
                context = self.sim._render_context_offscreen
                if context is not None:
                    self.render.apply_to_renderer(self.sim.model._model, context.con)
                if init_index is None and self.num_wait_steps == 0:
                    # nothing below renders again. (A forced update advances robosuite's observable timers, so it
                    # is skipped otherwise: episodes stay bit-identical to LIBERO's scene and to low-dim runs.)
                    raw = self._env.env._get_observations(force_update=True)
        if init_index is not None:
            raw = self._env.set_init_state(self._init_states[int(init_index)])
        for _ in range(self.num_wait_steps):
            raw, _, _, _ = self._env.step(NOOP_ACTION)
        self._check_finite(raw)
        self._last_raw = raw
        self.steps = 0
        self.target = target
        if target is not None:
            target.attach(self.raw)
        return self._observation(raw)

    def step(self, action: np.ndarray) -> StepResult:
        """Apply one 7-d action (clipped to [−1, 1]); moves the target first. Raises :class:`SimulationError`."""
        act = np.asarray(action, dtype=np.float64).reshape(-1)
        if act.shape != (ACTION_DIM,):
            raise ValueError(f"action must have {ACTION_DIM} values, got shape {np.shape(action)}")
        if not np.isfinite(act).all():
            raise SimulationError(f"non-finite action {act.tolist()}")
        if self.target is not None:
            self.target.before_step()
        raw, _, done, _ = self._env.step(np.clip(act, -1.0, 1.0))
        self._check_finite(raw)
        self._last_raw = raw
        self.steps += 1
        success = bool(done) or self.check_success()
        return StepResult(obs=self._observation(raw), success=success, done=success or self.steps >= self.max_steps)

    def video_frame(self) -> np.ndarray | None:
        """The agentview camera of the last reset/step, upright (S, S, 3) uint8, in every convention (``None``
        when the env does not render)."""
        image = self._last_raw.get("agentview_image")
        return None if image is None else np.ascontiguousarray(image[::-1, ::-1])

    def close(self) -> None:
        """Free the simulator (idempotent)."""
        lerobot = getattr(self, "_lerobot", None)
        if lerobot is not None:
            lerobot.detach()
        env = getattr(self, "_env", None)
        if env is not None and hasattr(env, "env"):
            env.close()

    def __enter__(self) -> LiberoSpatialEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ observations
    @staticmethod
    def _check_finite(raw: dict[str, Any]) -> None:
        for key in ("robot0_eef_pos", "robot0_joint_pos", "object-state"):
            value = raw.get(key)
            if value is not None and not np.isfinite(value).all():
                raise SimulationError(f"simulation diverged: {key} has non-finite values")

    def _observation(self, raw: dict[str, Any]) -> dict[str, Any]:
        if self._lerobot is not None:
            return self._lerobot(raw)
        if self.convention == "oft":
            return oft_observation(raw, self.language, self.task)
        return lowdim_observation(raw, self.language, self.task, OBJECT_NAMES, self.obs_mode == "camera")
