"""The method registry's base: one frozen, registered configuration class per evaluation method.

A method (``ol``, ``sg+ac``, ...) is a subclass of :class:`Method`, a frozen dataclass whose fields are the method's
parameters, each with **one default** (the library's where the library has the parameter: the rules'
:func:`~sgac_vla.executors.executor_defaults`, :data:`sgac_vla.guidance.DEFAULT_W`); the API, ``--methods``, the
YAML ``methods:`` section and :meth:`Method.build` all start from it. The class owns everything the harness asks of a
method:

* its **guidance and executor** (:meth:`Method.config`: one :class:`sgac_vla.SGACConfig`; :meth:`Method.rule`: the
  rule its :class:`~sgac_vla.execution.ChunkDriver` runs);
* its **requirements** (:meth:`Method.check`: a model to guide, a weak checkpoint, RTC support, action statistics;
  :meth:`Method.check_schedule`: what needs or forbids real time);
* its **identity**: :attr:`Method.label` (the name and the parameters of the record format below, sorted JSON) is
  the method's part of an episode key; :attr:`Method.params` is what a record stores.

Record format (version :data:`RECORD_FORMAT`). A parameter added after records existed declares its **legacy
value** (:func:`param`'s ``legacy``: the value that reproduces what ran before it existed, *not* its default): at
that value it is left out of the record's ``params`` (and of the label), so every record and key written before it
existed stays valid and identical. Reading goes the other way, explicitly: :func:`from_record` fills a record's
missing parameters with their legacy values, never with defaults (e.g. AC's ``blend``: default 0.5, the shipped
rule; legacy ``null``, what a record without it ran). ``kind`` / ``layers`` are the one exception kept in
``params`` and left out of the label only (as records have always had them). A change of the format (a renamed
parameter, a new meaning) raises :data:`RECORD_FORMAT` and adds its step to :func:`from_record`;
``tests/test_methods.py`` decodes every committed record and checks that it encodes back to its own bytes.

Adding a method is one new module in :mod:`eval_libero.methods` defining a subclass decorated with
:func:`method` (the package imports each of its modules): docs/eval_libero.md, "Adding a method".
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar, dataclass_transform

from sgac_vla import SGACConfig
from sgac_vla.executors import executor_defaults

if TYPE_CHECKING:
    from eval_libero.policies import PolicySource
    from sgac_vla.execution.rules import Rule
    from sgac_vla.executors import ActionStats

RECORD_FORMAT = 1
"""The version of the record format (:attr:`Method.params`, :attr:`Method.label`, :func:`from_record`)."""

_NO_LEGACY = object()

METHODS: dict[str, type[Method]] = {}
"""Registered methods by name, in the order ``--methods`` lists them (:attr:`Method.order`, then registration)."""


def register[M: type[Method]](cls: M) -> M:
    """Class decorator: add a :class:`Method` subclass to :data:`METHODS` under its ``name``.

    Raises:
        ValueError: the name is taken by another class.
    """
    name = cls.name
    if name in METHODS and METHODS[name] is not cls:
        raise ValueError(f"method {name!r} is registered twice ({METHODS[name].__qualname__}, {cls.__qualname__})")
    METHODS[name] = cls
    ordered = sorted(METHODS.items(), key=lambda item: item[1].order)  # stable: registration order among equals
    METHODS.clear()
    METHODS.update(ordered)
    return cls


@dataclass_transform(frozen_default=True, field_specifiers=(field,))
def method[M: type[Method]](name: str, *, executor: str | None, order: float = 1000.0) -> Callable[[M], M]:
    """Class decorator: the class as a frozen dataclass method named ``name`` (its ``EXECUTOR`` ``executor``, its
    place ``order`` in listings), registered (:func:`register`). The one line a method's module writes above it."""

    def wrap(cls: M) -> M:
        cls.name, cls.EXECUTOR, cls.order = name, executor, order
        return register(dataclass(frozen=True)(cls))

    return wrap


def method_names() -> tuple[str, ...]:
    """Every registered method name (what ``--methods`` takes)."""
    return tuple(METHODS)


def param(default: Any, *, legacy: Any = _NO_LEGACY, label_only: bool = False) -> Any:
    """A method parameter with its one ``default`` and, when it was added after records existed, its ``legacy``
    value (what ran before it existed; at that value it stays out of records and keys). ``label_only``: the
    parameter is always stored in ``params`` and left out of the label at its legacy value (``kind`` / ``layers``)."""
    metadata: dict[str, Any] = {}
    if legacy is not _NO_LEGACY:
        metadata = {"legacy": legacy, "label_only": label_only}
    if isinstance(default, (list, dict)):
        raise TypeError("a parameter default must be immutable (a tuple, not a list)")
    return field(default=default, metadata=metadata)


