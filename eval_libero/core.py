"""The harness's lowest layer: names and identities every other layer shares, importing nothing of the harness.

* :func:`episode_key`: an episode's identity string, the key of its record;
* :func:`episode_seed`: the per-episode seed derived from a base seed, the task and the init state alone, never from
  the run order or the worker count.

Layers (each imports only from those below it): ``core`` < ``sim`` < ``benchmarks`` < ``policies`` < ``methods`` <
``run`` < ``config``, ``reporting``, ``training`` < ``cli`` (``tests/test_layers.py``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["check_int", "episode_key", "episode_seed"]

def check_int(value: Any, name: str, minimum: int) -> None:
    """Refuse ``value`` unless it is an int (not a bool) >= ``minimum``, naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def episode_key(  # noqa: PLR0913
    method_label: str,
    P: float,  # noqa: N803 - P is the paper's name
    task: int,
    init: int,
    seed: int,
    realtime: Mapping[str, Any] | None = None,
    noise: float = 0.0,
) -> str:
    """The identity string of an episode (stable across runs and processes); a real-time episode's ends with
    ``{"realtime": tag}``, so runs at different latencies never share a key, and a noisy one's with
    ``{"noise": σ}`` (a key without either is the key of every episode recorded before they existed)."""
    parts: list[Any] = [method_label, float(P), int(task), int(init), int(seed)]
    if realtime is not None:
        parts.append({"realtime": dict(realtime)})
    if noise:
        parts.append({"noise": float(noise)})
    return json.dumps(parts, sort_keys=True)


def episode_seed(base_seed: int, task: int, init: int) -> int:
    """The per-episode seed derived from a ``--seeds`` value: independent of run order and worker count.

    Raises ``ValueError`` for a base seed that is not an int >= 0.
    """
    check_int(base_seed, "base seed", 0)
    return int(np.random.SeedSequence([int(base_seed), int(task), int(init)]).generate_state(1)[0])
