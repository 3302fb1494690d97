"""Evaluation methods: a method name plus its parameters → a chunk executor and, for guided methods, guidance.

==========  =================================================================================================
method      what runs (parameters from the config's ``methods:`` section)
==========  =================================================================================================
``ol``      :class:`~sgac_vla.executors.OpenLoop` ``(h)``: query every ``h`` steps (``h = H/2 = 8``)
``cl``      :func:`~sgac_vla.executors.ClosedLoop`: query every step, execute the first action
``ema``     :class:`~sgac_vla.executors.TemporalEnsemble` ``(lam)``
``bid``     :class:`~sgac_vla.executors.BidirectionalDecoding` ``(h, num_samples, num_modes, beta)``, with
            ``weak_checkpoint`` (an early checkpoint of the same run) for forward contrast; ``null``: strong only
``ac``      :class:`~sgac_vla.executors.AdaptiveChunking` ``(tau, metric)``
``sg``      self-guidance (``w``, ``negative="past"``, ``delta_t``) with the ``executor`` named (``cl``)
``sg+ac``   self-guidance with adaptive chunking (``w``, ``tau``, ``metric``)
``ag``      AutoGuidance: guidance against a weaker checkpoint (``w``, ``weak_checkpoint``) with ``executor``
==========  =================================================================================================

Guided methods call :func:`sgac_vla.apply_self_guidance` on the policy's model. A policy without a model (the
scripted expert) cannot be guided: :func:`check_methods` rejects those methods before any episode runs, rather
than report unguided numbers under a guided name.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eval_libero.policies import EpisodePolicy, PolicySource
from sgac_vla import GuidanceHandle, apply_self_guidance, make_executor
from sgac_vla.executors import ChunkExecutor
from sgac_vla.guidance import check_weight

__all__ = [
    "DEFAULT_METHOD_PARAMS",
    "GUIDED_METHODS",
    "METHOD_NAMES",
    "MethodRun",
    "MethodSpec",
    "build_method",
    "check_methods",
    "method_spec",
]

METHOD_NAMES: tuple[str, ...] = ("ol", "cl", "ema", "bid", "sg", "ac", "sg+ac", "ag")
GUIDED_METHODS = frozenset({"sg", "sg+ac", "ag"})

DEFAULT_METHOD_PARAMS: dict[str, dict[str, Any]] = {
    "ol": {"h": 8},
    "cl": {},
    "ema": {"lam": 0.5},
    "bid": {"h": 8, "num_samples": 15, "num_modes": 3, "beta": 0.99, "weak_checkpoint": None},
    "ac": {"tau": 0.97, "metric": "cos"},
    "sg": {"w": 1.0, "delta_t": 1, "negative": "past", "executor": "cl"},
    "sg+ac": {"w": 1.0, "delta_t": 1, "negative": "past", "tau": 0.97, "metric": "cos"},
    "ag": {"w": 1.0, "weak_checkpoint": None, "executor": "cl"},
}
"""The paper's settings (H = 16): OL executes H/2, EMA λ = 0.5, BID N = 15 / 3 modes, AC cosine τ = 0.97 (closed-
loop setting; 0.99 in the open-loop setting), SG Δt = 1."""

_EXECUTOR_PARAMS = {"ol": ("h",), "cl": (), "ema": ("lam",), "ac": ("tau", "metric")}
_GUIDANCE_KEYS = ("w", "delta_t", "negative")


@dataclass(frozen=True)
class MethodSpec:
    """A method and its full parameter set (defaults merged with the config)."""

    name: str
    params: Mapping[str, Any]

    @property
    def label(self) -> str:
        """Canonical identity string: the name and its parameters as sorted JSON."""
        return f"{self.name}{json.dumps(dict(self.params), sort_keys=True)}"


def method_spec(name: str, overrides: Mapping[str, Any] | None = None) -> MethodSpec:
    """Validate a method name and its parameters; unknown names, keys or bad values raise ``ValueError``."""
    if name not in METHOD_NAMES:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHOD_NAMES)}")
    params = dict(DEFAULT_METHOD_PARAMS[name])
    for key, value in (overrides or {}).items():
        if key not in params:
            raise ValueError(f"method {name!r} has no parameter {key!r}; its parameters: {sorted(params)}")
        params[key] = value
    spec = MethodSpec(name=name, params=params)
    _validate(spec)
    return spec


def _validate(spec: MethodSpec) -> None:
    p = dict(spec.params)
    if "w" in p:
        check_weight(p["w"])
    if spec.name in ("sg", "ag") and p["executor"] not in _EXECUTOR_PARAMS:
        raise ValueError(
            f"method {spec.name!r}: executor must be one of {sorted(_EXECUTOR_PARAMS)}, got {p['executor']!r}"
        )
    weak = p.get("weak_checkpoint")
    if spec.name == "ag" and weak is None:
        raise ValueError("method 'ag' needs methods.ag.weak_checkpoint: a weaker LeRobot checkpoint directory")
    if weak is not None and not (Path(str(weak)) / "config.json").is_file():
        raise ValueError(f"methods.{spec.name}.weak_checkpoint {weak!r} is not a LeRobot checkpoint directory")
    # building the executor on a dummy policy checks every executor parameter's range
    _executor(spec, lambda obs: None)


def _executor(spec: MethodSpec, chunk_policy: Any, weak: Any = None) -> ChunkExecutor:
    p = dict(spec.params)
    name = spec.name
    if name in ("sg", "ag"):
        name = p["executor"]
    elif name == "sg+ac":
        name = "ac"
    if name == "bid":
        keys: Sequence[str] = ("h", "num_samples", "num_modes", "beta")
    else:
        keys = _EXECUTOR_PARAMS[name]
    extra = {"weak": weak} if weak is not None else {}
    return make_executor(name, chunk_policy, **{k: p[k] for k in keys if k in p}, **extra)


def check_methods(specs: Sequence[MethodSpec], source: PolicySource) -> None:
    """Refuse guided methods for a policy that has no model to guide (before any episode starts)."""
    guided = [s.name for s in specs if s.name in GUIDED_METHODS]
    if guided and not source.guidable:
        raise ValueError(
            f"methods {guided} need a generative model to guide, but policy {source.describe()['policy']!r} has "
            "none (the scripted expert is a controller); use a LeRobot checkpoint or a plugin with a model"
        )


@dataclass
class MethodRun:
    """A method bound to one environment's policy: the executor, and the guidance handle when guided."""

    spec: MethodSpec
    executor: ChunkExecutor
    handle: GuidanceHandle | None

    def reset(self) -> None:
        """New episode: forget the executor's plans and the guidance's past."""
        self.executor.reset()
        if self.handle is not None:
            self.handle.reset()

    def close(self) -> None:
        """Undo the guidance patches (the model is plain again)."""
        if self.handle is not None:
            self.handle.remove()
            self.handle = None


