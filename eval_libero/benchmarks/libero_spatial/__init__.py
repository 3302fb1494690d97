"""LIBERO-Spatial behind the harness's benchmark interface: the moving plate, OpenVLA-OFT's conventions.

The simulator wrapper, tasks, conventions and the moving target live in :mod:`eval_libero.sim`
(:class:`~eval_libero.sim.env.LiberoSpatialEnv`, :class:`~eval_libero.sim.moving_target.MovingTarget`); this
folder states what the harness needs of them:

* 10 tasks × 50 fixed init states; the observation conventions ``lowdim``, ``lerobot``, ``lerobot_objects``,
  ``oft``; the built-in policy ``--policy default``;
* ``move``: the plate at P cm/s along a heading drawn from the episode seed
  (:func:`~eval_libero.sim.moving_target.heading_from_seed`), starting per ``EnvSettings.start``, bouncing inside
  ``EnvSettings.bounds``; a level above :func:`~eval_libero.sim.moving_target.max_plate_speed` is refused;
* the trace's world fields per step (observed before the action): the executed gripper command's sign (±1, 0),
  the hand–bowl and bowl–plate distances in mm (``None`` when the simulator reports no position); no outcome
  fields beyond ``success`` (LIBERO's ``check_success``).

Records are the ones the harness wrote before the interface existed, field for field.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from eval_libero.benchmarks.base import Benchmark, BenchmarkEnv, EnvStep

if TYPE_CHECKING:
    from eval_libero.run.planning import EnvSettings
    from eval_libero.sim.env import LiberoSpatialEnv

__all__ = ["LiberoSpatial", "LiberoSpatialBenchmarkEnv"]


class LiberoSpatialBenchmarkEnv(BenchmarkEnv):
    """One :class:`~eval_libero.sim.env.LiberoSpatialEnv` with the run's moving-target settings."""

    def __init__(self, env: LiberoSpatialEnv, settings: EnvSettings) -> None:
        self.env = env
        self.task = env.task
        self._settings = settings

    @property
    def native(self) -> LiberoSpatialEnv:
        return self.env

    def reset(self, init: int, seed: int, P: float) -> dict[str, Any]:  # noqa: N803
        from eval_libero.sim.moving_target import MovingTarget, heading_from_seed

        s = self._settings
        target = None
        if P > 0:
            target = MovingTarget(P, heading_from_seed(seed), start=s.start, bounds=s.bounds)
        return self.env.reset(init, seed=seed % (2**31), target=target)  # the simulator takes 31-bit seeds

    def step(self, action: np.ndarray) -> EnvStep:
        result = self.env.step(action)
        return EnvStep(obs=result.obs, done=bool(result.done), success=bool(result.success))

    def world(self, action: np.ndarray) -> dict[str, Any]:
        raw = self.env.raw_obs
        gripper = float(action[-1])
        sign = 1 if gripper > 0 else -1 if gripper < 0 else 0

        def mm(a: str, b: str) -> int | None:
            if a not in raw or b not in raw:
                return None
            return round(1000 * float(np.linalg.norm(np.asarray(raw[a]) - np.asarray(raw[b]))))

        return {
            "gripper": sign,
            "hand_bowl_mm": mm("robot0_eef_pos", "akita_black_bowl_1_pos"),
            "bowl_plate_mm": mm("akita_black_bowl_1_pos", "plate_1_pos"),
        }

    def video_frame(self) -> np.ndarray | None:
        return self.env.video_frame()

    def close(self) -> None:
        self.env.close()


class LiberoSpatial(Benchmark):
    """LIBERO-Spatial with the moving plate (see the module docstring)."""

    name = "libero_spatial"
    title = "LIBERO"
    num_tasks = 10
    num_init_states = 50
    conventions = ("lowdim", "lerobot", "lerobot_objects", "oft")
    default_policy = "default"
    move_unit = "cm/s"
    control_hz = 20
    idle_actions = ("still", "repeat")
    action_dim = 7
    action_space = "eef_delta"
    instructed = True

    def check_level(self, P: float, where: str = "--P", settings: EnvSettings | None = None) -> float:  # noqa: N803
        """A finite plate speed >= 0 cm/s that the plate bounds hold in one control step."""
        from eval_libero.sim.moving_target import CONTROL_PERIOD_S, Bounds, max_plate_speed

        level = super().check_level(P, where)
        top = max_plate_speed(settings.bounds if settings is not None else Bounds())
        if level > top:
            raise ValueError(
                f"{where}: plate speed {level:g} cm/s exceeds {top:g} cm/s, the most the plate bounds "
                f"(moving_target.bounds) hold in one {CONTROL_PERIOD_S * 1000:g} ms control step"
            )
        return level

    def make_env(self, task: int, obs_mode: str, settings: EnvSettings) -> LiberoSpatialBenchmarkEnv:
        from eval_libero.sim.env import LiberoSpatialEnv

        s = settings
        env = LiberoSpatialEnv(
            task, obs_mode, s.image_size, s.max_steps, s.num_wait_steps, convention=s.convention,  # type: ignore[arg-type]
            render=s.render,
        )
        return LiberoSpatialBenchmarkEnv(env, settings)
