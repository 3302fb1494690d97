"""``sgac-eval``: evaluate a policy on moving-target LIBERO-Spatial with several execution methods.

With no arguments it runs a short default evaluation (:data:`eval_libero.config.QUICK_RUN`: a few tasks,
episodes, methods and plate speeds) and prints the success table. Examples::

    sgac-eval                                             # quick default run, built-in policy
    sgac-eval --policy scripted --methods cl ol ac --P 0 2 5 --tasks 0 1 --episodes 10 --out runs/x
    sgac-eval --policy path/to/lerobot_checkpoint --config configs/libero_spatial.yaml --workers 2
    sgac-eval --policy py:my_oft_plugin:make_policy --methods ol ac --P 0 3
    sgac-eval --methods sg --sweep sg.w=0,0.5,1,1.5,2,3 --P 0 2 --tasks all --episodes 5 --out runs/w_sweep
    sgac-eval --methods ol cl ac --P 1 --realtime --latency-ms 100 --out runs/rt100   # the world keeps moving

All arguments are checked before any episode starts; a bad value exits with status 2 and a message naming it
(physical settings included: a plate speed the scene's bounds cannot hold, a latency longer than an episode).
Rerunning with the same ``--out`` resumes: finished episodes (in ``results.jsonl``) are not run again. One run at a
time per ``--out``: a run holds the folder's lock (:mod:`eval_libero.run.lock`) from its resume check to its summary,
and a second run into it exits 2 naming the holder. SIGINT / SIGTERM stop the run cleanly
(:mod:`eval_libero.run.shutdown`):
workers stopped, ``summary.md`` written for the recorded episodes, exit status 130 / 143, no traceback.
Outputs in ``--out``: ``results.jsonl``, ``summary.md``, ``summary_by_task.md``, ``success_vs_P.png``,
``ac_trace.png`` (when an AC method ran), ``sweeps.png`` (with ``--sweep``), ``run_config.json`` and, with
``--video``, ``videos/*.mp4``.

``--sweep METHOD.PARAM=V1,V2,...`` (repeatable) evaluates that method once per value of one parameter (the
other parameters keep their config values); ``sweeps.png`` draws success against the value, one line per P.

``--realtime`` (config ``env.realtime``) keeps the simulator stepping while the policy computes: every call takes
``--latency-ms`` of simulated time (or its measured wall time with ``--latency-model measured``); see
:mod:`eval_libero.run.realtime`.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from eval_libero.benchmarks.base import BENCHMARK_NAMES, Benchmark, get_benchmark
from eval_libero.config import QUICK_GUIDED, QUICK_RUN, load_config, render_settings
from eval_libero.methods import METHODS, Method, check_names, method_spec
from eval_libero.policies import PolicySource, resolve_policy
from eval_libero.reporting.summary import (
    markdown_table,
    plot_ac_trace,
    plot_success_vs_level,
    plot_sweeps,
    summarize,
    task_table,
)
from eval_libero.run.arms import check_methods
from eval_libero.run.lock import OutputLock, refuse_symlink, write_atomic
from eval_libero.run.planning import EnvSettings, plan_episodes, settings_dict
from eval_libero.run.ray_backend import RayOptions, run_episodes_ray
from eval_libero.run.realtime import RealtimeSettings, check_realtime
from eval_libero.run.records import (
    RESULTS_FILE,
    SETUP_FILE,
    ResultsFileWarning,
    SetupMismatchError,
    check_resume,
    platform_id,
    platform_info,
    read_results,
    run_setup,
    seed_records,
)
from eval_libero.run.runner import run_episodes
from eval_libero.run.shutdown import RunInterrupted, exit_code, stop_on_signals
from eval_libero.sim.moving_target import CONTROL_PERIOD_S, Bounds
from eval_libero.sim.tasks import NUM_TASKS
from sgac_vla.execution import Latency

__all__ = ["RunPlan", "ac_trace_record", "build_parser", "error_report", "main", "parse_sweep", "prepare_run"]

_RUN_FLAGS = ("methods", "P", "tasks", "episodes", "seeds", "first_init", "noise")


def _split(values: Sequence[str] | None) -> list[str] | None:
    """Accept ``--methods cl ol`` and ``--methods cl,ol`` alike."""
    if values is None:
        return None
    return [part for value in values for part in value.split(",") if part]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``sgac-eval``."""
    parser = argparse.ArgumentParser(
        prog="sgac-eval",
        description="Moving-target LIBERO-Spatial evaluation of chunk policies with SG/AC and baselines.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"methods: {', '.join(METHODS)}. P is the plate speed in cm/s (0 = static benchmark).",
    )
    parser.add_argument(
        "--benchmark",
        choices=BENCHMARK_NAMES,
        help="libero_spatial (default; run.benchmark) or pusht (Diffusion Policy's Push-T, BID's moving block)",
    )
    parser.add_argument(
        "--policy",
        help="'default' (built-in LIBERO policy; the default on libero_spatial), 'moving' (built-in, trained with a "
        "moving plate), 'camera' (built-in SmolVLA on both cameras), 'pusht' (built-in Push-T policy; the default "
        "on pusht), 'scripted', a LeRobot checkpoint directory, or 'py:module:factory'",
    )
    parser.add_argument("--methods", nargs="+", help="methods to evaluate (space or comma separated)")
    parser.add_argument(
        "--P", nargs="+", help="move levels, each >= 0: LIBERO's plate speed in cm/s, Push-T's block px per step"
    )
    parser.add_argument(
        "--noise", nargs="+", help="strengths of BID's correlated action noise on executed actions (0: none)"
    )
    parser.add_argument("--tasks", nargs="+", help=f"task indices (LIBERO: [0, {NUM_TASKS}), Push-T: 0) or 'all'")
    parser.add_argument("--episodes", type=int, help="init states per task (episode index = init state index)")
    parser.add_argument(
        "--first-init", type=int, help="first init state (default 0): the run covers first-init … first-init+episodes−1"
    )
    parser.add_argument("--seeds", nargs="+", help="base seeds; each gives its own episode of every init state")
    parser.add_argument("--workers", type=int, help="worker processes (results do not depend on it)")
    parser.add_argument(
        "--envs-per-worker",
        type=int,
        help="environments each worker steps in lockstep, one batched policy call per step (run.envs_per_worker)",
    )
    parser.add_argument("--out", help="output folder (rerun with the same folder to resume)")
    parser.add_argument(
        "--resume-from",
        metavar="RESULTS_JSONL",
        nargs="+",
        help="seed --out with these files' records of the same setup and planned episodes (e.g. a study's committed "
        "docs/results/<study>/results.jsonl), so those episodes are not run again; an episode in several files is "
        "taken from the first",
    )
    parser.add_argument("--config", help="YAML config, e.g. configs/libero_spatial.yaml")
    parser.add_argument("--start", choices=("first_step", "grasp"), help="when the plate starts moving")
    parser.add_argument("--device", help="torch device for checkpoint policies (default: CUDA if available)")
    parser.add_argument(
        "--video", action="store_true", help="write an MP4 of each episode (agentview camera) to OUT/videos"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--realtime", action="store_true", help="the world keeps moving while the policy computes (env.realtime)"
    )
    parser.add_argument(
        "--latency-ms", type=float, help="simulated latency L of every policy call, ms (implies --realtime)"
    )
    parser.add_argument(
        "--latency-model",
        choices=("fixed", "measured"),
        help="fixed: L from --latency-ms / the config; measured: each call's wall time (implies --realtime)",
    )
    parser.add_argument(
        "--sweep",
        action="append",
        metavar="METHOD.PARAM=V1,V2,...",
        help="evaluate METHOD once per value of PARAM (repeatable), e.g. sg.w=0,0.5,1 or ema.lam=0.1,0.5,0.9",
    )
    ray = parser.add_argument_group("distributed runs (--backend ray, docs/ray_backend.md)")
    ray.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="where episodes run: here / local worker processes, or Ray actors (--workers of them)",
    )
    ray.add_argument("--address", help="a Ray cluster ('auto', 'ray://head:10001'); default: a local Ray")
    ray.add_argument("--num-cpus-per-worker", type=float, help="CPUs reserved per Ray worker (default 1)")
    ray.add_argument("--num-gpus-per-worker", type=float, help="GPUs reserved per Ray worker (default 0)")
    ray.add_argument("--max-retries", type=int, help="reruns of an episode whose Ray worker died (default 2)")
    return parser


