"""One composition of self-guidance and a chunk executor, shared by the harness, deployment and the server.

A configuration has two typed parts, validated when built (bad input fails before any model runs)::

    config = SGACConfig(
        guidance=GuidanceConfig(w=1.0, negative="past", delta_t=1),   # None: unguided
        executor=ExecutorConfig("ac"),   # AC's shipped rule; ExecutorConfig("ac", dict(PAPER_AC)): the paper's
    )
    run = config.compose(source, model=policy)   # guidance installed on ``policy``, executor on ``source``
    run.reset()                                  # new episode: no plan, no past
    action = run.step(obs)                       # (B, D): source.observe(obs), then the executor's step
    run.remove()                                 # the model is exactly as before

``source`` is a :class:`ChunkSource`: it sees every control step's observation (``observe``) and returns
chunks when the executor asks. :class:`~sgac_vla.diffusion.sgac_policy.SGACPolicy` (deployment, the server)
and the harness's LeRobot policies use the same LeRobot source, so the past a guided chunk sees is the
observation Δt control steps back in all three.

:meth:`SGACConfig.from_flat` reads the flat keys of the harness's ``methods:`` parameters and of the
``--sgac.*`` flags (``w``, ``kind``, ``negative``, ``delta_t``, ``mode``, ``layers``, then the executor's own
parameters: ``tau``, ``metric``, ``h``, ``lam``...) so every front end shares one validation.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from torch import Tensor

from sgac_vla.adapters import ADAPTERS, apply_self_guidance
from sgac_vla.execution.driver import ChunkDriver, IdleRule
from sgac_vla.execution.latency import Latency
from sgac_vla.execution.rules import Rule
from sgac_vla.executors import (
    EXECUTORS,
    ChunkExecutor,
    executor_defaults,
    make_executor,
    make_rule,
    nullable_parameters,
)
from sgac_vla.guidance import DEFAULT_W, NEGATIVES, NegativeBranch, check_weight, is_weight
from sgac_vla.handle import GuidanceHandle

__all__ = [
    "SettingError",
    "GUIDANCE_KEYS",
    "GUIDANCE_MODES",
    "ChunkSource",
    "Composition",
    "ExecutorConfig",
    "GuidanceConfig",
    "SGACConfig",
]

GUIDANCE_MODES: tuple[str, ...] = ("batched", "cached")
"""The values of :attr:`GuidanceConfig.mode`: ``batched`` (current and past in one 2B pass) or ``cached`` (the past
call's prefix KV cache or block outputs reused, one B pass); ``None`` leaves the adapter's default."""
GUIDANCE_KEYS: tuple[str, ...] = ("w", "kind", "negative", "delta_t", "mode", "layers")
"""The flat keys :meth:`SGACConfig.from_flat` gives to :class:`GuidanceConfig`; the rest go to the executor."""


def _kinds() -> tuple[str, ...]:
    return ("auto", *ADAPTERS)


_SETTING = re.compile(r"<(\w+)>")


class SettingError(ValueError):
    """A bad setting. The message names settings as ``<field>``; :meth:`render` spells them the way a front
    end's user wrote them (``--sgac.w``, ``methods.sg.w``), ``str()`` as the bare field names.

    Attributes:
        template: the message with ``<field>`` placeholders.
    """

    def __init__(self, template: str) -> None:
        self.template = template
        super().__init__(self.render({}))

    def render(self, names: Mapping[str, str]) -> str:
        """The message with each ``<field>`` replaced by ``names.get(field, field)``."""
        return _SETTING.sub(lambda m: names.get(m.group(1), m.group(1)), self.template)


@dataclass(frozen=True)
class GuidanceConfig:
    """How the model is self-guided (see :func:`sgac_vla.apply_self_guidance`).

    Attributes:
        w: guidance weight, finite and ≥ 0 (0: exactly the unguided model).
        kind: the adapter: ``"auto"`` (by model type), ``"velocity"`` (π0 family), ``"epsilon"``
            (DiffusionPolicy), ``"activation"`` (activation steering) or another registered adapter.
        negative: the negative branch: a registered name (``"past"`` = SG, ``"noised"``, ``"timestep"``,
            ``"weak"``) or a :class:`~sgac_vla.guidance.NegativeBranch`.
        delta_t: SG lag Δt in control steps (``negative="past"`` only; ``None``: 1).
        mode: ``"batched"`` or ``"cached"``; ``None``: the adapter's default (velocity and ε batched,
            activation cached).
        layers: blocks to steer (``kind="activation"`` only), e.g. ``(-1,)``.
        options: other adapter options (``scale``, ``seed``, ``alpha``, ``keys``, ``weak_model``, ``positions``,
            ``blocks``, ``tap``).

    Raises:
        ValueError: a bad value, naming the field.
    """

    w: float = DEFAULT_W
    kind: str = "auto"
    negative: str | NegativeBranch = "past"
    delta_t: int | None = None
    mode: str | None = None
    layers: tuple[int, ...] | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        w = self.w
        if not is_weight(w):
            raise SettingError(f"<w> (guidance weight) must be a finite number >= 0, got {w!r}")
        object.__setattr__(self, "w", check_weight(w))
        if self.kind not in _kinds():
            raise SettingError(f"<kind> must be one of {_kinds()}, got {self.kind!r}")
        if isinstance(self.negative, str) and self.negative not in NEGATIVES:
            raise SettingError(f"<negative> must be one of {sorted(NEGATIVES)}, got {self.negative!r}")
        if not isinstance(self.negative, (str, NegativeBranch)):
            raise SettingError(f"<negative> must be a registered name or a NegativeBranch, got {self.negative!r}")
        delta_t = self.delta_t
        if delta_t is not None and (isinstance(delta_t, bool) or not isinstance(delta_t, int) or delta_t < 1):
            raise SettingError(f"<delta_t> must be an integer ≥ 1, got {delta_t!r}")
        if delta_t is not None and delta_t != 1 and self.negative != "past":
            raise SettingError(f"<delta_t>={delta_t} applies to <negative>=past only, got {self.negative!r}")
        if self.mode not in (None, *GUIDANCE_MODES):
            raise SettingError(f"<mode> must be 'batched' or 'cached', got {self.mode!r}")
        if self.layers is not None:
            if isinstance(self.layers, (str, bytes)) or not all(
                isinstance(i, int) and not isinstance(i, bool) for i in self.layers
            ):
                raise SettingError(f"<layers> must be a list of block indices, got {self.layers!r}")
            object.__setattr__(self, "layers", tuple(self.layers))
        if self.kind == "activation" and not self.layers:
            raise SettingError("<kind>=activation needs <layers> (e.g. [-1])")
        if self.kind != "activation" and self.layers:
            raise SettingError(f"<layers>={list(self.layers)} applies to <kind>=activation only")
        object.__setattr__(self, "options", dict(self.options))

    def adapter_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`~sgac_vla.apply_self_guidance` (besides the model)."""
        kwargs: dict[str, Any] = {"w": self.w, **self.options}
        if self.kind != "auto":
            kwargs["method"] = self.kind
        if self.layers:
            kwargs["layers"] = list(self.layers)
        if self.mode is not None:
            kwargs["mode"] = self.mode
        if self.negative != "past":
            kwargs["negative"] = self.negative
        if self.delta_t is not None and self.negative == "past":
            kwargs["delta_t"] = self.delta_t
        return kwargs

    def apply(self, model: Any) -> GuidanceHandle:
        """Guide ``model`` in place; the returned handle undoes it."""
        return apply_self_guidance(model, **self.adapter_kwargs())