def _weak_model(path: str) -> Any:
    from eval_libero.policies import LeRobotSource

    policy, _, _ = LeRobotSource(path).load()
    return policy


def build_method(spec: MethodSpec, policy: EpisodePolicy) -> MethodRun:
    """Executor (and guidance on ``policy.model``) for ``spec``."""
    handle = None
    if spec.name in GUIDED_METHODS:
        if policy.model is None:
            raise ValueError(f"method {spec.name!r} needs a model to guide; this policy has none")
        p = dict(spec.params)
        if spec.name == "ag":
            weak = _weak_model(p["weak_checkpoint"])
            handle = apply_self_guidance(policy.model, w=p["w"], negative="weak", weak_model=weak)
        else:
            handle = apply_self_guidance(policy.model, w=p["w"], negative=p["negative"], delta_t=p["delta_t"])
    if spec.name == "bid":
        num_samples = int(spec.params["num_samples"])
        weak_path = spec.params.get("weak_checkpoint")
        weak = None
        if weak_path is not None:
            weak_model = _weak_model(str(weak_path))
            weak = lambda obs: policy.sample_with(weak_model, obs, num_samples)  # noqa: E731
        executor = _executor(spec, lambda obs: policy.sample(obs, num_samples), weak=weak)
    else:
        executor = _executor(spec, policy)
    return MethodRun(spec=spec, executor=executor, handle=handle)
