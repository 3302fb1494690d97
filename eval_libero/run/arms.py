"""Evaluation methods: a method name plus its parameters → a chunk executor and, for guided methods, guidance.

==========  =================================================================================================
method      what runs (parameters from the config's ``methods:`` section)
==========  =================================================================================================
``ol``      :class:`~sgac_vla.executors.OpenLoop` ``(h)``: query every ``h`` steps (``null``: the checkpoint's
            ``n_action_steps``, 8 = H/2 for the built-in policy; 8 when the policy does not say)
``cl``      :func:`~sgac_vla.executors.ClosedLoop`: query every step, execute the first action
``ema``     :class:`~sgac_vla.executors.TemporalEnsemble` ``(lam)``
``bid``     :class:`~sgac_vla.executors.BidirectionalDecoding` ``(h, num_samples, num_modes, beta)``, with
            ``weak_checkpoint`` (an early checkpoint of the same run) for forward contrast; ``null``: the one the
            policy ships (``<checkpoint>/weak``, as the built-in policy does), else strong samples only
``ac``      :class:`~sgac_vla.executors.AdaptiveChunking` ``(tau, metric, stats, chunk)`` and its options
            ``window``, ``gripper``, ``keep``, ``confirm``, ``center``, ``append``, ``blend``, ``period``, ``probe``
            (a LeRobot DiffusionPolicy's sampler stops after ``probe`` denoising steps when its clean-sample
            prediction agrees with the plan; ``ac`` only, latency 0)
            (:class:`~sgac_vla.execution.rules.AdaptiveChunkingRule`)
``sg``      self-guidance (``w``, ``negative="past"``, ``delta_t``, ``kind``, ``layers``, ``keys``: the observation
            entries taken from the past, ``null``: all; ``w_schedule``: ``w`` over the denoising steps) with the
            ``executor`` named (``cl``)
``sg+ac``   self-guidance with adaptive chunking (``w``, ``kind``, ``layers``, ``keys``, ``w_schedule``, ``tau``,
            ``metric``, ``stats``, ``chunk`` and AC's options)
``ag``      AutoGuidance: guidance against a weaker checkpoint (``w``, ``weak_checkpoint``; ``null``: the one the
            policy ships; ``w_schedule``) with ``executor``
``rtc``     real-time chunking (LeRobot's RTC, π0 / π0.5 / SmolVLA checkpoints): :class:`~sgac_vla.executors.OpenLoop`
            ``(h)`` by :class:`~sgac_vla.execution.rules.RTCRule`: the next call starts after
            ``h`` actions while the chunk keeps running, its first k actions inpainted onto them
            (``execution_horizon``, ``max_guidance_weight``, ``schedule``: LeRobot's ``RTCConfig``); under
            ``--realtime`` with the run's latency, else with k = 0
==========  =================================================================================================

Each method is one :class:`sgac_vla.SGACConfig` (:attr:`MethodSpec.typed`; :meth:`MethodSpec.config` with the
runtime objects): the flat parameters above are read by :meth:`~sgac_vla.SGACConfig.from_flat`, the same reader
``sgac-rollout`` and the policy server use; whether an arm is guided, uses a weak model or runs RTC is read off that
typed configuration (:attr:`MethodSpec.guided`, :attr:`~MethodSpec.uses_weak_model`, :attr:`~MethodSpec.rtc`),
and :func:`arm_driver` gives the driver the episode loop runs for it (:mod:`eval_libero.run.loop`). Executor names
are the executor registry's keys (:data:`sgac_vla.executors.EXECUTORS`); defaults other than the harness's own
(OL's ``h = H/2 = 8``) are read off the rules (:mod:`sgac_vla.execution.rules`) and :data:`sgac_vla.guidance.DEFAULT_W`.

``kind`` picks the self-guidance of ``sg`` / ``sg+ac``: ``auto`` (the adapter for the model: velocity guidance for
π0 / π0.5 / SmolVLA, ε guidance for a DiffusionPolicy) or ``activation`` (OpenVLA-OFT-style steering of the
transformer blocks ``layers``, e.g. ``[-2, -1]``, on the same checkpoint); ``velocity`` / ``epsilon`` force an
adapter. ``kind`` and ``layers`` stay out of a method's identity (:attr:`MethodSpec.label`) at their defaults
(``auto``, ``null``), so results recorded before they existed keep their keys.

AC's ``stats`` and ``chunk`` (``ac`` / ``sg+ac``) pick what AC compares: ``stats: raw`` (default) compares the
actions in env units, ``checkpoint`` in the checkpoint's own normalised action space
(:class:`~sgac_vla.executors.ActionStats` from its postprocessor's statistics,
:attr:`~eval_libero.policies.EpisodePolicy.action_stats`); ``chunk: null`` (default) gives AC the whole
predicted future the policy returns, an int only its first ``chunk`` actions (8: the built-in policy's
``n_action_steps``). At their defaults they are left out of :attr:`MethodSpec.params` (so of records, labels and
episode keys): runs recorded before they existed stay identical.

OL's and BID's ``prefetch`` (``ol`` / ``bid``, real time only): ``true`` asks for the next chunk while ``k`` actions
are still planned, so it arrives as they run out (the rule's ``prefetch``,
LeRobot's async client's early request); ``false`` (default, left out of the params like AC's ``stats``) asks when
the plan is empty. Without ``--realtime`` it changes nothing, so it is refused there.

A policy without a model (the scripted expert) cannot be guided: :func:`check_methods` rejects guided methods
before any episode runs, rather than report unguided numbers under a guided name; likewise ``stats: checkpoint``
for a policy without action statistics.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eval_libero.core import GUIDED_METHODS, METHOD_NAMES
from eval_libero.policies import EpisodePolicy, PolicySource
from eval_libero.run.realtime import RealtimeSettings, idle_rule
from sgac_vla import Composition, SGACConfig
from sgac_vla.execution import PAPER_AC, ChunkDriver, RTCRule
from sgac_vla.executors import ActionStats, executor_defaults
from sgac_vla.guidance import DEFAULT_W, PastObservation, check_schedule, check_weight

if TYPE_CHECKING:
    from torch import Tensor

__all__ = [
    "DEFAULT_METHOD_PARAMS",
    "PAPER_AC_PARAMS",
    "GUIDED_METHODS",
    "METHOD_NAMES",
    "MethodSpec",
    "OL_DEFAULT_H",
    "arm_driver",
    "build_method",
    "check_methods",
    "load_weak_model",
    "method_config",
    "method_spec",
]

_SG_EXECUTORS: tuple[str, ...] = ("ac", "cl", "ema", "ol")
"""Executors a guided method may name (BID samples N chunks per step: it is its own method)."""


def _defaults(executor: str, *keys: str) -> dict[str, Any]:
    defaults = executor_defaults(executor)
    return {key: defaults[key] for key in keys}


_GUIDANCE_DEFAULTS: dict[str, Any] = {"w": DEFAULT_W, "delta_t": 1, "negative": "past"}
_KIND_DEFAULTS: dict[str, Any] = {"kind": "auto", "layers": None}
"""Which self-guidance ``sg`` / ``sg+ac`` run; at these values they are left out of :attr:`MethodSpec.label`."""
_AC_DEFAULTS: dict[str, Any] = {
    "stats": "raw", "chunk": None, "window": 1, "gripper": None, "keep": None, "confirm": 1, "center": True,
    "probe": None, "append": True, "blend": None, "period": 1,
}
"""What AC of ``ac`` / ``sg+ac`` compares, at the paper's values; at these values they are left out of
:attr:`MethodSpec.params` (so records written before the shipped default keep their keys). The methods' own
defaults of ``tau`` / ``blend`` / ``period`` are the shipped rule's (:data:`sgac_vla.execution.rules.DEFAULT_AC`),
which therefore appear in their params."""
_PREFETCH_DEFAULT: dict[str, Any] = {"prefetch": False}
"""OL's / BID's real-time request schedule; at ``false`` it is left out of :attr:`MethodSpec.params`."""
_WORLD_DEFAULT: dict[str, Any] = {"keys": None, "w_schedule": "constant"}
"""SG's negative: ``keys: null`` shifts the whole observation window back Δt steps; a list of observation keys
(e.g. ``[observation.environment_state]``) takes only those from the past (the world moved, the robot did not).
``w_schedule`` varies ``w`` over the sampler's denoising steps (``constant``, ``early``, ``late``, ``decay``:
:data:`sgac_vla.guidance.WEIGHT_SCHEDULES`)."""
_QUIET_DEFAULTS: dict[str, Any] = {**_AC_DEFAULTS, **_PREFETCH_DEFAULT, **_WORLD_DEFAULT}
"""Parameters added after records existed: at their defaults they stay out of params, labels and episode keys."""
AC_STATS: tuple[str, ...] = ("raw", "checkpoint")
OL_DEFAULT_H = 8
"""OL's ``h`` when the config leaves it ``null`` and the policy has no ``n_action_steps`` (H/2 for H = 16)."""