_RAY_FLAGS = {
    "address": "--address",
    "num_cpus_per_worker": "--num-cpus-per-worker",
    "num_gpus_per_worker": "--num-gpus-per-worker",
    "max_retries": "--max-retries",
}


def _ray_options(args: argparse.Namespace, workers: int) -> RayOptions | None:
    """The Ray backend's options (``None`` for ``--backend local``, which refuses the Ray-only flags)."""
    given = {name: getattr(args, name) for name in _RAY_FLAGS if getattr(args, name) is not None}
    if args.backend != "ray":
        if given:
            raise ValueError(f"{', '.join(_RAY_FLAGS[n] for n in given)}: only used with --backend ray")
        return None
    try:
        return RayOptions(num_workers=workers, **given)
    except ValueError as exc:
        raise ValueError(f"--backend ray: {exc}") from None


def _ints(values: Sequence[str], what: str) -> list[int]:
    out = []
    for value in values:
        try:
            out.append(int(value))
        except ValueError:
            raise ValueError(f"{what}: {value!r} is not an integer") from None
    return out


def _floats(values: Sequence[str], what: str) -> list[float]:
    out = []
    for value in values:
        try:
            out.append(float(value))
        except ValueError:
            raise ValueError(f"{what}: {value!r} is not a number") from None
    return out


