"""The evaluation config: YAML (``configs/libero_spatial.yaml``) over built-in defaults.

Sections (every key optional; unknown keys are errors so a typo cannot silently fall back to a default):

``policy``         ``horizon`` (H = 16, the scripted expert's chunk length), ``ddim_steps`` (denoising steps of
                   a LeRobot diffusion checkpoint; ``null`` keeps the checkpoint's), ``full_chunk`` (a diffusion
                   checkpoint returns its whole predicted future, not only ``n_action_steps``), ``device``, ``options``
                   (keyword arguments for a ``py:module:factory`` plugin), ``convention`` (the observation
                   layout, ``lowdim`` | ``lerobot`` | ``lerobot_objects`` | ``oft``; ``null``: detected from the
                   checkpoint's input features, see :mod:`eval_libero.sim.conventions`), ``rename_map``
                   (environment key → policy key, as ``lerobot-eval --rename_map``)
``methods``        per method name, its parameters (see :func:`eval_libero.methods.default_params`)
``env``            ``max_steps``, ``num_wait_steps`` (10), ``image_size``; ``null`` max steps / image size take
                   the convention's parity defaults (lowdim 220 / 128 px, lerobot 280 / 360 px, oft 220 / 256 px);
                   (a checkpoint's ``sgac_env.json`` supplies its own ``image_size`` and ``render`` where they are
                   ``null``: the built-in camera policy's 64 px ``lowpoly``);
                   ``render``: the cameras' render passes, ``parity`` (LIBERO's scene, the default), ``fast``
                   (reflections, shadows and MSAA off: 1.7× the camera steps/s here), ``lowpoly`` (``fast`` and
                   visual meshes simplified in the renderer only: 3.95×) or a mapping
                   ``{reflections, shadows, msaa, mesh_cells}`` (:mod:`eval_libero.sim.render`);
                   ``realtime``: ``enabled`` (false), ``latency_ms`` (0), ``model`` (``fixed`` | ``measured``),
                   ``method_latency_ms`` (method → ms), ``idle`` (``still`` | ``repeat``), see
                   :mod:`eval_libero.run.realtime`
``moving_target``  ``levels`` (P in cm/s, at most :func:`~eval_libero.sim.moving_target.max_plate_speed` of the
                   bounds: 600 cm/s by default), ``start`` (``first_step`` | ``grasp``), ``bounds`` (x/y min/max, m)
``noise``          ``levels`` (σ of BID's temporally correlated action noise, :mod:`eval_libero.benchmarks.noise`;
                   ``[0.0]``: none), ``correlation`` (ρ in [0, 1], 0.9 as BID's)
``run``            ``benchmark`` (``libero_spatial`` | ``pusht``, :mod:`eval_libero.benchmarks.base`; with the
                   built-in config a benchmark's own defaults replace LIBERO's tasks, levels and episodes),
                   ``methods``, ``tasks``, ``episodes``, ``seeds``, ``workers``, ``out``: the defaults of the
                   corresponding command-line flags; ``max_attempts`` (attempts in all of an episode that keeps
                   ending in an error: resumes retry it until then), ``first_init`` (the first init state: a run
                   covers init states ``first_init … first_init + episodes − 1``), ``envs_per_worker`` (environments
                   each worker steps in lockstep with one batched policy call per step; 1: one environment)

:func:`load_config` checks every value (types and ranges, :data:`CHECKS`) and raises ``ValueError`` naming the
file, the dotted key and the value. To add a key: put its default in :data:`DEFAULT_CONFIG` (and the YAML) and
its check in :data:`CHECKS`.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from eval_libero.benchmarks.base import BENCHMARK_NAMES, get_benchmark
from eval_libero.methods import METHODS, default_params
from eval_libero.sim.conventions import CONVENTIONS
from eval_libero.sim.env_defaults import check_env_defaults, check_image_size, check_render
from eval_libero.sim.moving_target import CONTROL_PERIOD_S, Bounds, max_plate_speed

__all__ = [
    "CHECKS", "DEFAULT_CONFIG", "QUICK_GUIDED", "QUICK_RUN", "check_config", "check_env_defaults", "load_config",
    "merge_config",
]

DEFAULT_CONFIG: dict[str, Any] = {
    "policy": {
        "horizon": 16,
        "ddim_steps": None,
        "full_chunk": True,
        "device": None,
        "options": {},
        "convention": None,
        "rename_map": {},
    },
    "methods": default_params(),
    "env": {
        "max_steps": None,
        "num_wait_steps": 10,
        "image_size": None,
        "render": None,
        "realtime": {"enabled": False, "latency_ms": 0.0, "model": "fixed", "method_latency_ms": {}, "idle": "still"},
    },
    "moving_target": {
        "levels": [0.0, 1.0, 2.0, 3.0, 5.0],
        "start": "first_step",
        "bounds": {"x_min": -0.20, "x_max": 0.10, "y_min": 0.00, "y_max": 0.32},
    },
    "noise": {"levels": [0.0], "correlation": 0.9},
    "run": {
        "benchmark": "libero_spatial",
        "methods": ["cl", "ol", "ema", "bid", "ac", "sg", "sg+ac"],
        "tasks": list(range(10)),
        "episodes": 50,
        "seeds": [7],
        "workers": 1,
        "out": "runs/sgac-eval",
        "max_attempts": 3,
        "first_init": 0,
        "envs_per_worker": 1,
    },
}
"""Built-in defaults; ``configs/libero_spatial.yaml`` spells out the same values."""

QUICK_GUIDED: tuple[str, ...] = ("sg", "sg+ac")
"""The guided methods the quick run adds when the policy has a model to guide."""

QUICK_RUN: dict[str, Any] = {
    "methods": ["ol", "cl", "ema", "bid", "ac"],
    "levels": [0.0, 2.0],
    "tasks": [0, 3, 6],
    "episodes": 3,
    "seeds": [7],
    "workers": 2,
    "envs_per_worker": 8,
    "out": "runs/sgac-eval-quick",
}
"""What ``sgac-eval`` with no arguments runs (the main job, ``make demo``): methods ol, cl, ema, bid, ac — plus
sg and sg+ac when the policy has a model to guide — × P ∈ {0, 2} cm/s × tasks 0, 3, 6 × init states 0–2, on 2
worker processes of 8 environments each (the best N measured by ``benchmarks/bench_batched_eval.py``): 126
episodes with the built-in policy, sized to finish in well under 20 minutes on a 2-core CPU (measured time in
the README)."""


_OPEN_MAPPINGS = ("options", "rename_map", "method_latency_ms")


def merge_config(base: Mapping[str, Any], override: Mapping[str, Any], where: str = "config") -> dict[str, Any]:
    """``base`` updated by ``override`` (nested dicts merged); keys ``base`` lacks raise ``ValueError``.

    Open-ended mappings (``policy.options``, ``policy.rename_map``, ``env.realtime.method_latency_ms``) take any
    keys.
    """
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if key not in out:
            raise ValueError(f"{where}: unknown key {key!r}; expected one of {sorted(out)}")
        if isinstance(out[key], dict) and key not in _OPEN_MAPPINGS:
            if not isinstance(value, Mapping):
                raise ValueError(f"{where}.{key} must be a mapping, got {value!r}")
            out[key] = merge_config(out[key], value, f"{where}.{key}")
        else:
            out[key] = copy.deepcopy(value)
    return out


# ---------------------------------------------------------------------------------------------- value checks
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int_at_least(minimum: int) -> Callable[[Any], str | None]:
    return lambda v: None if _is_int(v) and v >= minimum else f"must be an int >= {minimum}"


def _optional(check: Callable[[Any], str | None]) -> Callable[[Any], str | None]:
    return lambda v: None if v is None else (None if check(v) is None else f"{check(v)} or null")


def _one_of(*choices: Any) -> Callable[[Any], str | None]:
    return lambda v: None if v in choices else f"must be one of {', '.join(map(repr, choices))}"


def _list_of(item: Callable[[Any], bool], what: str) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        ok = isinstance(v, list) and len(v) > 0 and all(item(x) for x in v)
        return None if ok else f"must be a non-empty list of {what}"

    return check


def _tasks(v: Any) -> str | None:
    if v == "all":
        return None
    return _list_of(lambda t: _is_int(t) and t >= 0, "task indices >= 0")(v)


def _method_latencies(v: Any) -> str | None:
    ok = isinstance(v, Mapping) and all(k in METHODS and _is_number(x) and x >= 0 for k, x in v.items())
    return None if ok else f"must be a mapping of method name ({', '.join(METHODS)}) to a latency in ms >= 0"


def render_settings(value: str | Mapping[str, Any]) -> Any:
    """``env.render`` (a preset name or a mapping) as :class:`~eval_libero.sim.render.RenderSettings`."""
    from eval_libero.sim.render import RENDER_PRESETS, RenderSettings

    return RENDER_PRESETS[value] if isinstance(value, str) else RenderSettings(**value)


def _rename_map(v: Any) -> str | None:
    ok = isinstance(v, Mapping) and all(isinstance(k, str) and isinstance(x, str) for k, x in v.items())
    return None if ok else "must be a mapping of environment key to policy key (strings)"


CHECKS: dict[str, Callable[[Any], str | None]] = {
    "policy.horizon": _int_at_least(1),
    "policy.ddim_steps": _optional(_int_at_least(1)),
    "policy.full_chunk": lambda v: None if isinstance(v, bool) else "must be true or false",
    "policy.device": lambda v: None if v is None or (isinstance(v, str) and v.strip()) else "must be a string or null",
    "policy.options": lambda v: None if isinstance(v, Mapping) else "must be a mapping",
    "policy.convention": _optional(_one_of(*CONVENTIONS)),
    "policy.rename_map": _rename_map,
    "env.max_steps": _optional(_int_at_least(1)),
    "env.num_wait_steps": _int_at_least(0),
    "env.image_size": _optional(check_image_size),
    "env.render": _optional(check_render),
    "env.realtime.enabled": lambda v: None if isinstance(v, bool) else "must be true or false",
    "env.realtime.latency_ms": lambda v: None if _is_number(v) and v >= 0 else "must be a number of ms >= 0",
    "env.realtime.model": _one_of("fixed", "measured"),
    "env.realtime.method_latency_ms": _method_latencies,
    "env.realtime.idle": _one_of("still", "repeat"),
    "moving_target.levels": _list_of(lambda p: _is_number(p) and p >= 0, "finite plate speeds >= 0 (cm/s)"),
    "moving_target.start": _one_of("first_step", "grasp"),
    "moving_target.bounds.x_min": lambda v: None if _is_number(v) else "must be a finite number (m)",
    "moving_target.bounds.x_max": lambda v: None if _is_number(v) else "must be a finite number (m)",
    "moving_target.bounds.y_min": lambda v: None if _is_number(v) else "must be a finite number (m)",
    "moving_target.bounds.y_max": lambda v: None if _is_number(v) else "must be a finite number (m)",
    "noise.levels": _list_of(lambda x: _is_number(x) and x >= 0, "finite noise strengths >= 0"),
    "noise.correlation": lambda v: None if _is_number(v) and 0 <= v <= 1 else "must be a number in [0, 1]",
    "run.benchmark": _one_of(*BENCHMARK_NAMES),
    "run.methods": _list_of(lambda m: m in METHODS, f"method names ({', '.join(METHODS)})"),
    "run.tasks": _tasks,
    "run.episodes": _int_at_least(1),
    "run.seeds": _list_of(lambda x: _is_int(x) and x >= 0, "ints >= 0"),
    "run.workers": _int_at_least(1),
    "run.out": lambda v: None if isinstance(v, str) and v.strip() else "must be a folder path",
    "run.max_attempts": _int_at_least(1),
    "run.envs_per_worker": _int_at_least(1),
    "run.first_init": _int_at_least(0),
}
"""Per dotted config key, a check returning ``None`` (valid) or what the value must be."""


def _get(config: Mapping[str, Any], dotted: str) -> Any:
    value: Any = config
    for part in dotted.split("."):
        value = value[part]
    return value


def check_config(config: Mapping[str, Any], where: str = "config") -> None:
    """Check every value of a merged config (:data:`CHECKS`); raises ``ValueError`` naming ``where``, the key
    and the value. Method parameters are checked by :func:`eval_libero.methods.method_spec` when a run is built."""
    for key, check in CHECKS.items():
        value = _get(config, key)
        problem = check(value)
        if problem is not None:
            raise ValueError(f"{where}: {key} {problem}, got {value!r}")
    b = config["moving_target"]["bounds"]
    if not (b["x_min"] < b["x_max"] and b["y_min"] < b["y_max"]):
        raise ValueError(f"{where}: moving_target.bounds must have x_min < x_max and y_min < y_max, got {dict(b)}")
    bench = get_benchmark(config["run"]["benchmark"], f"{where}: run.benchmark")
    run = config["run"]
    tasks = run["tasks"]
    if tasks != "all" and any(t >= bench.num_tasks for t in tasks):
        raise ValueError(f"{where}: run.tasks must be task indices in [0, {bench.num_tasks}) for {bench.title}, "
                         f"got {tasks!r}")
    top_init = bench.num_init_states
    if top_init is not None and run["episodes"] > top_init:
        raise ValueError(f"{where}: run.episodes must be an int in [1, {top_init}], got {run['episodes']!r}")
    if top_init is not None and run["first_init"] >= top_init:
        raise ValueError(f"{where}: run.first_init must be an int in [0, {top_init}), got {run['first_init']!r}")
    if bench.name != "libero_spatial":
        return
    top = max_plate_speed(Bounds(**b))
    fast = [p for p in config["moving_target"]["levels"] if p > top]
    if fast:
        raise ValueError(
            f"{where}: moving_target.levels must be plate speeds <= {top:g} cm/s (the most moving_target.bounds "
            f"hold in one {CONTROL_PERIOD_S * 1000:g} ms control step), got {fast[0]!r}"
        )


def load_config(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The defaults, overridden by the YAML file at ``path`` (when given), every value checked.

    Raises ``ValueError`` naming the file (and the key and value, or YAML's line and column) for a missing or
    unreadable file, invalid YAML, an unknown key or a bad value.
    """
    if path is None:
        return copy.deepcopy(DEFAULT_CONFIG)
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"--config {str(path)!r}: no such file")
    import yaml

    try:
        data = yaml.safe_load(file.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as exc:
        raise ValueError(f"--config {str(path)!r}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        detail = " ".join(str(exc).split())
        raise ValueError(f"--config {str(path)!r}: not valid YAML: {detail}") from None
    if not isinstance(data, Mapping):
        raise ValueError(f"--config {str(path)!r}: the top level must be a mapping")
    methods = data.get("methods") or {}
    if not isinstance(methods, Mapping):
        raise ValueError(f"--config {str(path)!r}: methods must be a mapping of method name to parameters")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"--config {str(path)!r}: unknown methods {unknown}; choose from {', '.join(METHODS)}")
    for name, params in methods.items():
        if params is not None and not isinstance(params, Mapping):
            raise ValueError(f"--config {str(path)!r}: methods.{name} must be a mapping of parameters, got {params!r}")
    config = merge_config(DEFAULT_CONFIG, data, where=str(path))
    check_config(config, where=str(path))
    return config