DEFAULT_METHOD_PARAMS: dict[str, dict[str, Any]] = {
    "ol": {"h": None, **_PREFETCH_DEFAULT},
    "cl": {},
    "ema": _defaults("ema", "lam"),
    "bid": {**_defaults("bid", "h", "num_samples", "num_modes", "beta"), "weak_checkpoint": None, **_PREFETCH_DEFAULT},
    "ac": {**_defaults("ac", "tau", "metric"), **_AC_DEFAULTS, **_defaults("ac", "blend", "period")},
    "sg": {**_GUIDANCE_DEFAULTS, **_KIND_DEFAULTS, **_WORLD_DEFAULT, "executor": "cl"},
    "sg+ac": {
        **_GUIDANCE_DEFAULTS, **_KIND_DEFAULTS, **_WORLD_DEFAULT, **_defaults("ac", "tau", "metric"), **_AC_DEFAULTS,
        **_defaults("ac", "blend", "period"),
    },
    "ag": {"w": DEFAULT_W, "weak_checkpoint": None, "executor": "cl", "w_schedule": "constant"},
    "rtc": {"h": None, "execution_horizon": 10, "max_guidance_weight": 10.0, "schedule": "linear"},
}
"""The paper's settings (H = 16) but for AC: OL executes the checkpoint's n_action_steps (H/2), EMA λ = 0.5, BID
N = 15 / 3 modes, SG Δt = 1; RTC: LeRobot's ``RTCConfig`` defaults (execution horizon 10, guidance weight cap 10,
linear prefix weights). ``ac`` / ``sg+ac`` default to the shipped rule (:data:`sgac_vla.execution.rules.DEFAULT_AC`:
τ = −1, λ = 0.5, a query every 2nd step); the paper's AC (τ = 0.97, every step, append) is
``configs/paper_ac.yaml`` (:data:`PAPER_AC_PARAMS`)."""
PAPER_AC_PARAMS: dict[str, Any] = dict(PAPER_AC)
"""The paper's AC as ``ac`` / ``sg+ac`` parameters (τ = 0.97, ``blend: null``, ``period: 1``)."""
RTC_SCHEDULES: tuple[str, ...] = ("zeros", "ones", "linear", "exp")