def _sweep_value(text: str) -> Any:
    """``"3"`` → 3, ``"0.5"`` → 0.5, ``"inf"`` → inf, ``"cos"`` → ``"cos"``, ``"null"`` → None, ``"true"`` /
    ``"false"`` → bool."""
    if text == "null":
        return None
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            continue
    return text


def parse_sweep(text: str) -> tuple[str, str, list[Any]]:
    """``"sg.w=0,0.5,1"`` → ``("sg", "w", [0, 0.5, 1])``; a malformed sweep raises ``ValueError`` naming it."""
    target, sep, values = text.partition("=")
    method, dot, param = target.rpartition(".")
    parsed = [_sweep_value(v.strip()) for v in values.split(",") if v.strip()]
    if not sep or not dot or not method or not param or not parsed:
        raise ValueError(f"--sweep {text!r}: expected METHOD.PARAM=V1,V2,... (e.g. sg.w=0,0.5,1)")
    if len(set(map(repr, parsed))) != len(parsed):
        raise ValueError(f"--sweep {text!r}: repeated values")
    return method, param, parsed


def _apply_sweeps(methods: list[Method], sweeps: Sequence[str], config: dict[str, Any]) -> list[Method]:
    """Replace each swept method's spec by one spec per value (in the method's place in the list)."""
    out = list(methods)
    seen: set[str] = set()
    for text in sweeps:
        name, param, values = parse_sweep(text)
        if name in seen:
            raise ValueError(f"--sweep {text!r}: method {name!r} is swept twice; sweep one parameter per method")
        seen.add(name)
        check_names([name], f"--sweep {text!r}")
        base = dict(config["methods"].get(name) or {})
        variants = []
        for value in values:
            try:
                variants.append(method_spec(name, {**base, param: value}))
            except ValueError as exc:
                raise ValueError(f"--sweep {text!r}: {exc}") from None
        names = [m.name for m in out]
        if name in names:
            at = names.index(name)
            out[at : at + 1] = variants
        else:
            out.extend(variants)
    return out


def _unique(values: Sequence[Any], flag: str) -> list[Any]:
    """``values`` without repeats (first occurrence kept); a notice names the flag when some were dropped."""
    out = list(dict.fromkeys(values))
    if len(out) < len(values):
        print(f"sgac-eval: {flag} lists a value more than once; each episode runs once", file=sys.stderr)
    return out


def check_method_horizon(spec: Method, horizon: int) -> None:
    """Raise ``ValueError`` when ``spec``'s executor parameters do not fit chunks of length ``horizon``."""
    spec.rule().check_horizon(horizon)


def env_choice(env_cfg: Mapping[str, Any], source: PolicySource) -> tuple[int | None, str | Mapping[str, Any]]:
    """``(image_size, render)`` of a run: the config's ``env.image_size`` / ``env.render``, and where they are
    ``null`` the policy's own (:meth:`~eval_libero.policies.PolicySource.env_defaults`), else the convention's size
    (``None``) and LIBERO's scene (``parity``)."""
    own = source.env_defaults()
    image_size = env_cfg["image_size"] if env_cfg["image_size"] is not None else own.get("image_size")
    render = env_cfg["render"] if env_cfg["render"] is not None else own.get("render", "parity")
    return image_size, render


def _check_batchable(source: PolicySource, methods: Sequence[Method], policy: str) -> None:
    """Guided methods share one model among a worker's rows only for LeRobot DiffusionPolicy and π0-family
    checkpoints (their rows stack into one call)."""

    if any(m.rtc for m in methods):
        raise ValueError("--envs-per-worker > 1 with method rtc: each RTC call carries its row's own delay and "
                         "leftover, so it runs one environment per worker (use --envs-per-worker 1)")
    guided = [m.name for m in methods if m.guided]
    stacked = source.row_family is not None
    if guided and not stacked:
        raise ValueError(
            f"--envs-per-worker > 1 with guided methods {guided} needs a LeRobot DiffusionPolicy or π0 / π0.5 / "
            f"SmolVLA checkpoint; policy {policy!r} is not one (use --envs-per-worker 1)"
        )


def _check_horizon(methods: Sequence[Method], horizon: int | None, policy: str, where: str) -> None:
    """Executor parameters against the policy's chunk length H (when it is known before the first call)."""
    if horizon is None:
        return
    for spec in methods:
        try:
            check_method_horizon(spec, horizon)
        except ValueError as exc:
            raise ValueError(
                f"{where}: methods.{spec.name}: {exc} (policy {policy!r} returns chunks of H={horizon})"
            ) from None