@dataclass(frozen=True)
class ExecutorConfig:
    """Which executor runs the chunks, and its parameters.

    Attributes:
        name: ``"ol"``, ``"cl"``, ``"ema"``, ``"ac"`` or ``"bid"`` (:data:`sgac_vla.executors.EXECUTORS`).
        params: its parameters; the rest keep the class's defaults (:func:`~sgac_vla.executors.executor_defaults`).

    Raises:
        ValueError: unknown name, a parameter the executor does not take, a missing required one (``ol``'s
            ``h``) or a bad value (checked by building the executor once on a stand-in policy).
    """

    name: str = "ac"
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.name not in EXECUTORS:
            raise SettingError(f"<executor> must be one of {sorted(EXECUTORS)}, got {self.name!r}")
        object.__setattr__(self, "params", dict(self.params))
        known = executor_defaults(self.name)
        unknown = sorted(set(self.params) - set(known))
        if unknown:
            raise SettingError(f"<executor>={self.name} takes {sorted(known)}, not {unknown}")
        for key, default in known.items():
            if default is inspect.Parameter.empty and key not in self.params:
                raise SettingError(f"<executor>={self.name} needs <{key}>")
        self.rule()  # every range check of the executor, before any episode runs

    def resolved(self) -> dict[str, Any]:
        """All parameters: the rule's defaults overridden by :attr:`params`."""
        defaults = {k: v for k, v in executor_defaults(self.name).items() if v is not inspect.Parameter.empty}
        return {**defaults, **self.params}

    def check_horizon(self, horizon: int) -> None:
        """Raise ``ValueError`` when the parameters do not fit chunks of length H = ``horizon`` (e.g. OL's
        ``h > H``), before any chunk exists."""
        self.rule().check_horizon(horizon)

    def rule(self, **schedule: Any) -> Rule:
        """The execution rule (:mod:`sgac_vla.execution.rules`); ``schedule``: ``prefetch=`` for OL / BID."""
        return make_rule(self.name, **self.params, **schedule)

    def driver(
        self, latency: Latency | None = None, idle: IdleRule | None = None, horizon: int | None = None, **schedule: Any
    ) -> ChunkDriver:
        """A :class:`~sgac_vla.execution.driver.ChunkDriver` of the rule (``latency``: how long calls take)."""
        return ChunkDriver(self.rule(**schedule), latency=latency, idle=idle, horizon=horizon)

    def build(self, chunk_policy: Any, **runtime: Any) -> ChunkExecutor:
        """The executor on ``chunk_policy``; ``runtime``: ``horizon=``, BID's ``weak=`` sampling policy,
        ``latency=``, ``idle=``."""
        return make_executor(self.name, chunk_policy, **self.params, **runtime)


