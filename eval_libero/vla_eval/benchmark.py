"""The harness's moving-target benchmarks as one vla-eval benchmark: :class:`MovingTargetBenchmark`.

A vla-eval config names it by import string and picks the harness benchmark with ``params.benchmark``::

    benchmarks:
      - benchmark: "eval_libero.vla_eval.benchmark:MovingTargetBenchmark"
        episodes_per_task: 5
        params: {benchmark: libero_spatial, P: 1.0, seed: 7}

What an episode is (the same as ``sgac-eval``'s, so both harnesses give the same outcome for the same actions):
vla-eval's task ``t`` is the harness task ``t`` (``params.tasks`` picks them, default all), its episode index ``e``
is the init state ``first_init + e``, the episode seed is :func:`eval_libero.core.episode_seed` of (``seed``, task,
init), and the environment is the harness's own (:meth:`eval_libero.benchmarks.base.Benchmark.make_env`), reset to
(init, seed, P) — LIBERO: the plate at P cm/s along the heading the seed draws; Push-T: the block moved by P px
per control step. Success is the harness's (LIBERO's ``check_success``; Push-T coverage >= 0.95).

Observations are the harness's (:mod:`eval_libero.sim.conventions`: ``lowdim`` by default, what the built-in
policies read; torch tensors of the ``lerobot`` conventions travel as NumPy arrays) plus ``episode_seed`` (the
model server seeds its sampler with it, as ``sgac-eval`` does) and ``env_step`` (control steps so far). The model
server's ``observation_params`` (its policy's convention, camera size, render passes) configure the environment
unless the config sets them. Actions are ``{"actions": (D,)}`` in the benchmark's units (LIBERO: 7-d OSC deltas
and gripper; Push-T: the agent's absolute (2,) target in px); a server that adds its episode's ``model_calls`` /
``replans`` so far, or ``queried`` / ``replanned`` flags per step
(:class:`~eval_libero.vla_eval.server.SGACModelServer` sends both), gets them in the episode's metrics (the
newest count, else the flags summed; and the flags in the step rows, beside the harness's world fields: LIBERO
``gripper``, ``hand_bowl_mm``, ``bowl_plate_mm``; Push-T ``coverage``). Live mode's stale-tick hold is the
harness's idle rule (``params.idle``; LIBERO ``still``: zero motion with the gripper kept, LIBERO's no-op before
the first action; Push-T ``repeat``: the last target, the agent's position before the first).

Invariants: an episode is deterministic given (task, init, seed, P) and the actions; parameters are checked in
the constructor, so a bad value fails the run before any episode with a ``ValueError`` naming ``params.<key>``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from vla_eval.benchmarks.base import StepBenchmark, StepResult
from vla_eval.specs import GRIPPER_CLOSE_POS, LANGUAGE, POSITION_DELTA, RAW, ROTATION_AA, DimSpec

from eval_libero.benchmarks.base import BENCHMARK_NAMES, Benchmark, BenchmarkEnv, get_benchmark
from eval_libero.config import render_settings
from eval_libero.core import episode_seed
from eval_libero.run.planning import EnvSettings
from eval_libero.run.realtime import IDLE_RULES, idle_rule
from eval_libero.sim.env_defaults import check_image_size, check_render

__all__ = ["MovingTargetBenchmark", "wire_observation"]

OBS_MODES = ("lowdim", "camera")


def action_spec(bench: Benchmark) -> dict[str, DimSpec]:
    """vla-eval's description of ``bench``'s actions (:attr:`~eval_libero.benchmarks.base.Benchmark.action_space`)."""
    if bench.action_space == "eef_delta":
        return {"position": POSITION_DELTA, "rotation": ROTATION_AA, "gripper": GRIPPER_CLOSE_POS}
    return {"actions": DimSpec("actions", int(bench.action_dim), bench.action_space)}


def wire_observation(obs: Mapping[str, Any]) -> dict[str, Any]:
    """``obs`` as msgpack-able data: torch tensors become NumPy arrays (same dtype and shape), NumPy scalars Python
    numbers; strings, lists of strings and arrays pass unchanged."""
    out: dict[str, Any] = {}
    for key, value in obs.items():
        if hasattr(value, "detach") and hasattr(value, "numpy"):  # a torch tensor, without importing torch
            value = value.detach().cpu().numpy()
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


def _where(key: str) -> str:
    return f"params.{key}"


def _int(value: Any, key: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{_where(key)} must be an int >= {minimum}, got {value!r}")
    return int(value)


class MovingTargetBenchmark(StepBenchmark):
    """The harness's moving LIBERO-Spatial and moving Push-T under vla-eval (see the module docstring).

    Args:
        benchmark: the harness benchmark, ``libero_spatial`` or ``pusht``.
        P: the ``move`` level (LIBERO: plate speed, cm/s; Push-T: px per control step); 0: no motion.
        seed: the base seed (``sgac-eval --seeds``); each episode's seed derives from it, the task and the init.
        first_init: the init state of episode index 0 (LIBERO: 0-49; Push-T: any reset seed, dev 0-99).
        tasks: harness task indices to run (``None``: all; LIBERO 0-9, Push-T 0).
        max_steps: control steps per episode after the wait steps (``None``: the convention's, LIBERO 220; Push-T
            300, or 400 under move). vla-eval's own ``max_steps`` field defaults to it
            (:meth:`get_metadata`); a smaller one ends episodes earlier, counted as failures unless they succeeded.
        num_wait_steps: LIBERO's no-op steps after loading an init state (10).
        start: when the plate starts moving, ``first_step`` or ``grasp`` (LIBERO).
        convention: the observation layout (``None``: the model server's, else ``lowdim`` / ``pusht``).
        obs_mode: ``lowdim`` or ``camera`` (renders the cameras; ``None``: the model server's, else ``lowdim``).
        image_size: camera height = width, px (``None``: the server's, else the convention's).
        render: camera render passes (``parity``, ``fast``, ``lowpoly`` or a mapping; ``None``: the server's, else
            ``parity``).
        idle: live mode's stale-tick hold, ``still`` or ``repeat`` (``None``: the benchmark's first idle rule).
    """

    render_backends: ClassVar[frozenset[str]] = frozenset({"gpu", "cpu"})

    @classmethod
    def configure_render(cls, mode: str) -> dict[str, str]:
        """``cpu``: MuJoCo's OSMesa software renderer (LIBERO's cameras; Push-T draws with pygame on the CPU
        either way); ``gpu``: the harness's default (EGL)."""
        if mode == "cpu":
            from vla_eval.render import configure_mujoco_render

            return configure_mujoco_render(mode)
        if mode == "gpu":
            return {}
        return super().configure_render(mode)

    def __init__(
        self,
        benchmark: str = "libero_spatial",
        P: float = 1.0,  # noqa: N803 - the paper's name, as sgac-eval --P
        seed: int = 7,
        first_init: int = 0,
        tasks: list[int] | None = None,
        max_steps: int | None = None,
        num_wait_steps: int = 10,
        start: str = "first_step",
        convention: str | None = None,
        obs_mode: str | None = None,
        image_size: int | None = None,
        render: str | dict[str, Any] | None = None,
        idle: str | None = None,
    ) -> None:
        super().__init__()
        if benchmark not in BENCHMARK_NAMES:
            raise ValueError(f"{_where('benchmark')}: unknown benchmark {benchmark!r}; choose from "
                             f"{', '.join(BENCHMARK_NAMES)}")
        bench = get_benchmark(benchmark, _where("benchmark"))
        self.bench = bench
        self.seed = _int(seed, "seed", 0)
        self.first_init = _int(first_init, "first_init", 0)
        if tasks is None:
            tasks = list(range(bench.num_tasks))
        if not isinstance(tasks, (list, tuple)) or not tasks:
            raise ValueError(f"{_where('tasks')} must be a non-empty list of task indices, got {tasks!r}")
        for t in tasks:
            if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < bench.num_tasks:
                raise ValueError(f"{_where('tasks')}: task must be an int in [0, {bench.num_tasks}) for "
                                 f"{bench.title}, got {t!r}")
        self.tasks = [int(t) for t in dict.fromkeys(tasks)]
        if obs_mode is not None and obs_mode not in OBS_MODES:
            raise ValueError(f"{_where('obs_mode')} must be one of {', '.join(OBS_MODES)}, got {obs_mode!r}")
        self.obs_mode = obs_mode or "lowdim"
        if image_size is not None and (problem := check_image_size(image_size)):
            raise ValueError(f"{_where('image_size')} {problem}, got {image_size!r}")
        if render is not None and (problem := check_render(render)):
            raise ValueError(f"{_where('render')} {problem}, got {render!r}")
        if max_steps is not None:
            _int(max_steps, "max_steps", 1)
        _int(num_wait_steps, "num_wait_steps", 0)
        if convention is None:
            convention = bench.conventions[0]
        kwargs: dict[str, Any] = {
            "benchmark": benchmark, "convention": convention, "max_steps": max_steps, "num_wait_steps": num_wait_steps,
            "image_size": image_size, "start": start, "render": render_settings(render or "parity"),
        }
        try:
            self.settings = EnvSettings(**kwargs)
        except ValueError as exc:
            raise ValueError(f"params: {exc}") from None
        if isinstance(P, bool) or not isinstance(P, (int, float)) or not math.isfinite(P):
            raise ValueError(f"{_where('P')}: the move level P must be a finite number >= 0 ({bench.move_unit}), "
                             f"got {P!r}")
        self.P = bench.check_level(float(P), _where("P"), self.settings)
        if idle is None:
            idle = bench.idle_actions[0]
        if idle not in IDLE_RULES or idle not in bench.idle_actions:
            raise ValueError(f"{_where('idle')} must be one of {', '.join(bench.idle_actions)} for {bench.title}, "
                             f"got {idle!r}")
        self.idle = idle
        self._env: BenchmarkEnv | None = None
        self._episode: dict[str, Any] = {}
        self._counts: dict[str, int] = {}

    # ------------------------------------------------------------------ identity
    def get_tasks(self) -> list[dict[str, Any]]:
        """One vla-eval task per harness task: ``name`` (``libero_spatial/task_0``...), ``task_index``."""
        return [{"name": f"{self.bench.name}/task_{t}", "task_index": t, "suite": self.bench.name} for t in self.tasks]

    def get_metadata(self) -> dict[str, Any]:
        """``max_steps`` (the harness's episode limit; Push-T's per level), ``max_episodes_per_task`` (LIBERO's
        50 init states from ``first_init``) and the run's identity (benchmark, P, seed, first init)."""
        limit = self.settings.max_steps
        if limit is None:  # Push-T: the env's own limit, 300 steps, 400 under move
            from eval_libero.benchmarks.pusht.env import MAX_STEPS, MAX_STEPS_PERTURBED

            limit = MAX_STEPS_PERTURBED if self.P > 0 else MAX_STEPS
        top = self.bench.num_init_states
        out: dict[str, Any] = {
            "max_steps": int(limit), "benchmark": self.bench.name, "P": self.P, "move_unit": self.bench.move_unit,
            "seed": self.seed, "first_init": self.first_init, "control_hz": self.bench.control_hz,
        }
        if top is not None:
            out["max_episodes_per_task"] = top - self.first_init
        return out

    def get_metric_keys(self) -> dict[str, str]:
        """``success`` (rate), the server's ``model_calls`` / ``replans`` per episode, Push-T's coverage."""
        keys = {"success": "mean", "model_calls": "mean", "replans": "mean"}
        keys.update(dict.fromkeys(self.bench.outcome_metrics, "mean"))
        return keys

    def get_action_spec(self) -> dict[str, DimSpec]:
        return action_spec(self.bench)

    def get_observation_spec(self) -> dict[str, DimSpec]:
        spec = {"observation.state": RAW, "observation.environment_state": RAW}
        if self.bench.instructed:
            spec["task"] = LANGUAGE
        return spec

    # ------------------------------------------------------------------ episodes
    def _init_of(self, task: Mapping[str, Any]) -> int:
        episode = int(task.get("episode_idx", 0))
        init = self.first_init + episode
        top = self.bench.num_init_states
        if top is not None and init >= top:
            raise ValueError(
                f"episode {episode} of task {task.get('name')!r}: init state {init} (params.first_init "
                f"{self.first_init} + episode) is past {self.bench.title}'s {top} per task; lower episodes_per_task"
            )
        return init

    def reset(self, task: dict[str, Any]) -> Any:
        index = int(task["task_index"])
        init = self._init_of(task)
        seed = episode_seed(self.seed, index, init)
        if self._env is None or self._env.task != index:
            if self._env is not None:
                self._env.close()
                self._env = None
            self._env = self.bench.make_env(index, self.obs_mode, self.settings)
        obs = self._env.reset(init, seed, self.P)
        self._episode = {"task": index, "init": init, "seed": seed, "step": 0}
        self._counts = {"model_calls": 0, "replans": 0}
        self._frame()
        return obs

    def _frame(self) -> None:
        if self.obs_mode == "camera" and self._env is not None:
            self._recorder.record_video(self._env.video_frame())

    def step(self, action: dict[str, Any]) -> StepResult:
        env = self._env
        if env is None:
            raise RuntimeError("MovingTargetBenchmark.step before reset")
        raw = action.get("actions", action.get("action"))
        if raw is None:
            raise ValueError(f"the model server's action has no 'actions' entry (keys: {sorted(action)})")
        act = np.asarray(raw, dtype=np.float32).reshape(-1)
        if act.shape[0] != self.bench.action_dim:
            raise ValueError(f"{self.bench.title} takes {self.bench.action_dim}-d actions, got shape {act.shape}")
        flags = {k: bool(action[k]) for k in ("queried", "replanned") if k in action}
        for key, flag in (("model_calls", "queried"), ("replans", "replanned")):
            total = action.get(key)
            if isinstance(total, int) and not isinstance(total, bool):  # the server's count so far
                self._counts[key] = max(self._counts[key], total)
            else:
                self._counts[key] += int(flags.get(flag, False))
        world = env.world(act)
        result = env.step(act)
        self._episode["step"] += 1
        self._recorder.record_step(action=act, done=bool(result.done), success=bool(result.success), **flags,
                                   **world)
        self._frame()
        return StepResult(obs=result.obs, reward=float(result.success), done=bool(result.done),
                          info={"success": bool(result.success)})

    def make_obs(self, raw_obs: Any, task: dict[str, Any]) -> dict[str, Any]:
        obs = wire_observation(raw_obs)
        obs["episode_seed"] = int(self._episode["seed"])
        obs["env_step"] = int(self._episode["step"])
        return obs

    def get_step_result(self, step_result: StepResult) -> dict[str, Any]:
        out: dict[str, Any] = {"success": bool(step_result.info.get("success", False))}
        if self._env is not None:
            out.update(self._env.outcome())
        out.update(self._counts)
        out.update({k: self._episode[k] for k in ("init", "seed")})
        return out

    def get_hold_action(self, last_action: dict[str, Any] | None) -> dict[str, Any]:
        """The harness's idle rule (``params.idle``) on the last fresh action; before the first, the benchmark's
        hold (Push-T: the agent's position) or LIBERO's no-op."""
        import torch

        env = self._env
        first = None
        if env is not None and env.holds:
            first = lambda: torch.as_tensor(env.hold_action(), dtype=torch.float32)  # noqa: E731
        rule = idle_rule(self.idle, first)  # type: ignore[arg-type]
        last = None
        if last_action is not None:
            last = torch.as_tensor(np.asarray(last_action.get("actions"), dtype=np.float32).reshape(-1))
        if last is None and env is None:  # vla-eval's up-front check, before any episode
            return {"actions": np.zeros(self.bench.action_dim, dtype=np.float32)}
        return {"actions": rule(last).numpy().astype(np.float32)}

    def render(self) -> np.ndarray | None:
        return None if self._env is None else self._env.video_frame()

    def cleanup(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