def _realtime_settings(args: argparse.Namespace, section: Mapping[str, Any], where: str) -> RealtimeSettings | None:
    """The run's real-time settings from ``env.realtime`` and the flags (``None``: the world pauses)."""
    latency_ms = getattr(args, "latency_ms", None)
    model = getattr(args, "latency_model", None)
    on = bool(getattr(args, "realtime", False)) or latency_ms is not None or model is not None
    if not (on or section["enabled"]):
        return None
    if latency_ms is not None:
        if (model or section["model"]) == "measured":
            raise ValueError("--latency-ms sets a fixed latency; the measured model (--latency-model measured or "
                             "env.realtime.model) takes each call's wall time instead")
        try:
            Latency(latency_ms)
        except ValueError as exc:
            raise ValueError(f"--latency-ms: {exc}") from None
    try:
        return RealtimeSettings(
            latency_ms=section["latency_ms"] if latency_ms is None else latency_ms,
            model=model or section["model"],
            method_latency_ms=section["method_latency_ms"],
            idle=section["idle"],
        )
    except ValueError as exc:
        raise ValueError(f"{where}: env.realtime: {exc}") from None


def _check_latency_bound(
    realtime: RealtimeSettings,
    methods: Sequence[Method],
    max_steps: int,
    flag: bool,
    where: str,
    period_ms: float = CONTROL_PERIOD_S * 1000.0,
) -> None:
    """Refuse a fixed latency no shorter than an episode (``max_steps`` control steps of ``period_ms``, LIBERO's
    50 ms by default): no chunk would arrive before the episode ends. (A latency of H or more steps, every action
    stale, is ``check_realtime``'s.)"""
    episode_ms = max_steps * period_ms
    for spec in methods:
        ms = realtime.latency_ms_for(spec.name)
        if ms is None or ms < episode_ms:
            continue
        if spec.name in realtime.method_latency_ms:
            name = f"{where}: env.realtime.method_latency_ms.{spec.name}"
        else:
            name = "--latency-ms" if flag else f"{where}: env.realtime.latency_ms"
        raise ValueError(
            f"{name}: a latency of {ms:g} ms must be shorter than an episode ({max_steps} control steps × "
            f"{period_ms:g} ms = {episode_ms:g} ms; env.max_steps), or no chunk arrives before it ends"
        )


class LoadedModel:
    """The policy's model loaded once while a run is prepared, handed to the backend once (:meth:`take`): a backend
    that loads its own (Ray's actors, worker processes) frees it."""

    def __init__(self, model: Any) -> None:
        self._model = model

    def take(self) -> Any:
        """The model, once (then ``None``)."""
        model, self._model = self._model, None
        return model


@dataclass(frozen=True)
class RunPlan:
    """Everything a run needs, validated before any episode (what :func:`prepare_run` returns).

    Attributes:
        source: the resolved ``--policy``; shared: its loaded model (``source.load_shared()``), handed to the
            backend once (:meth:`LoadedModel.take`); horizon: the policy's chunk length H (``None``: unknown).
        methods, levels, noise, benchmark, tasks, episodes, first_init, seeds: the plan's axes.
        workers, envs_per_worker, ray: the backend (``ray``: :class:`~eval_libero.run.ray_backend.RayOptions` for
            ``--backend ray``, else ``None``).
        out, settings, setup, max_attempts, config, sweeps, resume_from, lock: the output folder, the shared
            env settings, the run's setup, retries, the merged config, the swept ``(method, param)`` pairs,
            ``--resume-from`` files and the folder's held :class:`~eval_libero.run.lock.OutputLock`.
    """

    source: PolicySource
    shared: LoadedModel
    horizon: int | None
    methods: list[Method]
    levels: list[float]
    noise: list[float]
    benchmark: str
    tasks: list[int]
    episodes: int
    first_init: int
    seeds: list[int]
    workers: int
    envs_per_worker: int
    ray: RayOptions | None
    out: Path
    settings: EnvSettings
    setup: dict[str, Any]
    max_attempts: int
    config: dict[str, Any]
    sweeps: list[tuple[str, str]]
    resume_from: list[str] | None
    lock: OutputLock

    def planned(self) -> list[Any]:
        """The run's episodes (:func:`~eval_libero.run.planning.plan_episodes` of the plan's axes)."""
        return plan_episodes(
            self.methods, self.levels, self.tasks, self.episodes, self.seeds, self.first_init,
            realtime=self.settings.realtime, noise=self.noise, benchmark=self.benchmark,
        )


