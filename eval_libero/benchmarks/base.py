"""The benchmark interface the harness owns: what a benchmark is to the episode loop, the CLI and the records.

A benchmark is one folder under :mod:`eval_libero.benchmarks` with a :class:`Benchmark` subclass registered here by
name (:data:`BENCHMARKS`, imported lazily: a LIBERO run never imports pymunk, a Push-T run never imports MuJoCo).
The loop, the methods, records, resume, batching, Ray and the report machinery are shared; a benchmark supplies:

* **identity**: its tasks (``num_tasks``) and init states (``num_init_states``; ``None``: unbounded, e.g. reset
  seeds), the observation conventions its environment can hand a policy (``conventions``, checked against the
  policy before any episode runs), its built-in policy (``default_policy``);
* **perturbations** as named kinds (``move``: the moving target at level P, in ``move_unit``; ``noise``: BID's
  temporally correlated action noise, :mod:`eval_libero.benchmarks.noise`), with :meth:`Benchmark.check_level`
  refusing a level the benchmark cannot run before any episode;
* **environments** (:class:`BenchmarkEnv`): reset to an init state with a seed and a move level, step one action,
  the per-step world fields a record's trace keeps, the outcome fields a record carries, a video frame.

Invariants: an environment is deterministic given (task, init, seed, P) and the actions; :meth:`BenchmarkEnv.step`
reports ``done`` once (the loop stops stepping it); the world and outcome fields are JSON data (ints, floats,
``None``), and their keys are fixed per benchmark (records of one benchmark share one schema).
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

if TYPE_CHECKING:
    from eval_libero.run.planning import EnvSettings

__all__ = [
    "BENCHMARKS",
    "BENCHMARK_NAMES",
    "DEFAULT_BENCHMARK",
    "Benchmark",
    "BenchmarkEnv",
    "EnvStep",
    "get_benchmark",
]

DEFAULT_BENCHMARK = "libero_spatial"

BENCHMARKS: dict[str, str] = {
    "libero_spatial": "eval_libero.benchmarks.libero_spatial:LiberoSpatial",
    "pusht": "eval_libero.benchmarks.pusht.benchmark:PushT",
}
"""Benchmark name → ``module:class`` of its :class:`Benchmark` (one folder each)."""

BENCHMARK_NAMES: tuple[str, ...] = tuple(BENCHMARKS)


@dataclass(frozen=True)
class EnvStep:
    """What :meth:`BenchmarkEnv.step` returns: the observation after the action (the policy's convention), whether
    the episode ended (success or the step limit) and whether it succeeded."""

    obs: dict[str, Any]
    done: bool
    success: bool


class BenchmarkEnv(ABC):
    """One environment of a benchmark, reused across episodes of one task (see the module docstring)."""

    task: int

    @abstractmethod
    def reset(self, init: int, seed: int, P: float) -> dict[str, Any]:  # noqa: N803 - P is the paper's name
        """Start the episode of init state ``init``; ``seed`` (the episode's, an int >= 0) seeds whatever the
        benchmark draws (LIBERO: the plate's heading, and the simulator with ``seed % 2**31``); ``P`` is the ``move``
        level (0: no motion). Returns the first observation."""

    @abstractmethod
    def step(self, action: np.ndarray) -> EnvStep:
        """One control step with ``action`` (``(action_dim,)`` float, the benchmark's units)."""

    @abstractmethod
    def world(self, action: np.ndarray) -> dict[str, Any]:
        """Before ``action`` runs: the per-step fields a record's trace keeps of the world (JSON scalars; the same
        keys at every step)."""

    holds: bool = False
    """The environment has its own hold action before a row's first action (:meth:`hold_action`); the loop asks
    for it only then, since it is known only after a reset."""

    def hold_action(self) -> np.ndarray | None:
        """The action that keeps the robot where it is now, for the real-time idle before the first action
        (``None``: the benchmark has none; the idle rule's own is used, e.g. LIBERO's zero motion)."""
        return None

    def outcome(self) -> dict[str, Any]:
        """After the episode: the record fields the benchmark adds to ``success`` (e.g. Push-T's coverage)."""
        return {}

    def video_frame(self) -> np.ndarray | None:
        """An RGB frame ``(H, W, 3)`` uint8 of the current state for the episode's video (``None``: none)."""
        return None

    @property
    def native(self) -> Any:
        """The benchmark's own environment object (what a scripted policy of that benchmark binds to)."""
        return self

    def close(self) -> None:
        """Release the simulator."""


class Benchmark(ABC):
    """A benchmark's identity, perturbations and environments (see the module docstring)."""

    name: ClassVar[str]
    title: ClassVar[str]
    """How messages and pages name it."""
    num_tasks: ClassVar[int]
    num_init_states: ClassVar[int | None]
    """Init states per task (``None``: any int >= 0, e.g. reset seeds)."""
    conventions: ClassVar[tuple[str, ...]]
    """Observation conventions (:mod:`eval_libero.sim.conventions`) its environments provide."""
    default_policy: ClassVar[str]
    """The ``--policy`` value of its built-in policy."""
    move_unit: ClassVar[str]
    """The unit of the ``move`` level P."""
    action_dim: ClassVar[int]
    action_space: ClassVar[str]
    """What an action means: ``eef_delta`` (LIBERO's 7-D end-effector delta: position, axis-angle rotation,
    gripper) or ``absolute_xy_px`` (Push-T's 2-D agent target in pixels)."""
    instructed: ClassVar[bool] = False
    """Its observations carry a language instruction (``task``)."""
    outcome_metrics: ClassVar[tuple[str, ...]] = ()
    """Per-episode numbers its records carry beside ``success`` (Push-T: ``max_coverage``, ``final_coverage``)."""
    control_hz: ClassVar[int]
    """Control steps per second of simulated time (the real-time mode's control period, an episode video's frame
    rate)."""
    idle_actions: ClassVar[tuple[str, ...]]
    """The real-time idle rules (``env.realtime.idle``) that hold this benchmark's robot still: ``still`` (a zero
    action) is safe for delta actions only, ``repeat`` (the last action) for absolute targets."""
    shortest_episode: ClassVar[int | None] = None
    """Control steps of its shortest episode when ``env.max_steps`` is null and the benchmark sets the limit per
    episode (Push-T: 300, 400 under move); ``None``: the settings always carry one."""
    run_defaults: ClassVar[dict[str, Any]] = {}
    """What replaces the built-in config's LIBERO run defaults (``tasks``, ``levels``, ``episodes``...) when this
    benchmark runs without a ``--config``."""
    quick_defaults: ClassVar[dict[str, Any]] = {}
    """What replaces :data:`~eval_libero.config.QUICK_RUN`'s values for ``sgac-eval --benchmark NAME`` alone."""

    def check_level(self, P: float, where: str = "--P", settings: EnvSettings | None = None) -> float:  # noqa: N803
        """``P`` as a float, or ``ValueError`` naming ``where`` (a finite number >= 0 by default; ``settings``: the
        run's, for a benchmark whose limit depends on them)."""
        if isinstance(P, bool) or not isinstance(P, (int, float)) or not np.isfinite(P) or P < 0:
            raise ValueError(f"{where}: the move level P must be a finite number >= 0 ({self.move_unit}), got {P!r}")
        return float(P)

    def check_convention(self, convention: str, policy: str) -> None:
        """Refuse a policy whose observation convention this benchmark cannot provide (naming both)."""
        if convention not in self.conventions:
            raise ValueError(
                f"--policy {policy!r} reads the {convention!r} observation, which --benchmark {self.name} does not "
                f"provide (it provides {', '.join(self.conventions)}); its built-in policy is "
                f"--policy {self.default_policy}"
            )

    def check_inits(self, first_init: int, episodes: int) -> None:
        """Refuse init states the benchmark does not have (naming the flags)."""
        if first_init < 0:
            raise ValueError(f"--first-init: must be >= 0, got {first_init}")
        if episodes < 1:
            raise ValueError(f"--episodes: must be >= 1, got {episodes}")
        top = self.num_init_states
        if top is not None and first_init + episodes > top:
            raise ValueError(
                f"--first-init {first_init} with --episodes {episodes}: init states must lie in [0, {top}) "
                f"({self.title} has {top} per task)"
            )

    @abstractmethod
    def make_env(self, task: int, obs_mode: str, settings: EnvSettings) -> BenchmarkEnv:
        """A new environment of ``task`` for ``settings`` (``obs_mode``: ``"lowdim"`` or ``"camera"``)."""

    def outcome_settings(self, settings: Mapping[str, Any]) -> dict[str, Any]:
        """The run settings (``EnvSettings.outcome_fields``) that change this benchmark's outcomes (default: all)."""
        return dict(settings)


_INSTANCES: dict[str, Benchmark] = {}


def get_benchmark(name: str, where: str = "--benchmark") -> Benchmark:
    """The registered benchmark ``name`` (one instance per process); ``ValueError`` naming ``where`` otherwise."""
    if name not in BENCHMARKS:
        raise ValueError(f"{where}: unknown benchmark {name!r}; choose from {', '.join(BENCHMARK_NAMES)}")
    if name not in _INSTANCES:
        module, _, cls = BENCHMARKS[name].partition(":")
        _INSTANCES[name] = getattr(importlib.import_module(module), cls)()
    return _INSTANCES[name]


def benchmark_of_convention(convention: str) -> Benchmark:
    """The registered benchmark whose environments provide observation ``convention`` (a policy's), the first in
    registration order.

    Raises:
        ValueError: no benchmark provides it.
    """
    for name in BENCHMARK_NAMES:
        bench = get_benchmark(name)
        if convention in bench.conventions:
            return bench
    raise ValueError(f"no benchmark provides observation convention {convention!r}")
