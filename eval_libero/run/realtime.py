"""Real-time evaluation (``sgac-eval --realtime``): the simulator keeps stepping while the policy computes.

Without it the harness pauses the world during every policy call, so a method's inference cost never shows in its
success rate. With it, each call has a latency L and spans k = ⌈L / 50 ms⌉ control steps (20 Hz): the plate keeps
sliding and the robot runs what the executor still has queued, or the *idle* action when the queue is empty; the
chunk arrives k steps after the observation it was computed from and its first k (stale) actions are dropped;
then the method's executor merges it by its own rule (:mod:`sgac_vla.execution` states the semantics per rule).

Settings (config ``env.realtime``; ``--realtime``, ``--latency-ms``, ``--latency-model``):

=====================  ===========================================================================================
``enabled``            run in real time (``false``: today's paused world, records unchanged)
``latency_ms``         L of every call, ms (``model: fixed``; deterministic, so results reproduce)
``model``              ``fixed`` (L from the config) or ``measured`` (L = each call's measured wall time here)
``method_latency_ms``  per method name, a fixed L that replaces ``latency_ms`` (e.g. ``{bid: 300}``: a stated
                       cost model per method family)
``idle``               what runs when the queue is empty: ``still`` (zero motion, the gripper command kept — what a
                       position-controlled arm does when no command arrives; LIBERO's actions are deltas) or
                       ``repeat`` (the last action again). Before the episode's first action both run LIBERO's
                       no-op (no motion, gripper open).
=====================  ===========================================================================================

The settings are part of the run's setup (resume refuses another setup), and each episode's key carries its
method's realtime tag (:meth:`RealtimeSettings.tag`), so records of runs at different L never share a key and
can live in one study file. Records gain ``realtime`` (the tag plus ``delay_steps``, ``calls``, ``idle_steps``)
and ``call_latency_ms`` (L of every call, ms).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor

from eval_libero.methods import METHODS
from eval_libero.sim.tasks import NOOP_ACTION
from sgac_vla.execution import CONTROL_PERIOD_MS, LATENCY_MODELS, ChunkDriver, IdleRule, Latency, delay_steps

__all__ = [
    "IDLE_RULES",
    "RealtimeSettings",
    "check_realtime",
    "idle_rule",
    "realtime_fields",
]

IdleName = Literal["still", "repeat"]
IDLE_RULES: tuple[str, ...] = ("still", "repeat")
_GRIPPER = 6  # index of the gripper command in LIBERO's 7-d action


@dataclass(frozen=True)
class RealtimeSettings:
    """The real-time mode's settings (validated on construction; see the module docstring).

    Attributes:
        latency_ms: fixed L per call, ms (finite, >= 0).
        model: ``"fixed"`` or ``"measured"``.
        method_latency_ms: method name → fixed L (ms) replacing ``latency_ms`` for that method.
        idle: ``"still"`` or ``"repeat"``.
    """

    latency_ms: float = 0.0
    model: Literal["fixed", "measured"] = "fixed"
    method_latency_ms: Mapping[str, float] = field(default_factory=dict)
    idle: IdleName = "still"

    def __post_init__(self) -> None:
        if self.model not in LATENCY_MODELS:
            raise ValueError(f"realtime model must be 'fixed' or 'measured', got {self.model!r}")
        Latency(self.latency_ms)  # raises naming the value
        object.__setattr__(self, "latency_ms", float(self.latency_ms))
        if not isinstance(self.method_latency_ms, Mapping):
            raise ValueError(f"realtime method_latency_ms must be a mapping, got {self.method_latency_ms!r}")
        per_method = {}
        for name, ms in self.method_latency_ms.items():
            if name not in METHODS:
                raise ValueError(f"realtime method_latency_ms: unknown method {name!r}; choose from {tuple(METHODS)}")
            try:
                per_method[name] = Latency(ms).ms
            except ValueError:
                raise ValueError(f"realtime method_latency_ms.{name} must be a number of ms >= 0, got {ms!r}") from None
        if per_method and self.model == "measured":
            raise ValueError("realtime method_latency_ms sets fixed latencies: it needs model 'fixed', not 'measured'")
        object.__setattr__(self, "method_latency_ms", dict(sorted(per_method.items())))
        if self.idle not in IDLE_RULES:
            raise ValueError(f"realtime idle must be 'still' or 'repeat', got {self.idle!r}")

    def latency_ms_for(self, method: str) -> float | None:
        """The fixed L of ``method``'s calls, ms (``None`` under the measured model)."""
        if self.model == "measured":
            return None
        return float(self.method_latency_ms.get(method, self.latency_ms))

    def latency(self, method: str, period_ms: float = CONTROL_PERIOD_MS) -> Latency:
        """The latency model of ``method``'s calls, on a control period of ``period_ms`` (LIBERO's 50 ms by
        default; the benchmark's, e.g. Push-T's 100 ms)."""
        ms = self.latency_ms_for(method)
        return Latency(model="measured", period_ms=period_ms) if ms is None else Latency(ms, period_ms=period_ms)

    def tag(self, method: str) -> dict[str, Any]:
        """What identifies ``method``'s episodes in this mode (part of their key and of their records)."""
        return {"model": self.model, "latency_ms": self.latency_ms_for(method), "idle": self.idle}

    def outcome_fields(self) -> dict[str, Any]:
        """Plain data for the run's setup."""
        return {
            "latency_ms": self.latency_ms,
            "model": self.model,
            "method_latency_ms": dict(self.method_latency_ms),
            "idle": self.idle,
        }