def prepare_run(args: argparse.Namespace) -> RunPlan:
    """Validate everything and build the run (no episode runs here). Raises ``ValueError`` naming a bad value.

    The returned plan's ``lock`` (:class:`~eval_libero.run.lock.OutputLock`) holds ``--out`` from before the resume
    check on (taken before the policy loads when the folder exists already); the caller releases it when the run
    is over (``main`` does). On an error it is released here. A folder another run holds raises
    :class:`~eval_libero.run.lock.OutputLockedError` (a ``ValueError``) naming the holder.

    Loads the policy once (a checkpoint that cannot load is refused here, not in every episode) and checks the
    output folder against the run's setup. Returns the :class:`RunPlan`.
    """
    held: list[OutputLock] = []
    try:
        return _prepare_run(args, held)
    except BaseException:
        for lock in held:
            lock.release()
        raise


def _output_folder(args: argparse.Namespace, defaults: Mapping[str, Any], held: list[OutputLock]) -> Path:
    """``--out``: a folder (or nothing yet) whose record files are not links; a folder that exists is locked now,
    before the policy loads (the lock goes into ``held``)."""
    out = Path(args.out or defaults["out"])
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r}: exists and is not a folder")
    lock = OutputLock(out)
    held.append(lock)
    if out.is_dir():  # a folder in use, or one whose record files are links, is refused before the policy loads
        for name in (RESULTS_FILE, SETUP_FILE):
            refuse_symlink(out / name)
        lock.acquire()
    return out


def _loaded_policy(args: argparse.Namespace, config: Mapping[str, Any], bench: Benchmark) -> tuple[PolicySource, Any]:
    """``--policy`` resolved and loaded once (a checkpoint that cannot load is refused here), in a convention the
    benchmark provides: ``(source, loaded model)``."""
    pol = config["policy"]
    source: PolicySource = resolve_policy(
        args.policy,
        horizon=pol["horizon"],
        device=args.device or pol["device"],
        options=pol["options"],
        num_inference_steps=pol["ddim_steps"],
        full_chunk=pol["full_chunk"],
        convention=pol["convention"],
        rename_map=pol["rename_map"],
    )
    try:
        shared = source.load_shared()
    except Exception as exc:  # noqa: BLE001 - any load failure is the checkpoint's: name it, run nothing
        detail = " ".join(f"{type(exc).__name__}: {exc}".split())
        raise ValueError(f"--policy {args.policy!r}: cannot load the policy: {detail}") from None
    bench.check_convention(source.convention, args.policy)
    return source, shared


def _run_methods(  # noqa: PLR0913 - the run's method sources: flags, defaults, config, sweeps
    args: argparse.Namespace,
    flags: Mapping[str, Any],
    defaults: Mapping[str, Any],
    config: Mapping[str, Any],
    source: PolicySource,
    quick: bool,
    horizon: int | None,
    where: str,
) -> list[Method]:
    """``--methods`` (or the defaults: guided methods added for a policy with a model in the quick run, dropped for
    one without) built from the config's ``methods:`` section, swept, and checked against the policy and H."""
    names = _split(flags["methods"]) or list(defaults["methods"])
    if flags["methods"] is None:
        if source.guidable and quick:
            names = [*names, *QUICK_GUIDED]
        elif not source.guidable:
            dropped = [n for n in names if n in METHODS and METHODS[n].guided]
            if dropped:
                print(f"sgac-eval: policy has no model to guide; skipping {dropped}", file=sys.stderr)
            names = [n for n in names if n not in dropped]
    check_names(names, "--methods")
    methods: list[Method] = []
    for name in _unique(names, "--methods"):
        try:
            methods.append(method_spec(name, config["methods"].get(name), n_action_steps=source.n_action_steps()))
        except ValueError as exc:
            raise ValueError(f"{where}: methods.{name}: {exc}") from None
    methods = _apply_sweeps(methods, list(getattr(args, "sweep", None) or []), config)
    check_methods(methods, source)
    _check_horizon(methods, horizon, args.policy, where)
    return methods


@dataclass(frozen=True)
class _Axes:
    """The plan's axes, checked: move levels (and the flag that gave them), noise levels, tasks, init states,
    seeds."""

    levels: list[float]
    level_flag: str
    noise: list[float]
    tasks: list[int]
    episodes: int
    first_init: int
    seeds: list[int]