@dataclass(frozen=True)
class MethodSpec:
    """A method and its full parameter set (defaults merged with the config; AC's ``stats`` / ``chunk`` only
    when they differ from ``raw`` / ``null``)."""

    name: str
    params: Mapping[str, Any]

    @property
    def label(self) -> str:
        """Canonical identity string: the name and its parameters as sorted JSON (``kind`` / ``layers`` only when
        they differ from ``auto`` / ``null``)."""
        params = {k: v for k, v in self.params.items() if not (k in _KIND_DEFAULTS and v == _KIND_DEFAULTS[k])}
        return f"{self.name}{json.dumps(params, sort_keys=True)}"

    @cached_property
    def typed(self) -> SGACConfig:
        """The arm as its typed configuration (no runtime objects: no weak model, raw AC statistics)."""
        return self.config()

    @property
    def guided(self) -> bool:
        """The arm guides the model (its configuration has guidance)."""
        return self.typed.guidance is not None

    @property
    def uses_weak_model(self) -> bool:
        """The arm's guidance is against a weaker checkpoint (AutoGuidance's ``negative="weak"``)."""
        guidance = self.typed.guidance
        return guidance is not None and guidance.negative == "weak"

    @property
    def samples_weak_model(self) -> bool:
        """The arm's executor draws samples of a weaker checkpoint beside the strong ones (BID's forward
        contrast)."""
        return self.executor_name == "bid"

    @property
    def rtc(self) -> bool:
        """The arm runs OL's chunks by real-time chunking (:class:`~sgac_vla.execution.rules.RTCRule`)."""
        return self.name == "rtc"

    @property
    def executor_name(self) -> str:
        """The executor that runs the method's chunks."""
        if self.name in ("sg", "ag"):
            return str(self.params["executor"])
        if self.name == "rtc":
            return "ol"
        return "ac" if self.name == "sg+ac" else self.name

    def rtc_options(self) -> dict[str, Any]:
        """LeRobot ``RTCConfig`` keyword arguments of an ``rtc`` method (the schedule as its enum's value)."""
        p = self.params
        return {
            "execution_horizon": int(p["execution_horizon"]),
            "max_guidance_weight": float(p["max_guidance_weight"]),
            "prefix_attention_schedule": str(p["schedule"]).upper(),
        }

    def config(self, weak_model: Any = None, action_stats: ActionStats | None = None) -> SGACConfig:
        """The method as one composition (``weak_model``: AutoGuidance's loaded weak policy, for ``ag``;
        ``action_stats``: AC's comparison space under ``stats: checkpoint``, raw actions when ``None``: build
        runs through :func:`method_config`, which refuses a policy without them).

        Raises:
            ValueError: a parameter value the guidance or the executor refuses (naming it).
        """
        p = dict(self.params)
        executor = self.executor_name
        known = executor_defaults(executor)
        # a parameter left out of params at its quiet value is that value, not the executor's default (``blend`` /
        # ``period`` default to the shipped rule's, while their absence from a record means the paper's)
        flat: dict[str, Any] = {
            k: p[k] if k in p else _QUIET_DEFAULTS[k] for k in known if k in p or k in _QUIET_DEFAULTS
        }
        if "stats" in known:
            flat["stats"] = action_stats if p.get("stats") == "checkpoint" else None
        if self.name == "ag":
            flat.update(w=p["w"], negative="weak")
            options = {"weak_model": weak_model} if weak_model is not None else {}
            if p.get("w_schedule", "constant") != "constant":
                options["schedule"] = p["w_schedule"]
            if options:
                flat["options"] = options
        elif self.name in GUIDED_METHODS:
            flat.update(w=p["w"], negative=p["negative"], delta_t=p["delta_t"])
            flat.update(kind=p.get("kind", "auto"), layers=p.get("layers"))
            options: dict[str, Any] = {}
            if p.get("keys") is not None:
                options["keys"] = tuple(p["keys"])
            if p.get("w_schedule", "constant") != "constant":
                options["schedule"] = p["w_schedule"]
            if options:
                flat["options"] = options
        return SGACConfig.from_flat(executor=executor, guided=self.name in GUIDED_METHODS, **flat)


