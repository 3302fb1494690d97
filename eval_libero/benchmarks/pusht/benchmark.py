"""Push-T behind the harness's benchmark interface: ``sgac-eval --benchmark pusht``.

One task (0); init state ``i`` is :class:`~eval_libero.benchmarks.pusht.env.PushTEnv`'s reset seed ``i`` (Diffusion
Policy's seeded initial state; development 0–99, reporting 100–399, the demonstrations' 100000+ never evaluated);
the observation convention ``pusht`` (``observation.environment_state`` = 9 block keypoints, ``observation.state``
= the agent, px); the built-in policy ``--policy pusht``.

* ``move``: the block moved by (+P, +P) px after every control step, as BID's ``perturb_level`` (P in px per
  control step); the episode limit is 400 control steps under ``move`` (``eval_bid.py``), else 300 (DP's), unless
  ``env.max_steps`` sets one.
* World fields per trace step (before the action): ``coverage`` (3 decimals), the coverage curve. Outcome
  fields: ``max_coverage`` and ``final_coverage`` (4 decimals; DP's and BID's score is
  ``min(1, max_coverage / 0.95)``), and ``success`` = coverage ≥ 0.95 (the episode stops there).
* Actions (2,) are the agent's absolute target in px, not clipped (as DP); a non-finite action is refused by the
  environment and ends the episode as an error.
* Real time (``--realtime``): a control step is 100 ms (10 Hz), so a call of L ms spans ⌈L / 100⌉ steps; the idle
  action repeats the last target (``env.realtime.idle: repeat``; ``still``, a zero target, is refused) and before
  the first action holds the agent where it is (:meth:`PushTBenchmarkEnv.hold_action`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from eval_libero.benchmarks.base import Benchmark, BenchmarkEnv, EnvStep

if TYPE_CHECKING:
    from eval_libero.benchmarks.pusht.env import PushTEnv
    from eval_libero.run.planning import EnvSettings

__all__ = ["PushT", "PushTBenchmarkEnv", "pusht_observation"]

COVERAGE_DIGITS = 4
TRACE_DIGITS = 3
VIDEO_SIZE = 256


def pusht_observation(obs: np.ndarray) -> dict[str, Any]:
    """The ``pusht`` convention from the env's (20,) observation: keypoints (18,) and agent (2,), float32."""
    obs = np.asarray(obs, dtype=np.float32)
    return {"observation.environment_state": obs[:18].copy(), "observation.state": obs[18:20].copy()}


class PushTBenchmarkEnv(BenchmarkEnv):
    """A :class:`~eval_libero.benchmarks.pusht.env.PushTEnv` rebuilt per move level (its perturbation is fixed at
    construction), tracking the episode's coverage."""

    task = 0

    def __init__(self, settings: EnvSettings) -> None:
        self._settings = settings
        self._env: PushTEnv | None = None
        self._P: float | None = None
        self.max_coverage = 0.0

    @property
    def native(self) -> PushTEnv | None:
        return self._env

    def reset(self, init: int, seed: int, P: float) -> dict[str, Any]:  # noqa: N803
        from eval_libero.benchmarks.pusht.env import PushTEnv

        if self._env is None or self._P != P:
            if self._env is not None:
                self._env.close()
            self._env = PushTEnv(perturbation=f"move:{float(P)}" if P > 0 else None,
                                 max_steps=self._settings.max_steps)
            self._P = P
        obs = self._env.reset(int(init))
        self.max_coverage = float(self._env.coverage)
        return pusht_observation(obs)

    def step(self, action: np.ndarray) -> EnvStep:
        assert self._env is not None, "reset() first"
        result = self._env.step(np.asarray(action, dtype=np.float64))
        self.max_coverage = max(self.max_coverage, float(result.coverage))
        return EnvStep(obs=pusht_observation(result.obs), done=bool(result.done), success=bool(self._env.success))

    def world(self, action: np.ndarray) -> dict[str, Any]:
        assert self._env is not None, "reset() first"
        return {"coverage": round(float(self._env.coverage), TRACE_DIGITS)}

    holds = True

    def hold_action(self) -> np.ndarray:
        """The agent's current position (2,) px: a target there holds it still (an absolute action)."""
        assert self._env is not None, "reset() first"
        return self._env.agent_pos.astype(np.float32)

    def outcome(self) -> dict[str, Any]:
        assert self._env is not None, "reset() first"
        return {
            "max_coverage": round(self.max_coverage, COVERAGE_DIGITS),
            "final_coverage": round(float(self._env.coverage), COVERAGE_DIGITS),
        }

    def video_frame(self) -> np.ndarray | None:
        return None if self._env is None else self._env.render(VIDEO_SIZE)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


class PushT(Benchmark):
    """Diffusion Policy's low-dim Push-T with BID's moving block (see the module docstring)."""

    name = "pusht"
    title = "Push-T"
    num_tasks = 1
    num_init_states = None
    conventions = ("pusht",)
    default_policy = "pusht"
    move_unit = "px per control step"
    control_hz = 10
    idle_actions = ("repeat",)
    action_dim = 2
    action_space = "absolute_xy_px"
    outcome_metrics = ("max_coverage", "final_coverage")
    shortest_episode = 300
    run_defaults = {"tasks": [0], "levels": [0.0, 1.0, 2.0, 3.0], "episodes": 100}  # noqa: RUF012
    quick_defaults = {"tasks": [0], "levels": [0.0, 2.0], "episodes": 3}  # noqa: RUF012

    def make_env(self, task: int, obs_mode: str, settings: EnvSettings) -> PushTBenchmarkEnv:
        if task != 0:
            raise ValueError(f"--tasks: Push-T has one task (0), got {task}")
        return PushTBenchmarkEnv(settings)

    def outcome_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        """LIBERO's wait steps, plate start, plate bounds, render passes and camera size do not exist here."""
        libero_only = ("num_wait_steps", "start", "bounds", "render", "image_size")
        return {k: v for k, v in settings.items() if k not in libero_only}