def idle_rule(name: IdleName, first: Callable[[], Tensor] | None = None) -> IdleRule:
    """The idle action of a row whose queue is empty: ``still`` / ``repeat`` (see the module docstring); before the
    row's first action, ``first()`` when given (a benchmark's hold, e.g. Push-T's agent position), else LIBERO's
    no-op."""
    noop = torch.as_tensor(NOOP_ACTION, dtype=torch.float32)
    if name not in IDLE_RULES:
        raise ValueError(f"realtime idle must be 'still' or 'repeat', got {name!r}")

    def idle(last: Tensor | None) -> Tensor:
        if last is None:
            return first() if first is not None else noop.clone()
        if name == "repeat":
            return last
        out = torch.zeros_like(last)
        out[_GRIPPER] = last[_GRIPPER]
        return out

    return idle


def realtime_fields(
    driver: ChunkDriver, settings: RealtimeSettings, method: str, row: int = 0, period_ms: float = CONTROL_PERIOD_MS
) -> dict[str, Any]:
    """The record fields of a real-time episode (row ``row`` of the driver's batch; ``period_ms``: the benchmark's
    control period)."""
    calls = [c for c in driver.calls if row in c.rows]
    per_call, delays = [c.latency_ms for c in calls], [c.delay_steps for c in calls]
    idle = driver.idle_steps
    tag = settings.tag(method)
    fixed = tag["latency_ms"]
    return {
        "realtime": {
            **tag,
            "delay_steps": None if fixed is None else delay_steps(fixed, period_ms),
            "calls": len(per_call),
            "max_delay_steps": max(delays, default=0),
            "idle_steps": idle[row] if row < len(idle) else 0,
        },
        "call_latency_ms": [round(ms, 3) for ms in per_call],
    }


def check_realtime(
    settings: RealtimeSettings | None, methods: Sequence[str], horizon: int | None, period_ms: float = CONTROL_PERIOD_MS
) -> None:
    """Refuse, before any episode, a fixed latency under which a whole chunk of H actions would be stale.

    Raises ``ValueError`` naming the setting, the method and the numbers.
    """
    if settings is None or horizon is None:
        return
    for method in dict.fromkeys(methods):
        ms = settings.latency_ms_for(method)
        if ms is None:
            continue
        k = delay_steps(ms, period_ms)
        if k >= horizon:
            key = "method_latency_ms." + method if method in settings.method_latency_ms else "latency_ms"
            raise ValueError(
                f"env.realtime.{key} = {ms:g} ms spans k = {k} control steps of {period_ms:g} ms, so every action of "
                f"{method}'s H = {horizon} chunks would be stale (k must be < H)"
            )