def method_spec(
    name: str, overrides: Mapping[str, Any] | None = None, n_action_steps: int | None = None
) -> MethodSpec:
    """Validate a method name and its parameters; unknown names, keys or bad values raise ``ValueError``.

    ``n_action_steps``: the policy's own (:meth:`~eval_libero.policies.PolicySource.n_action_steps`), which OL's
    ``h: null`` resolves to (:data:`OL_DEFAULT_H` when ``None``).
    """
    if name not in METHOD_NAMES:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHOD_NAMES)}")
    params = dict(DEFAULT_METHOD_PARAMS[name])
    for key, value in (overrides or {}).items():
        if key not in params:
            raise ValueError(f"method {name!r} has no parameter {key!r}; its parameters: {sorted(params)}")
        if isinstance(params[key], float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)  # a float parameter given as an int (`--sweep sg.w=1`, `w: 1`): one method, one key
        params[key] = value
    if name in ("ol", "rtc") and params["h"] is None:
        params["h"] = OL_DEFAULT_H if n_action_steps is None else int(n_action_steps)
    for key, default in _QUIET_DEFAULTS.items():
        if key in params and params[key] == default and type(params[key]) is type(default):
            del params[key]  # at its default the method is today's: records and keys stay as they were
    for key in ("layers", "keys"):
        if isinstance(params.get(key), (list, tuple)):
            params[key] = list(params[key])
    spec = MethodSpec(name=name, params=params)
    _validate(spec)
    return spec


