"""Planning a run: the episodes it holds, their identity and seeds, and the settings they share.

An episode is identified by (method + parameters, P, task, init index, seed):
:func:`eval_libero.core.episode_key` turns that into the string stored with its record. :func:`plan_episodes`
lists a run's episodes task-major (workers then rebuild environments rarely) with **every episode once**: repeated
levels, tasks, seeds or methods in the request, and two base seeds that derive the same episode seed, collapse to
one episode, so ``n`` in every table counts distinct episodes.

Episode seeds are derived from (base seed, task, init) alone (:func:`eval_libero.core.episode_seed`), never from
the run order or the worker count.

:class:`EnvSettings` holds the environment and perturbation settings every episode of a run shares; they are
validated on construction (a bad value raises ``ValueError`` naming the setting), so no episode starts with them.
What else decides an episode's outcome (the policy's identity, e.g. its weights) is gathered with these settings
into the run's *setup* by :func:`eval_libero.run.records.run_setup`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from eval_libero.benchmarks.base import DEFAULT_BENCHMARK, get_benchmark
from eval_libero.core import check_int as _check_int
from eval_libero.core import episode_key, episode_seed
from eval_libero.methods import Method
from eval_libero.run.realtime import RealtimeSettings
from eval_libero.sim.conventions import CONVENTION_DEFAULTS, Convention, check_convention
from eval_libero.sim.moving_target import Bounds, StartRule
from eval_libero.sim.render import PARITY, RenderSettings
from eval_libero.sim.tasks import NUM_WAIT_STEPS

__all__ = ["EnvSettings", "Episode", "plan_episodes", "settings_dict"]

_START_RULES = ("first_step", "grasp")


@dataclass(frozen=True)
class EnvSettings:
    """Environment and perturbation settings shared by all episodes of a run (validated on construction).

    Attributes:
        max_steps: control steps per episode after the wait steps (>= 1); ``None`` on construction: the
            convention's (220 lowdim and oft, as OFT's libero_spatial setting; 280 lerobot, as LeRobot's).
        num_wait_steps: no-op steps after loading an init state (>= 0).
        image_size: camera height = width, pixels (>= 8; camera policies and videos); ``None`` on construction:
            the convention's (128 lowdim, 360 lerobot, 256 oft).
        convention: the observation layout policies get (:mod:`eval_libero.sim.conventions`).
        start: when the plate starts moving, ``"first_step"`` or ``"grasp"``.
        bounds: the rectangle the plate centre stays in (world frame, m).
        video_dir: write an MP4 of the agentview camera per episode here (renders cameras even for low-dim
            policies). Not part of the run's setup: it does not change an episode's outcome.
        realtime: the real-time mode's settings (:mod:`eval_libero.run.realtime`), ``None``: the world pauses while
            the policy computes (today's harness).
        render: the cameras' optional render passes (:mod:`eval_libero.sim.render`; default LIBERO's own scene).
        benchmark: the benchmark's name (:mod:`eval_libero.benchmarks.base`); LIBERO-Spatial by default.
        noise_correlation: ρ of the ``noise`` perturbation (:mod:`eval_libero.benchmarks.noise`; its strengths σ
            are an episode's ``noise``), in [0, 1].
    """

    max_steps: int = None  # type: ignore[assignment]  # resolved in __post_init__
    num_wait_steps: int = NUM_WAIT_STEPS
    image_size: int = None  # type: ignore[assignment]  # resolved in __post_init__
    start: StartRule = "first_step"
    bounds: Bounds = field(default_factory=Bounds)
    video_dir: str | None = None
    convention: Convention = "lowdim"
    realtime: RealtimeSettings | None = None
    render: RenderSettings = PARITY
    benchmark: str = DEFAULT_BENCHMARK
    noise_correlation: float = 0.9

    def __post_init__(self) -> None:
        bench = get_benchmark(self.benchmark, "benchmark")
        defaults = CONVENTION_DEFAULTS[check_convention(self.convention, "convention")]
        bench.check_convention(self.convention, f"with the {self.convention!r} convention")
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", defaults.max_steps)
        if self.image_size is None:
            object.__setattr__(self, "image_size", defaults.render_size)
        if self.max_steps is not None or defaults.max_steps is not None:  # None: the benchmark's, per episode
            _check_int(self.max_steps, "max_steps", 1)
        rho = self.noise_correlation
        if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not 0.0 <= rho <= 1.0:
            raise ValueError(f"noise_correlation must be a number in [0, 1], got {rho!r}")
        _check_int(self.num_wait_steps, "num_wait_steps", 0)
        _check_int(self.image_size, "image_size", 8)
        if self.start not in _START_RULES:
            raise ValueError(f"start must be 'first_step' or 'grasp', got {self.start!r}")
        if not isinstance(self.bounds, Bounds):
            raise ValueError(f"bounds must be a Bounds, got {self.bounds!r}")
        if self.video_dir is not None and not isinstance(self.video_dir, str):
            raise ValueError(f"video_dir must be a path string or None, got {self.video_dir!r}")
        if self.realtime is not None and not isinstance(self.realtime, RealtimeSettings):
            raise ValueError(f"realtime must be RealtimeSettings or None, got {self.realtime!r}")
        if not isinstance(self.render, RenderSettings):
            raise ValueError(f"render must be RenderSettings, got {self.render!r}")

    def outcome_fields(self) -> dict[str, Any]:
        """The settings that change an episode's outcome, as plain data (all but ``video_dir``; ``convention``
        only when it is not ``lowdim``, ``realtime`` only when it is on and ``render`` only when it is not LIBERO's
        own scene, ``benchmark`` only when it is not LIBERO-Spatial and ``noise_correlation`` only when it is not 0.9 —
        the settings of every run recorded before they existed — so their setups still match; then the
        benchmark's :meth:`~eval_libero.benchmarks.base.Benchmark.outcome_settings`)."""
        out = {f.name: _plain(getattr(self, f.name)) for f in fields(self) if f.name != "video_dir"}
        if out["convention"] == "lowdim":
            del out["convention"]
        if out["realtime"] is None:
            del out["realtime"]
        if self.render.is_parity:
            del out["render"]
        if out["benchmark"] == DEFAULT_BENCHMARK:
            del out["benchmark"]
        if out["noise_correlation"] == 0.9:
            del out["noise_correlation"]
        return get_benchmark(self.benchmark).outcome_settings(out)


def _plain(value: Any) -> Any:
    if isinstance(value, Bounds):
        return {k: float(v) for k, v in asdict(value).items()}
    if isinstance(value, RenderSettings):
        return value.to_dict()
    if isinstance(value, RealtimeSettings):
        return value.outcome_fields()
    return value


@dataclass(frozen=True)
class Episode:
    """One episode to run: its identity fields (``realtime``: its method's real-time tag,
    :meth:`~eval_libero.run.realtime.RealtimeSettings.tag`, or ``None`` when the world pauses for the policy;
    ``noise``: the strength σ of the ``noise`` perturbation, 0 for none)."""

    method: Method
    P: float
    task: int
    init: int
    seed: int
    realtime: Mapping[str, Any] | None = None
    noise: float = 0.0

    @property
    def key(self) -> str:
        return episode_key(self.method.label, self.P, self.task, self.init, self.seed, self.realtime, self.noise)


def plan_episodes(
    methods: Sequence[Method],
    levels: Sequence[float],
    tasks: Sequence[int],
    episodes: int,
    seeds: Sequence[int],
    first_init: int = 0,
    realtime: RealtimeSettings | None = None,
    noise: Sequence[float] = (0.0,),
    benchmark: str = DEFAULT_BENCHMARK,
) -> list[Episode]:
    """All episodes of a run, each once, ordered task-major (workers then reuse their environments).

    Args:
        methods: method specs (two specs with the same label are one method).
        levels: P values in cm/s (finite, >= 0; repeats are dropped).
        tasks: task indices in [0, 10) (repeats are dropped).
        episodes: init states per task, ``first_init … first_init + episodes − 1`` (int >= 1).
        seeds: base seeds (ints >= 0; repeats are dropped).
        first_init: the first init state (int >= 0), e.g. 10 for a held-out range.
        realtime: the run's real-time settings (each episode then carries its method's tag in its key).
        noise: strengths σ of the ``noise`` perturbation (finite, >= 0; 0: none; repeats are dropped).
        benchmark: the benchmark's name (its tasks, init states and move unit).
    """
    bench = get_benchmark(benchmark, "benchmark")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes (init states per task) must be an int >= 1, got {episodes!r}")
    _check_int(first_init, "first_init (the first init state)", 0)
    top = bench.num_init_states
    if top is not None and first_init + episodes > top:
        raise ValueError(
            f"init states {first_init}…{first_init + episodes - 1} exceed {bench.title}'s {top} per task"
        )
    for level in levels:
        if isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level) or level < 0:
            raise ValueError(f"perturbation level P must be a finite number >= 0 ({bench.move_unit}), got {level!r}")
    for sigma in noise:
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not math.isfinite(sigma) or sigma < 0:
            raise ValueError(f"noise strength must be a finite number >= 0, got {sigma!r}")
    for task in tasks:
        if isinstance(task, bool) or not isinstance(task, (int, np.integer)) or not 0 <= task < bench.num_tasks:
            raise ValueError(f"task must be an int in [0, {bench.num_tasks}) for {bench.title}, got {task!r}")
    for base in seeds:
        _check_int(base, "base seed", 0)
    specs = list({spec.label: spec for spec in methods}.values())  # one spec per label, in first-seen order
    out: dict[str, Episode] = {}
    for task in dict.fromkeys(int(t) for t in tasks):
        for init in range(first_init, first_init + episodes):
            for base in dict.fromkeys(int(s) for s in seeds):
                seed = episode_seed(base, task, init)
                for level in dict.fromkeys(float(v) for v in levels):
                    for sigma in dict.fromkeys(float(v) for v in noise):
                        for spec in specs:
                            tag = None if realtime is None else realtime.tag(spec.name)
                            episode = Episode(method=spec, P=level, task=task, init=init, seed=seed, realtime=tag,
                                              noise=sigma)
                            out.setdefault(episode.key, episode)
    return list(out.values())


def settings_dict(settings: EnvSettings) -> dict[str, Any]:
    """``settings`` as plain data (for the run's ``run_config.json``)."""
    return asdict(settings)