def _same(value: Any, legacy: Any) -> bool:
    return value == legacy and type(value) is type(legacy)


def _json(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


@dataclass(frozen=True)
class Method:
    """One evaluation method with its parameters (a frozen dataclass: the fields of a subclass).

    Subclasses set ``name`` (the registry key, ``--methods`` value and records' ``method``), ``EXECUTOR`` (the
    name in :data:`sgac_vla.executors.EXECUTORS` of the executor that runs its chunks; ``None`` for a method whose
    rule is its own, :meth:`rule` overridden) and, where they apply,
    ``guided`` (the configuration guides the model), ``rtc`` (LeRobot's real-time chunking runs its chunks).
    Construction validates every parameter (``ValueError`` naming ``methods.<name>.<key>`` and the value).
    """

    name: ClassVar[str]
    EXECUTOR: ClassVar[str | None]
    guided: ClassVar[bool] = False
    rtc: ClassVar[bool] = False
    uses_weak_model: ClassVar[bool] = False
    """The guidance is against a weaker checkpoint (AutoGuidance's ``negative="weak"``)."""
    samples_weak_model: ClassVar[bool] = False
    """The executor draws samples of a weaker checkpoint beside the strong ones (BID's forward contrast)."""
    order: ClassVar[float] = 1000.0
    """Where ``--methods`` and error messages list the method (the built-in ones 1–9, a new one after them)."""

    def __post_init__(self) -> None:
        self.validate()
        try:  # every guidance and executor parameter's range, before any episode runs
            self.rule() if self.EXECUTOR is None else self.config()
        except ValueError as err:
            raise ValueError(f"methods.{self.name}: {err}") from err

    # ------------------------------------------------------------------------------------------ parameters
    @classmethod
    def parameters(cls) -> dict[str, Any]:
        """Every parameter and its default (JSON values: tuples as lists)."""
        return {f.name: _json(f.default) for f in dataclasses.fields(cls)}

    @classmethod
    def build(cls, overrides: Mapping[str, Any] | None = None, n_action_steps: int | None = None) -> Method:
        """The method with its defaults updated by ``overrides`` (e.g. a YAML ``methods.<name>`` section).

        ``n_action_steps``: the policy's own (:meth:`~eval_libero.policies.PolicySource.n_action_steps`), for a
        parameter whose ``null`` means "the policy's" (OL's ``h``).

        Raises:
            ValueError: an unknown parameter (listing the method's) or a value the method refuses.
        """
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        values = dict(defaults)
        for key, value in (overrides or {}).items():
            if key not in defaults:
                raise ValueError(f"method {cls.name!r} has no parameter {key!r}; its parameters: {sorted(defaults)}")
            if isinstance(defaults[key], float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)  # a float parameter given as an int (`--sweep sg.w=1`, `w: 1`): one key
            values[key] = tuple(value) if isinstance(value, list) else value
        method = cls(**cls.resolve(values, n_action_steps))
        method.check_files()
        return method

    @classmethod
    def resolve(cls, values: dict[str, Any], n_action_steps: int | None) -> dict[str, Any]:
        """Hook: turn "the policy's" values (``null``) into the policy's own before construction."""
        return values

    def values(self) -> dict[str, Any]:
        """Every parameter and its value (JSON values)."""
        return {f.name: _json(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @property
    def params(self) -> dict[str, Any]:
        """The parameters a record stores (the record format: those at their legacy value left out)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if "legacy" in f.metadata and not f.metadata["label_only"] and _same(value, f.metadata["legacy"]):
                continue
            out[f.name] = _json(value)
        return out

    @property
    def label(self) -> str:
        """The method's identity in episode keys: its name and :attr:`params` as sorted JSON (``label_only``
        parameters left out at their legacy value)."""
        legacy = {f.name: f.metadata["legacy"] for f in dataclasses.fields(self) if f.metadata.get("label_only")}
        params = {k: v for k, v in self.params.items() if not (k in legacy and v == _json(legacy[k]))}
        return f"{self.name}{json.dumps(params, sort_keys=True)}"

    # -------------------------------------------------------------------------------------- what it runs
    @property
    def executor_name(self) -> str:
        """The executor that runs the method's chunks (its rule's name for a method with its own rule)."""
        return self.rule().name if self.EXECUTOR is None else self.EXECUTOR

    @property
    def needs_action_stats(self) -> bool:
        """The rule compares actions in the checkpoint's normalised space (AC's ``stats: checkpoint``)."""
        return False

    @property
    def weak_checkpoint_param(self) -> str | None:
        """The ``weak_checkpoint`` parameter, for methods that have one."""
        return None

    def guidance_flat(self, weak_model: Any = None) -> dict[str, Any]:
        """The guidance keys of :meth:`sgac_vla.SGACConfig.from_flat` (``{}`` for an unguided method)."""
        return {}

    def executor_flat(self, action_stats: ActionStats | None) -> dict[str, Any]:
        """The executor's parameters this method sets (``action_stats``: AC's comparison space, when used)."""
        known = executor_defaults(self.executor_name)
        return {k: v for k, v in self.values().items() if k in known}

    def config(self, weak_model: Any = None, action_stats: ActionStats | None = None) -> SGACConfig:
        """The method as one composition (``weak_model``: AutoGuidance's loaded weak policy; ``action_stats``:
        AC's comparison space under ``stats: checkpoint``, raw actions when ``None``).

        Raises:
            ValueError: a parameter value the guidance or the executor refuses (naming it), or a method with its
                own rule (``EXECUTOR = None``: it runs in the episode loop, not as a library executor).
        """
        if self.EXECUTOR is None:
            raise ValueError(f"method {self.name!r} runs its own rule; it has no library executor to compose")
        flat = {**self.executor_flat(action_stats), **self.guidance_flat(weak_model)}
        return SGACConfig.from_flat(executor=self.executor_name, guided=self.guided, **flat)

    @cached_property
    def typed(self) -> SGACConfig:
        """The method as its typed configuration (no runtime objects: no weak model, raw AC statistics)."""
        return self.config()

    def rule(self, action_stats: ActionStats | None = None) -> Rule:
        """The rule its driver runs (``action_stats`` as in :meth:`config`)."""
        return self.config(action_stats=action_stats).executor.rule()

    # -------------------------------------------------------------------------------------- requirements
    def validate(self) -> None:
        """Hook: check the parameters the composition does not (``ValueError`` naming ``methods.<name>.<key>``)."""

    def check_files(self) -> None:
        """Hook: check the files a parameter names (run by :meth:`build`, not by :func:`from_record`: a record
        may name a checkpoint of another machine)."""

    def check(self, source: PolicySource) -> None:
        """Hook: refuse a policy this method cannot run on, before any episode (``ValueError`` naming the method
        and the policy). Whether a guided method has a model to guide is checked for all methods at once
        (:func:`eval_libero.run.arms.check_methods`)."""

    def check_schedule(self, realtime: bool, where: str) -> None:
        """Refuse parameters that need (or forbid) a real-time run (``where``: the config file, for the error)."""

    def weak_path(self, shipped: str | None) -> str | None:
        """The weak checkpoint directory of a method that uses one: its ``weak_checkpoint`` parameter, else
        ``shipped`` (the policy's own ``<checkpoint>/weak``), else ``None``."""
        path = self.weak_checkpoint_param or shipped
        return None if path is None else str(path)

    def rtc_options(self) -> dict[str, Any]:
        """LeRobot ``RTCConfig`` keyword arguments (methods run by real-time chunking only)."""
        return {}


def method_spec(name: str, overrides: Mapping[str, Any] | None = None, n_action_steps: int | None = None) -> Method:
    """The registered method ``name`` built from its defaults and ``overrides`` (:meth:`Method.build`).

    Raises:
        ValueError: an unknown name (listing the registered ones), parameter or value.
    """
    cls = METHODS.get(name)
    if cls is None:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return cls.build(overrides, n_action_steps)


def from_record(name: str, params: Mapping[str, Any], version: int = RECORD_FORMAT) -> Method:
    """The method a record ran: ``params`` as the record stores them, a missing parameter at its legacy value
    (never its default). ``version``: the record format the record was written in.

    Raises:
        ValueError: an unknown method, a format this reader does not know, a parameter the method lacks, or a
            missing parameter without a legacy value (a record the format cannot have produced).
    """
    if version != RECORD_FORMAT:
        raise ValueError(f"record format {version!r} is not one this harness reads (it reads {RECORD_FORMAT})")
    cls = METHODS.get(name)
    if cls is None:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in params:
            value = params[f.name]
            values[f.name] = tuple(value) if isinstance(value, list) else value
        elif "legacy" in f.metadata:
            values[f.name] = f.metadata["legacy"]
        else:
            raise ValueError(f"a record of method {name!r} lacks parameter {f.name!r} (it has no legacy value)")
    unknown = sorted(set(params) - set(values))
    if unknown:
        raise ValueError(f"a record of method {name!r} has parameters it lacks: {unknown}")
    return cls(**values)


def check_names(names: Sequence[str], flag: str) -> None:
    """Refuse a name that is not a registered method, naming ``flag``."""
    for name in names:
        if name not in METHODS:
            raise ValueError(f"{flag}: unknown method {name!r}; choose from {', '.join(METHODS)}")
