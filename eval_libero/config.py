"""The evaluation config: YAML (``configs/libero_spatial.yaml``) over built-in defaults.

Sections (every key optional; unknown keys are errors so a typo cannot silently fall back to a default):

``policy``         ``horizon`` (H = 16, the scripted expert's chunk length), ``ddim_steps`` (denoising steps of
                   a LeRobot diffusion checkpoint; ``null`` keeps the checkpoint's), ``full_chunk`` (a diffusion
                   checkpoint returns its whole predicted future, not only ``n_action_steps``), ``device``, ``options``
                   (keyword arguments for a ``py:module:factory`` plugin)
``methods``        per method name, its parameters (see :data:`eval_libero.methods.DEFAULT_METHOD_PARAMS`)
``env``            ``max_steps`` (220), ``num_wait_steps`` (10), ``image_size`` (128)
``moving_target``  ``levels`` (P in cm/s), ``start`` (``first_step`` | ``grasp``), ``bounds`` (x/y min/max, m)
``run``            ``methods``, ``tasks``, ``episodes``, ``seeds``, ``workers``, ``out``: the defaults of the
                   corresponding command-line flags
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from eval_libero.methods import DEFAULT_METHOD_PARAMS, METHOD_NAMES

__all__ = ["DEFAULT_CONFIG", "QUICK_RUN", "load_config", "merge_config"]

DEFAULT_CONFIG: dict[str, Any] = {
    "policy": {"horizon": 16, "ddim_steps": None, "full_chunk": True, "device": None, "options": {}},
    "methods": copy.deepcopy(DEFAULT_METHOD_PARAMS),
    "env": {"max_steps": 220, "num_wait_steps": 10, "image_size": 128},
    "moving_target": {
        "levels": [0.0, 1.0, 2.0, 3.0, 5.0],
        "start": "first_step",
        "bounds": {"x_min": -0.20, "x_max": 0.10, "y_min": 0.00, "y_max": 0.32},
    },
    "run": {
        "methods": ["cl", "ol", "ema", "bid", "ac", "sg", "sg+ac"],
        "tasks": list(range(10)),
        "episodes": 50,
        "seeds": [7],
        "workers": 1,
        "out": "runs/sgac-eval",
    },
}
"""Built-in defaults; ``configs/libero_spatial.yaml`` spells out the same values."""

QUICK_RUN: dict[str, Any] = {
    "methods": ["ol", "cl", "ema", "bid", "ac"],
    "levels": [0.0, 2.0],
    "tasks": [0, 3, 6],
    "episodes": 3,
    "seeds": [7],
    "workers": 2,
    "out": "runs/sgac-eval-quick",
}
"""What ``sgac-eval`` with no arguments runs (the main job, ``make demo``): methods ol, cl, ema, bid, ac — plus
sg and sg+ac when the policy has a model to guide — × P ∈ {0, 2} cm/s × tasks 0, 3, 6 × init states 0–2, on 2
worker processes: 126 episodes with the built-in policy, sized to finish in well under 20 minutes on a 2-core
CPU (measured time in ``docs/RESULTS.md``)."""


def merge_config(base: Mapping[str, Any], override: Mapping[str, Any], where: str = "config") -> dict[str, Any]:
    """``base`` updated by ``override`` (nested dicts merged); keys ``base`` lacks raise ``ValueError``.

    Open-ended mappings (``policy.options``) take any keys.
    """
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if key not in out:
            raise ValueError(f"{where}: unknown key {key!r}; expected one of {sorted(out)}")
        if isinstance(out[key], dict) and key != "options":
            if not isinstance(value, Mapping):
                raise ValueError(f"{where}.{key} must be a mapping, got {value!r}")
            out[key] = merge_config(out[key], value, f"{where}.{key}")
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_config(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The defaults, overridden by the YAML file at ``path`` (when given)."""
    if path is None:
        return copy.deepcopy(DEFAULT_CONFIG)
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"--config {str(path)!r}: no such file")
    import yaml

    data = yaml.safe_load(file.read_text(encoding="utf-8")) or {}
    if not isinstance(data, Mapping):
        raise ValueError(f"--config {str(path)!r}: the top level must be a mapping")
    methods = data.get("methods") or {}
    unknown = [m for m in methods if m not in METHOD_NAMES]
    if unknown:
        raise ValueError(f"--config {str(path)!r}: unknown methods {unknown}; choose from {', '.join(METHOD_NAMES)}")
    return merge_config(DEFAULT_CONFIG, data, where=str(path))