def _validate(spec: MethodSpec) -> None:
    p = dict(spec.params)
    if "w" in p:
        check_weight(p["w"])
    if spec.name in ("sg", "ag") and p["executor"] not in _SG_EXECUTORS:
        raise ValueError(
            f"method {spec.name!r}: executor must be one of {sorted(_SG_EXECUTORS)}, got {p['executor']!r}"
        )
    if p.get("stats", "raw") not in AC_STATS:
        raise ValueError(f"methods.{spec.name}.stats must be one of {', '.join(AC_STATS)}, got {p['stats']!r}")
    if not isinstance(p.get("prefetch", False), bool):
        raise ValueError(f"methods.{spec.name}.prefetch must be true or false, got {p['prefetch']!r}")
    if "w_schedule" in p:
        try:
            check_schedule(p["w_schedule"])
        except ValueError as err:
            raise ValueError(f"methods.{spec.name}.w_schedule: {err}") from None
        if p["w_schedule"] != "constant" and p.get("kind") == "activation":
            raise ValueError(f"methods.{spec.name}.w_schedule {p['w_schedule']!r} varies w over denoising steps; "
                             "activation steering (kind: activation) steers one forward pass and has none")
    keys = p.get("keys")
    if keys is not None:
        try:
            PastObservation(delta_t=int(p.get("delta_t") or 1), keys=tuple(keys) if isinstance(keys, list) else keys)
        except (TypeError, ValueError) as err:
            raise ValueError(f"methods.{spec.name}.keys: {err}") from None
    chunk = p.get("chunk")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"methods.{spec.name}.chunk must be an int >= 1 or null, got {chunk!r}")
    if spec.name == "rtc":
        horizon, weight, schedule = p["execution_horizon"], p["max_guidance_weight"], p["schedule"]
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"methods.rtc.execution_horizon must be an int >= 1, got {horizon!r}")
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0 < weight < float("inf"):
            raise ValueError(f"methods.rtc.max_guidance_weight must be a finite number > 0, got {weight!r}")
        if schedule not in RTC_SCHEDULES:
            raise ValueError(f"methods.rtc.schedule must be one of {', '.join(RTC_SCHEDULES)}, got {schedule!r}")
    weak = p.get("weak_checkpoint")
    if weak is not None and not (Path(str(weak)) / "config.json").is_file():
        raise ValueError(f"methods.{spec.name}.weak_checkpoint {weak!r} is not a LeRobot checkpoint directory")
    try:
        spec.config()  # every guidance and executor parameter's range, before any episode runs
    except ValueError as err:
        raise ValueError(f"methods.{spec.name}: {err}") from err


def weak_checkpoint_for(spec: MethodSpec, shipped: str | None) -> str | None:
    """The weak checkpoint directory ``bid`` / ``ag`` use: the method's ``weak_checkpoint`` parameter, else
    ``shipped`` (the policy's own ``<checkpoint>/weak``), else ``None``. The one rule every runner uses.

    Raises:
        ValueError: ``ag`` (which cannot run without one) and neither is given.
    """
    path = spec.params.get("weak_checkpoint") or shipped
    if path is None and spec.name == "ag":
        raise ValueError("method 'ag' needs methods.ag.weak_checkpoint (a weaker LeRobot checkpoint directory)")
    return None if path is None else str(path)


def check_methods(specs: Sequence[MethodSpec], source: PolicySource) -> None:
    """Refuse guided methods for a policy that has no model to guide, ``ag`` without a weak checkpoint (given or
    shipped with the policy), ``rtc`` for one without real-time chunking and ``stats: checkpoint`` for one
    without action normalisation statistics (before any episode starts)."""
    normalized = [s.name for s in specs if s.params.get("stats") == "checkpoint"]
    if normalized and source.action_stats() is None:
        raise ValueError(
            f"methods.{normalized[0]}.stats: checkpoint needs the action normalisation statistics of a LeRobot "
            f"checkpoint (its postprocessor's); policy {source.describe()['policy']!r} has none"
        )
    probed = [s.name for s in specs if s.params.get("probe") is not None]
    if probed and probed != ["ac"] * len(probed):
        raise ValueError(f"methods.{next(n for n in probed if n != 'ac')}.probe: the probe stops an unguided "
                         "sampler early; the guided sampler (sg+ac) has no early stop yet")
    if probed and not source.has_ddim_sampler:
        raise ValueError(f"methods.ac.probe needs a LeRobot DiffusionPolicy checkpoint (its DDIM sampler stops early); "
                         f"policy {source.describe()['policy']!r} has none")
    guided = [s.name for s in specs if s.name in GUIDED_METHODS]
    if guided and not source.guidable:
        raise ValueError(
            f"methods {guided} need a generative model to guide, but policy {source.describe()['policy']!r} has "
            "none (the scripted expert is a controller); use a LeRobot checkpoint or a plugin with a model"
        )
    for spec in specs:
        try:
            weak_checkpoint_for(spec, source.weak_checkpoint())
        except ValueError as exc:
            policy = source.describe()["policy"]
            raise ValueError(f"{exc}; policy {policy!r} ships none in a 'weak' sub-folder") from None
    if any(s.name == "rtc" for s in specs) and not source.supports_rtc:
        raise ValueError(
            f"method 'rtc' (real-time chunking) needs a LeRobot pi0 / pi05 / smolvla checkpoint; policy "
            f"{source.describe()['policy']!r} has no RTC"
        )