@runtime_checkable
class ChunkSource(Protocol):
    """What a composition queries: chunks for the observation of the current control step.

    ``observe(obs)`` is called once per control step before any query (history-conditioned policies and
    self-guidance see every frame, also when the executor does not query); ``reset()`` starts an episode;
    ``__call__(obs)`` returns ``(B, H, D)`` and ``sample(obs, n)`` ``(B, n, H, D)`` (BID). A source that feeds
    a guidance handle (records observations for it, marks its queries) may also have ``attach(handle)``: the
    composition calls it with the live handle when it installs the guidance and with ``None`` when it removes it.
    """

    def observe(self, obs: Any) -> None: ...

    def reset(self) -> None: ...

    def __call__(self, obs: Any) -> Tensor: ...

    def sample(self, obs: Any, n: int) -> Tensor: ...


@dataclass(frozen=True)
class SGACConfig:
    """Self-guidance (or none) plus an executor: everything a front end needs to run a policy with SG + AC.

    Attributes:
        guidance: how the model is guided, ``None`` for an unguided run.
        executor: which executor runs the chunks (AC, the shipped rule, by default).
    """

    guidance: GuidanceConfig | None = field(default_factory=GuidanceConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)

    @classmethod
    def from_flat(cls, *, executor: str, guided: bool = True, **flat: Any) -> SGACConfig:
        """From flat keys: :data:`GUIDANCE_KEYS` (plus ``options``) build the guidance when ``guided``; every
        other key is an executor parameter. A ``None`` value is dropped ("keep the default") unless the executor's
        parameter takes ``None`` as a value (:func:`~sgac_vla.executors.nullable_parameters`, e.g. AC's
        ``blend=None``: no blend, where the shipped default blends).

        Raises:
            ValueError: a guidance key for an unguided run, or any value :class:`GuidanceConfig` /
                :class:`ExecutorConfig` refuses.
        """
        nullable = nullable_parameters(executor) if executor in EXECUTORS else frozenset()
        nullable -= {*GUIDANCE_KEYS, "options"}
        given = {k: v for k, v in flat.items() if v is not None or k in nullable}
        guidance_part = {k: given.pop(k) for k in (*GUIDANCE_KEYS, "options") if k in given}
        if guidance_part and not guided:
            raise ValueError(f"an unguided run takes no guidance settings, got {sorted(guidance_part)}")
        guidance = GuidanceConfig(**guidance_part) if guided else None
        return cls(guidance=guidance, executor=ExecutorConfig(executor, given))

    def compose(
        self,
        source: ChunkSource,
        *,
        model: Any = None,
        weak: Any = None,
        latency: Latency | None = None,
        idle: IdleRule | None = None,
    ) -> Composition:
        """Install the guidance on ``model`` (when guided), hand its handle to ``source`` and build the executor
        on ``source``.

        Args:
            source: the chunk source (its ``sample`` is used for BID; its ``attach(handle)``, when it has one, gets
                the live guidance handle).
            model: what :class:`GuidanceConfig` guides (required when guided).
            weak: BID's weak sampling policy, ``obs -> (B, M, H, D)``.
            latency: how long each policy call takes (default: no time).
            idle: the action of a row whose plan ran out while its call is in flight (see
                :data:`~sgac_vla.execution.driver.IdleRule`).

        Raises:
            ValueError: guided without a ``model``.
        """
        if self.guidance is not None and model is None:
            raise ValueError("a guided configuration needs the model to guide (model=None)")
        runtime: dict[str, Any] = {"latency": latency, "idle": idle}
        rule = self.executor.rule()
        if rule.sampled:  # BID's candidates, AC's confirming samples: n per row from one call
            num_samples = int(rule.num_samples)  # type: ignore[attr-defined]
            if weak is not None:
                runtime["weak"] = weak
            executor = self.executor.build(lambda obs: source.sample(obs, num_samples), **runtime)
        else:
            executor = self.executor.build(source, **runtime)
        handle = None if self.guidance is None else self.guidance.apply(model)
        _attach(source, handle)
        return Composition(config=self, source=source, executor=executor, guidance=handle)

    def describe(self) -> dict[str, Any]:
        """The settings, JSON-friendly (for logs and reports)."""
        guidance = None
        if self.guidance is not None:
            g = self.guidance
            negative = g.negative if isinstance(g.negative, str) else g.negative.name
            guidance = {"w": g.w, "kind": g.kind, "negative": negative, "delta_t": g.delta_t, "mode": g.mode}
            if g.layers:
                guidance["layers"] = list(g.layers)
        params = {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in self.executor.params.items()}
        return {"guidance": guidance, "executor": {"name": self.executor.name, **params}}