def _run_axes(flags: Mapping[str, Any], defaults: Mapping[str, Any], run: Mapping[str, Any], bench: Benchmark) -> _Axes:
    """``--P``, ``--noise``, ``--tasks``, ``--episodes``, ``--first-init``, ``--seeds`` (or their defaults) in range
    for ``bench``, repeats dropped."""
    levels = _floats(_split(flags["P"]), "--P") if flags["P"] else [float(v) for v in defaults["levels"]]
    for level in levels:
        if not level >= 0 or level == float("inf"):
            raise ValueError(f"--P: perturbation level must be a finite move level >= 0 ({bench.move_unit}), "
                             f"got {level!r}")
    noise = _floats(_split(flags["noise"]), "--noise") if flags["noise"] else [float(v) for v in
                                                                              defaults.get("noise", [0.0])]
    for sigma in noise:
        if not sigma >= 0 or sigma == float("inf"):
            raise ValueError(f"--noise: the noise strength must be a finite number >= 0, got {sigma!r}")
    task_args = _split(flags["tasks"])
    default_tasks = defaults["tasks"]
    if task_args == ["all"] or (not task_args and default_tasks == "all"):
        tasks = list(range(bench.num_tasks))
    else:
        tasks = _ints(task_args, "--tasks") if task_args else [int(t) for t in default_tasks]
    for task in tasks:
        if not 0 <= task < bench.num_tasks:
            raise ValueError(f"--tasks: task index must lie in [0, {bench.num_tasks}) for {bench.title}, got {task}")
    episodes = flags["episodes"] if flags["episodes"] is not None else int(defaults["episodes"])
    first_init = flags["first_init"] if flags["first_init"] is not None else run["first_init"]
    bench.check_inits(first_init, episodes)
    seeds = _ints(_split(flags["seeds"]), "--seeds") if flags["seeds"] else [int(s) for s in defaults["seeds"]]
    for seed in seeds:
        if seed < 0:
            raise ValueError(f"--seeds: base seeds must be integers >= 0, got {seed}")
    return _Axes(
        levels=_unique(levels, "--P"), level_flag="--P" if flags["P"] else "the default levels",
        noise=_unique(noise, "--noise"), tasks=_unique(tasks, "--tasks"), episodes=episodes, first_init=first_init,
        seeds=_unique(seeds, "--seeds"),
    )


def _run_backend(
    args: argparse.Namespace, defaults: Mapping[str, Any], run: Mapping[str, Any], source: PolicySource,
    methods: Sequence[Method],
) -> tuple[int, int, RayOptions | None]:
    """``(workers, envs per worker, Ray options)``: counts >= 1, batched rows only for policies whose rows stack."""
    workers = args.workers if args.workers is not None else int(defaults.get("workers", run["workers"]))
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    envs = args.envs_per_worker
    if envs is None:
        envs = int(defaults.get("envs_per_worker", run["envs_per_worker"]))
    if envs < 1:
        raise ValueError(f"--envs-per-worker: must be >= 1, got {envs}")
    if envs > 1:
        _check_batchable(source, methods, args.policy)
    return workers, envs, _ray_options(args, workers)


def _run_settings(  # noqa: PLR0913 - the environment's sources: config, flags, policy, benchmark, axes
    args: argparse.Namespace, config: Mapping[str, Any], source: PolicySource, bench: Benchmark, axes: _Axes,
    out: Path,
) -> EnvSettings:
    """The environment settings (the config's ``env`` / ``moving_target`` / ``noise``, the policy's own image size
    and render), each move level checked against them."""
    env_cfg, mt = config["env"], config["moving_target"]
    image_size, render = env_choice(env_cfg, source)
    settings = EnvSettings(
        max_steps=env_cfg["max_steps"],
        num_wait_steps=env_cfg["num_wait_steps"],
        image_size=image_size,
        start=args.start or mt["start"],
        bounds=Bounds(**mt["bounds"]),
        convention=source.convention,
        render=render_settings(render),
        benchmark=bench.name,
        noise_correlation=float(config["noise"]["correlation"]),
    )
    for level in axes.levels:
        bench.check_level(level, axes.level_flag, settings)
    if getattr(args, "video", False):
        settings = replace(settings, video_dir=str(out / "videos"))
    return settings


def _run_realtime(  # noqa: PLR0913 - real time's sources: flags, config, methods, policy, benchmark
    args: argparse.Namespace, config: Mapping[str, Any], methods: Sequence[Method], horizon: int | None,
    bench: Benchmark, settings: EnvSettings, where: str,
) -> tuple[EnvSettings, RealtimeSettings | None]:
    """``--realtime`` / ``--latency-ms`` / ``env.realtime``: what each method's schedule needs or forbids, an idle
    rule that holds the benchmark's robot, latencies the episodes can bear; the settings with real time in them."""
    realtime = _realtime_settings(args, config["env"]["realtime"], where)
    for method in methods:
        method.check_schedule(realtime is not None, where)
    if realtime is None:
        return settings, None
    if realtime.idle not in bench.idle_actions:
        raise ValueError(
            f"{where}: env.realtime.idle = {realtime.idle!r} does not hold the {bench.title} robot still (its actions "
            f"are absolute targets: a zero action drives it to the origin); use one of {', '.join(bench.idle_actions)}"
        )
    settings = replace(settings, realtime=realtime)  # batched rows run in real time too
    try:
        check_realtime(realtime, [m.name for m in methods], horizon, 1000.0 / bench.control_hz)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc} (policy {args.policy!r})") from None
    flag = getattr(args, "latency_ms", None) is not None
    steps = settings.max_steps if settings.max_steps is not None else bench.shortest_episode
    _check_latency_bound(realtime, methods, steps, flag, where, 1000.0 / bench.control_hz)
    return settings, realtime