def load_weak_model(path: str) -> Any:
    """The LeRobot policy of the weak checkpoint directory ``path`` (BID's forward contrast, AutoGuidance)."""
    from eval_libero.policies import LeRobotSource

    policy, _, _ = LeRobotSource(path).load()
    return policy


def method_config(spec: MethodSpec, policy: EpisodePolicy, weak_model: Any = None) -> SGACConfig:
    """:meth:`MethodSpec.config` for ``spec`` on ``policy``: under ``stats: checkpoint`` AC compares in the
    policy's :attr:`~eval_libero.policies.EpisodePolicy.action_stats`.

    Raises:
        ValueError: ``stats: checkpoint`` and the policy has no action statistics.
    """
    stats = None
    if spec.params.get("stats") == "checkpoint":
        stats = policy.action_stats
        if stats is None:
            raise ValueError(f"methods.{spec.name}.stats: checkpoint needs the policy's action normalisation "
                             f"statistics; {type(policy).__name__} has none")
    return spec.config(weak_model=weak_model, action_stats=stats)


def arm_driver(
    spec: MethodSpec,
    policy: EpisodePolicy,
    realtime: RealtimeSettings | None = None,
    period_ms: float | None = None,
    first_hold: Callable[[], Tensor] | None = None,
) -> ChunkDriver:
    """The driver that runs ``spec``'s chunks for one environment bound to ``policy``.

    Its rule is the arm's executor's (AC compares in ``policy``'s statistics under ``stats: checkpoint``; OL / BID
    ask early under ``prefetch``; ``rtc`` is :class:`~sgac_vla.execution.rules.RTCRule` on OL's ``h``). Calls take
    ``realtime``'s latency for the arm (a :class:`~eval_libero.run.realtime.RealtimeSettings`, or ``None``: no time),
    and a row with an empty plan runs ``realtime``'s idle action; ``period_ms``: the benchmark's control period
    (``None``: LIBERO's 50 ms); ``first_hold``: the benchmark's hold action before a row's first action.
    """
    config = method_config(spec, policy)
    if spec.rtc:
        rule: Any = RTCRule(h=int(spec.params["h"]))
        realtime = RealtimeSettings() if realtime is None else realtime  # RTC with no delay in the paused world
    else:
        rule = config.executor.rule(**({"prefetch": True} if spec.params.get("prefetch") else {}))
    if realtime is None:
        return ChunkDriver(rule)
    latency = realtime.latency(spec.name) if period_ms is None else realtime.latency(spec.name, period_ms)
    return ChunkDriver(rule, latency=latency, idle=idle_rule(realtime.idle, first_hold))


def build_method(spec: MethodSpec, policy: EpisodePolicy) -> Composition:
    """The composition of ``spec`` over one bound ``policy`` (guidance installed on ``policy.model`` when guided;
    :meth:`~sgac_vla.Composition.remove` undoes it) — to inspect an arm's executor outside the episode loop."""
    if spec.guided and policy.model is None:
        raise ValueError(f"method {spec.name!r} needs a model to guide; this policy has none")
    if spec.rtc:
        raise ValueError("method 'rtc' runs in the episode loop only (its calls take RTC's arguments)")
    weak_path = weak_checkpoint_for(spec, policy.weak_checkpoint)  # raises for ag without one
    weak_model = load_weak_model(weak_path) if spec.uses_weak_model and weak_path is not None else None
    weak = None
    if spec.samples_weak_model and weak_path is not None:
        bid_weak = load_weak_model(weak_path)
        num_samples = int(spec.params["num_samples"])
        weak = lambda obs: policy.sample_with(bid_weak, obs, num_samples)  # noqa: E731
    config = method_config(spec, policy, weak_model=weak_model)
    return config.compose(policy, model=policy.model, weak=weak)