@dataclass
class Composition:
    """A composed run: the guidance handle (or ``None``) and the executor over one chunk source.

    Attributes:
        config: what was composed.
        source: the chunk source.
        executor: the executor (its ``trace`` and ``num_queries`` describe the episode).
        guidance: the live guidance handle, ``None`` when unguided or after :meth:`remove`.
    """

    config: SGACConfig
    source: ChunkSource
    executor: ChunkExecutor
    guidance: GuidanceHandle | None

    @property
    def driver(self) -> ChunkDriver:
        """The executor's driver (per-row plans, in-flight calls, the trace)."""
        return self.executor.driver

    def step(self, obs: Any) -> Tensor:
        """One control step: the source sees ``obs``; then the rows that want a chunk get one from the source
        (:func:`~sgac_vla.execution.driver.drive_step`) and every row acts; returns the action ``(B, D)``."""
        self.source.observe(obs)
        return self.executor.step(obs)

    def reset(self) -> None:
        """New episode: no plan, no past, a fresh source."""
        self.executor.reset()
        if self.guidance is not None:
            self.guidance.reset()
        self.source.reset()

    def remove(self) -> None:
        """Undo the guidance (the model is exactly as before) and detach it from the source; idempotent."""
        if self.guidance is not None:
            self.guidance.remove()
            self.guidance = None
            _attach(self.source, None)


def _attach(source: Any, handle: GuidanceHandle | None) -> None:
    """Hand the live guidance handle (or ``None``) to a source that records observations for it."""
    attach = getattr(source, "attach", None)
    if callable(attach):
        attach(handle)