def _prepare_run(args: argparse.Namespace, held: list[OutputLock]) -> RunPlan:
    config = load_config(args.config)
    where = f"--config {args.config}" if args.config else "the built-in config"
    run = config["run"]
    bench = get_benchmark(args.benchmark or run["benchmark"])
    if args.policy is None:
        args.policy = bench.default_policy
    flags = {name: getattr(args, name, None) for name in _RUN_FLAGS}
    quick = args.config is None and all(v is None for v in flags.values())
    defaults = (
        {**QUICK_RUN, **bench.quick_defaults} if quick
        else {**run, "levels": config["moving_target"]["levels"], "noise": config["noise"]["levels"],
              **(bench.run_defaults if args.config is None else {})}
    )
    out = _output_folder(args, defaults, held)
    lock = held[-1]
    source, shared = _loaded_policy(args, config, bench)
    horizon = source.chunk_horizon(shared)
    methods = _run_methods(args, flags, defaults, config, source, quick, horizon, where)
    axes = _run_axes(flags, defaults, run, bench)
    workers, envs, ray_options = _run_backend(args, defaults, run, source, methods)
    settings = _run_settings(args, config, source, bench, axes, out)
    settings, realtime = _run_realtime(args, config, methods, horizon, bench, settings, where)
    resume_from = getattr(args, "resume_from", None)  # argparse: a list of files (nargs="+") or None
    for file in resume_from or ():
        if not Path(file).is_file():
            raise ValueError(f"--resume-from: no records file {file!r}")
    planned = plan_episodes(methods, axes.levels, axes.tasks, axes.episodes, axes.seeds, axes.first_init,
                            realtime=realtime, noise=axes.noise, benchmark=bench.name)
    setup = run_setup(source, settings, planned, envs)
    lock.acquire()  # the resume check and everything after it run under the folder's lock
    try:
        check_resume(out, setup)
    except SetupMismatchError as exc:
        raise ValueError(f"--out {str(out)!r}: {exc}") from None
    return RunPlan(
        source=source,
        shared=LoadedModel(shared),
        horizon=horizon,
        methods=methods,
        benchmark=bench.name,
        **{axis: getattr(axes, axis) for axis in ("levels", "noise", "tasks", "episodes", "first_init", "seeds")},
        workers=workers,
        envs_per_worker=envs,
        ray=ray_options,
        out=out,
        settings=settings,
        setup=setup,
        max_attempts=run["max_attempts"],
        config=config,
        sweeps=[parse_sweep(text)[:2] for text in getattr(args, "sweep", None) or []],
        resume_from=resume_from,
        lock=lock,
    )


def _write_outputs(
    out: Path, records: list[dict[str, Any]], sweeps: Sequence[tuple[str, str]] = (), unit: str = "cm/s"
) -> str:
    cells = summarize(records)
    table = markdown_table(cells, unit)
    (out / "summary.md").write_text(table + "\n", encoding="utf-8")
    (out / "summary_by_task.md").write_text(task_table(records) + "\n", encoding="utf-8")
    plot_success_vs_level(cells, out / "success_vs_P.png")
    if sweeps:
        plot_sweeps(records, sweeps, out / "sweeps.png")
    shown = ac_trace_record(records)
    if shown is not None:
        plot_ac_trace(shown, out / "ac_trace.png")
    return table


def ac_trace_record(records: Sequence[Mapping[str, Any]]) -> Mapping[str, Any] | None:
    """The episode ``ac_trace.png`` shows: of those whose rule measured a similarity (AC's), the most perturbed
    (highest P, then the lowest task and init state); ``None`` when no rule measured one (no AC method ran)."""
    traced = [r for r in records if r.get("trace") and any(v is not None for v in r["trace"]["similarity"])]
    return max(traced, key=lambda r: (r["P"], -r["task"], -r["init"])) if traced else None


def error_report(records: Sequence[dict[str, Any]]) -> tuple[list[str], bool]:
    """Closing lines about errors — per method label, how many episodes ended in an error and the first error's
    text — and whether every episode of some method errored (the run then exits 1)."""
    by_method: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        by_method.setdefault(_label(record), []).append(record)
    lines, all_failed = [], False
    for label, group in by_method.items():
        errored = [r for r in group if r.get("error") is not None]
        if not errored:
            continue
        all_failed |= len(errored) == len(group)
        text = str(errored[0]["error"]).strip()
        first = text.splitlines()[0] if text else "?"
        count = f"{len(errored)} of {len(group)} episode(s)"
        lines.append(f"sgac-eval: {label}: {count} ended with an error; first: {first}")
    return lines, all_failed


def _label(record: dict[str, Any]) -> str:
    params = ",".join(f"{k}={v}" for k, v in sorted(record["params"].items()))
    return f"{record['method']}({params})" if params else str(record["method"])


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sgac-eval`` console script; returns the exit status.

    0: every method had at least one episode that ran to an outcome; 1: every episode of some method ended in an
    error (the closing lines give each method's first error); 2: a bad argument or setting, or an output folder
    another run holds (nothing ran); 130 / 143: stopped by SIGINT / SIGTERM (workers stopped, ``summary.md``
    written for the episodes recorded so far; a rerun with the same ``--out`` resumes).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    plan: RunPlan | None = None
    episodes: list[Any] = []
    with stop_on_signals():
        try:
            try:
                plan = prepare_run(args)
                episodes = plan.planned()
            except (ValueError, TypeError) as exc:
                parser.error(str(exc))
            return _run(args, plan, episodes)
        except RunInterrupted as stop:
            return _stopped(stop, plan, episodes)
        finally:
            if plan is not None:
                plan.lock.release()


def _stopped(stop: RunInterrupted, plan: RunPlan | None, episodes: Sequence[Any]) -> int:
    """After SIGINT / SIGTERM (the run has unwound: workers terminated, results closed): ``summary.md`` and the
    other outputs for the planned episodes recorded so far, one line on stderr; returns ``128 + signal``."""
    code = exit_code(stop.signum)
    if plan is None:
        print(f"sgac-eval: stopped by {stop.name} before any episode ran", file=sys.stderr)
        return code
    out: Path = plan.out
    wanted = {e.key for e in episodes}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResultsFileWarning)
        records = [r for r in read_results(out / RESULTS_FILE) if r["key"] in wanted]
    if records:
        _write_outputs(out, records, plan.sweeps, get_benchmark(plan.benchmark).move_unit)
    print(
        f"sgac-eval: stopped by {stop.name}; {len(records)} of {len(wanted)} planned episodes are recorded in "
        f"{out / RESULTS_FILE}" + (f" and summarised in {out / 'summary.md'}" if records else "")
        + "; rerun with the same --out to resume",
        file=sys.stderr,
    )
    return code


def _run(args: argparse.Namespace, plan: RunPlan, episodes: Sequence[Any]) -> int:
    """Run the prepared plan (the folder's lock held) and write its outputs; returns the exit status."""
    out: Path = plan.out
    out.mkdir(parents=True, exist_ok=True)
    run_config = {
        "policy": plan.source.describe(),
        "methods": [{"name": m.name, "params": dict(m.params)} for m in plan.methods],
        "benchmark": plan.benchmark,
        "P_cm_s" if plan.benchmark == "libero_spatial" else "P": plan.levels,
        "noise": plan.noise,
        "tasks": plan.tasks,
        "episodes": plan.episodes,
        "first_init": plan.first_init,
        "seeds": plan.seeds,
        "envs_per_worker": plan.envs_per_worker,
        "settings": settings_dict(plan.settings),
        "sweeps": [f"{m}.{p}" for m, p in plan.sweeps],
        "platform": {"id": platform_id(), **platform_info()},
    }
    write_atomic(out / "run_config.json", json.dumps(run_config, indent=2, default=str) + "\n")
    for file in plan.resume_from or ():  # in order: a key the folder already has is skipped
        seeded = seed_records(out, file, plan.setup, [e.key for e in episodes])
        print(f"sgac-eval: seeded {out / 'results.jsonl'} with {seeded} record(s) from {file}")
    common = {"setup": plan.setup, "max_attempts": plan.max_attempts}
    if plan.ray is not None:
        plan.shared.take()  # the actors load their own
        records = run_episodes_ray(
            episodes,
            plan.source,
            out,
            settings=plan.settings,
            options=plan.ray,
            progress=not args.no_progress,
            envs_per_worker=plan.envs_per_worker,
            **common,
        )
    else:
        records = run_episodes(
            episodes,
            plan.source,
            out,
            settings=plan.settings,
            workers=plan.workers,
            progress=not args.no_progress,
            shared=plan.shared.take(),
            envs_per_worker=plan.envs_per_worker,
            **common,
        )
    table = _write_outputs(out, records, plan.sweeps, get_benchmark(plan.benchmark).move_unit)
    print(table)
    lines, all_failed = error_report(records)
    for line in lines:
        print(line, file=sys.stderr)
    if lines:
        print(f"sgac-eval: errors are in 'error' of {out / 'results.jsonl'}; a rerun with the same --out retries "
              f"them (at most {plan.max_attempts} attempts per episode)", file=sys.stderr)
    print(f"results: {out / 'results.jsonl'}; table: {out / 'summary.md'}; plots: {out}/*.png")
    return 1 if all_failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
