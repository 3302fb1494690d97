"""Guidance maths shared by every adapter, and the registry of negative branches.

Every guided prediction in sgac-vla is formed by one function, :func:`guide`:

    guided = cond + w · (cond − neg)        ( = (1 + w)·cond − w·neg )

written in the "cond plus a difference" form so that ``w = 0`` or ``neg == cond`` returns ``cond``
bit-for-bit (the expanded form rounds differently). ``cond`` and ``neg`` are ε-predictions (DDPM/DDIM),
velocities (flow matching, π0 family) or block activations (activation steering); any shape, broadcast.

The *negative branch* says what ``neg`` is conditioned on. Adapters take ``negative="past"`` (or an instance)
and resolve it through :func:`resolve_negative`:

=============  =================================================================================
``past``       self-guidance (SG): the same model on the past observation s_{t−Δt} (default)
``noised``     NO: the current observation with Gaussian noise added, s_t + s·N(0, I), s = 0.1
``timestep``   TSG: the current observation at a shifted noise level t̃ = t + s·t^α, s = 2, α = 1
``weak``       AutoGuidance: a second, weaker model of the same type on the current observation
=============  =================================================================================
"""

from __future__ import annotations

import math
import numbers
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "DEFAULT_W",
    "WEIGHT_SCHEDULES",
    "check_schedule",
    "schedule_factor",
    "guide",
    "check_weight",
    "is_weight",
    "real_scalar",
    "NEGATIVE_KINDS",
    "NegativeBranch",
    "NegativeKind",
    "ObservationNegative",
    "TimestepNegative",
    "ModelNegative",
    "PastObservation",
    "NoisedObservation",
    "TimestepShift",
    "WeakModel",
    "NEGATIVES",
    "register_negative",
    "resolve_negative",
    "check_negative",
]

DEFAULT_W: float = 1.0
"""The guidance weight w when none is given (the paper's); the one place it is written."""


def real_scalar(value: Any) -> float | None:
    """``value`` as a Python ``float`` when it is one real number, else ``None``.

    Real numbers: ``int`` / ``float`` and every other ``numbers.Real`` (``fractions.Fraction``, ...), numpy's real
    scalars and 0-d arrays (``np.float32``, ``np.int64``, ``np.array(1.0)``) and 0-d real torch tensors
    (``torch.tensor(0.5)``). Not numbers: booleans (``True``, ``np.bool_``), complex numbers, strings, tensors or
    arrays with a dimension.
    """
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, torch.Tensor):
        if value.ndim != 0 or value.dtype == torch.bool or value.is_complex():
            return None
        return float(value.item())
    if isinstance(value, np.ndarray):
        if value.ndim != 0 or value.dtype.kind not in "iuf":
            return None
        return float(value.item())
    if isinstance(value, (numbers.Real, np.integer, np.floating)):
        return float(value)
    return None


def is_weight(w: Any) -> bool:
    """Whether ``w`` is a valid guidance weight: a real scalar (:func:`real_scalar`), finite and ≥ 0."""
    value = real_scalar(w)
    return value is not None and math.isfinite(value) and value >= 0


def check_weight(w: Any) -> float:
    """Validate a guidance weight: a finite real number ≥ 0 of any real scalar type (``int``, ``float``, numpy
    scalars such as ``np.float32`` / ``np.int64``, 0-d arrays and 0-d torch tensors). Returns it as ``float``.

    Raises:
        ValueError: not a real number (``"w must be a real number ..., got str '1'"``), or not finite and ≥ 0.
    """
    value = real_scalar(w)
    if value is None:
        raise ValueError(
            "guidance weight w must be a real number (int, float, a numpy scalar or a 0-d tensor), "
            f"got {type(w).__name__} {w!r}"
        )
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"guidance weight w must be a finite number >= 0, got {value!r}")
    return value


def guide(cond: Tensor, neg: Tensor, w: float) -> Tensor:
    """Guided prediction ``cond + w·(cond − neg)``; shapes broadcast, dtype/device of ``cond``.

    ``w = 0`` (or ``neg`` equal to ``cond``) returns ``cond`` unchanged, bit for bit.
    """
    if w == 0:
        return cond
    return cond + w * (cond - neg)


# ---------------------------------------------------------------------------------------------- w over the sampler
WEIGHT_SCHEDULES: tuple[str, ...] = ("constant", "early", "late", "decay")
"""How the guidance weight varies over a sampler's denoising steps; at step k of K (progress p = k / K, the share
of the steps already taken) the weight is ``w · schedule_factor(schedule, p)``:

============  ============================  ===============================================================
schedule      factor at progress p          what it guides
============  ============================  ===============================================================
``constant``  1                             every step (the paper's; bit-identical to no schedule)
``early``     1 if p < 0.5 else 0           the first half of the steps, where the chunk's coarse shape forms
``late``      0 if p < 0.5 else 1           the second half, where its details are refined
``decay``     1 − p                         linearly less: w at the first step, w / K at the last
============  ============================  ===============================================================
"""


def check_schedule(schedule: Any) -> str:
    """Validate a weight schedule name (:data:`WEIGHT_SCHEDULES`); raises ``ValueError`` naming it."""
    if not isinstance(schedule, str) or schedule not in WEIGHT_SCHEDULES:
        raise ValueError(f"schedule must be one of {', '.join(WEIGHT_SCHEDULES)}, got {schedule!r}")
    return schedule


def schedule_factor(schedule: str, progress: float) -> float:
    """The factor of ``w`` at ``progress`` p ∈ [0, 1) of a sampler's steps (see :data:`WEIGHT_SCHEDULES`)."""
    if schedule == "constant":
        return 1.0
    if schedule == "early":
        return 1.0 if progress < 0.5 else 0.0
    if schedule == "late":
        return 0.0 if progress < 0.5 else 1.0
    if schedule == "decay":
        return max(0.0, 1.0 - progress)
    raise ValueError(f"schedule must be one of {', '.join(WEIGHT_SCHEDULES)}, got {schedule!r}")


# ---------------------------------------------------------------------------------------------- negatives
NegativeKind = Literal["observation", "timestep", "model"]
"""The type of :attr:`NegativeBranch.kind`: what a negative branch changes (see :data:`NEGATIVE_KINDS`)."""
NEGATIVE_KINDS: tuple[str, ...] = ("observation", "timestep", "model")
"""The kinds of negative branch: another ``observation`` (:class:`ObservationNegative`), a shifted noise level
(``timestep``, :class:`TimestepNegative`) or another ``model`` (:class:`ModelNegative`); adapters dispatch on it."""


@dataclass
class NegativeBranch(ABC):  # noqa: B024 - the kinds below declare the abstract part
    """What the negative prediction ``neg`` is conditioned on.

    A branch owns its behaviour; adapters dispatch on its ``kind`` and call the method that kind defines:

    ===============  ============================================  ==========================================
    ``kind``         subclass and method                            adapters
    ===============  ============================================  ==========================================
    ``observation``  :class:`ObservationNegative` ``.condition``    velocity, ε (activation: ``past`` only)
    ``timestep``     :class:`TimestepNegative` ``.shift``           velocity, ε
    ``model``        :class:`ModelNegative` ``.model``              velocity, ε
    ===============  ============================================  ==========================================

    Register a new one with :func:`register_negative` (a subclass of one of the three kinds).
    """

    name: ClassVar[str] = ""
    kind: ClassVar[str] = ""
    uses_past: ClassVar[bool] = False
    """True when the branch conditions on the recorded past s_{t−Δt} (only then does a call need history)."""

    @property
    def lag(self) -> int:
        """How many calls back the adapter's history must reach (Δt for the past, else 1)."""
        return 1

    def reset(self) -> None:
        """New episode (e.g. restart a private noise stream); by default nothing."""


@dataclass
class ObservationNegative(NegativeBranch):
    """A negative conditioned on another observation: same model, same noise level."""

    kind: ClassVar[str] = "observation"

    @abstractmethod
    def condition(self, current: Mapping[str, Any], past: Mapping[str, Any] | None) -> Mapping[str, Any]:
        """The negative's observation, in the layout (keys, shapes, B rows) of ``current``.

        Args:
            current: the observation the policy is conditioned on now (the adapter's own layout, e.g. a
                DiffusionPolicy observation window ``(B, n_obs_steps, ...)``).
            past: s_{t−Δt} in the same layout when :attr:`uses_past`, else ``None``.
        """


@dataclass
class TimestepNegative(NegativeBranch):
    """A negative evaluated on the current observation at another noise level."""

    kind: ClassVar[str] = "timestep"

    @abstractmethod
    def shift(self, t: Tensor, t_max: float) -> Tensor:
        """The negative's timesteps for ``t`` (same shape and dtype), at most ``t_max`` (the model's units)."""


@dataclass
class ModelNegative(NegativeBranch):
    """A negative from another model of the same type on the current observation (``model``)."""

    kind: ClassVar[str] = "model"
    model: Any = None


@dataclass
class PastObservation(ObservationNegative):
    """SG: the negative is the same model on the observation recorded ``delta_t`` steps earlier.

    ``keys`` takes only those observation entries from the past and the others from the present (e.g.
    ``("observation.environment_state",)``: the world is Δt steps back, the robot's own state is current, so the
    guided difference follows the world's motion rather than the robot's); ``None``: the whole observation.
    """

    name: ClassVar[str] = "past"
    uses_past: ClassVar[bool] = True
    delta_t: int = 1
    keys: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.delta_t, bool) or not isinstance(self.delta_t, int) or self.delta_t < 1:
            raise ValueError(f"delta_t must be an int >= 1, got {self.delta_t!r}")
        if self.keys is not None:
            if isinstance(self.keys, str) or not all(isinstance(k, str) for k in self.keys) or not self.keys:
                raise ValueError(f"keys must be a non-empty list of observation keys, got {self.keys!r}")
            self.keys = tuple(self.keys)

    @property
    def lag(self) -> int:
        return self.delta_t

    def condition(self, current: Mapping[str, Any], past: Mapping[str, Any] | None) -> Mapping[str, Any]:
        if past is None:
            raise ValueError("negative='past' needs the recorded past observation")
        if self.keys is None:
            return past
        missing = sorted(set(self.keys) - set(current))
        if missing:
            raise ValueError(f"negative='past' keys {missing} are not in the observation (it has {sorted(current)})")
        return {k: (past[k] if k in self.keys else v) for k, v in current.items()}


@dataclass
class NoisedObservation(ObservationNegative):
    """NO: the negative is conditioned on s_t + scale·N(0, I) (floating-point entries only).

    Noise comes from a private generator (``seed``), so the caller's global RNG stream is untouched and a
    guided call draws the same random numbers from torch's default generator as an unguided one.
    ``keys`` restricts the noise to some observation entries (default: every floating-point tensor whose
    key does not contain ``"image"`` or ``"language"``).
    """

    name: ClassVar[str] = "noised"
    scale: float = 0.1
    seed: int = 0
    keys: tuple[str, ...] | None = None
    _generators: dict[str, torch.Generator] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not math.isfinite(float(self.scale)) or self.scale < 0:
            raise ValueError(f"noise scale must be a finite number >= 0, got {self.scale!r}")

    def _generator(self, device: torch.device) -> torch.Generator:
        key = str(device)
        if key not in self._generators:
            gen = torch.Generator(device=device)
            gen.manual_seed(self.seed)
            self._generators[key] = gen
        return self._generators[key]

    def reset(self) -> None:
        """Restart the private noise stream (episodes become reproducible)."""
        self._generators.clear()

    def _wants(self, key: str, value: Any) -> bool:
        if not isinstance(value, Tensor) or not value.is_floating_point():
            return False
        if self.keys is not None:
            return key in self.keys
        return "image" not in key and "language" not in key

    def perturb(self, obs: Mapping[str, Any] | Tensor) -> Mapping[str, Any] | Tensor:
        """Return a copy of ``obs`` with noise added to the selected floating-point entries."""
        if isinstance(obs, Tensor):
            gen = self._generator(obs.device)
            noise = torch.randn(obs.shape, generator=gen, device=obs.device, dtype=obs.dtype)
            return obs + self.scale * noise
        out = dict(obs)
        for key, value in obs.items():
            if self._wants(key, value):
                gen = self._generator(value.device)
                noise = torch.randn(value.shape, generator=gen, device=value.device, dtype=value.dtype)
                out[key] = value + self.scale * noise
        return out

    def condition(self, current: Mapping[str, Any], past: Mapping[str, Any] | None) -> Mapping[str, Any]:
        noised = self.perturb(current)
        assert isinstance(noised, Mapping)
        return noised


@dataclass
class TimestepShift(TimestepNegative):
    """TSG: the negative is evaluated at the noisier level t̃ = t + scale·t^alpha, clipped to ``t_max``.

    ``t`` is in the model's own units: flow-matching time in [0, 1] (1 = pure noise, as in LeRobot's π0),
    or a DDPM/DDIM integer timestep in [0, num_train_timesteps − 1] (rounded down after shifting).
    """

    name: ClassVar[str] = "timestep"
    scale: float = 2.0
    alpha: float = 1.0

    def __post_init__(self) -> None:
        if not math.isfinite(float(self.scale)) or self.scale < 0:
            raise ValueError(f"timestep shift scale must be a finite number >= 0, got {self.scale!r}")
        if not math.isfinite(float(self.alpha)) or self.alpha <= 0:
            raise ValueError(f"timestep shift alpha must be a finite number > 0, got {self.alpha!r}")

    def shift(self, t: Tensor, t_max: float) -> Tensor:
        """Shifted timesteps, same shape and dtype as ``t``."""
        if t.is_floating_point():
            return torch.clamp(t + self.scale * t.pow(self.alpha), max=t_max)
        shifted = t.double() + self.scale * t.double().pow(self.alpha)
        return torch.clamp(shifted.floor(), max=t_max).to(t.dtype)


@dataclass
class WeakModel(ModelNegative):
    """AutoGuidance: the negative is a second, weaker model (same type and I/O) on the current observation."""

    name: ClassVar[str] = "weak"

    def __post_init__(self) -> None:
        if self.model is None:
            raise ValueError("negative='weak' needs the weak model: pass weak_model=<a policy of the same type>")


NEGATIVES: dict[str, Callable[..., NegativeBranch]] = {}
"""The registered negative branches: ``negative=`` name → factory taking keyword parameters (``scale``, ``seed``,
``weak_model``, ...) and returning a :class:`NegativeBranch`; built in: ``past``, ``noised``, ``timestep``, ``weak``.
Add one with :func:`register_negative`; :func:`resolve_negative` builds one from a name."""


def register_negative(name: str, factory: Callable[..., NegativeBranch]) -> None:
    """Add a negative branch under ``name``: a factory taking keyword parameters that returns an instance of
    :class:`ObservationNegative`, :class:`TimestepNegative` or :class:`ModelNegative` (its ``kind`` tells the
    adapters what to call)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a negative branch needs a non-empty string name, got {name!r}")
    if name in NEGATIVES:
        raise ValueError(f"negative branch {name!r} is already registered")
    if not callable(factory):
        raise TypeError(f"negative branch {name!r}: the factory must be callable, got {type(factory).__name__}")
    NEGATIVES[name] = factory


for _cls in (PastObservation, NoisedObservation, TimestepShift, WeakModel):
    register_negative(_cls.name, _cls)


def resolve_negative(negative: str | NegativeBranch = "past", **params: Any) -> NegativeBranch:
    """Turn ``negative`` (a registered name or an instance) into a :class:`NegativeBranch`.

    ``params`` are the branch's parameters (``delta_t``, ``scale``, ``seed``, ``alpha``, ``model``);
    ``None`` values are dropped so adapters can forward their optional arguments unconditionally.
    """
    if isinstance(negative, NegativeBranch):
        return check_negative(negative)
    if not isinstance(negative, str) or negative not in NEGATIVES:
        raise ValueError(f"unknown negative branch {negative!r}; registered: {sorted(NEGATIVES)}")
    given = {k: v for k, v in params.items() if v is not None}
    try:
        branch = NEGATIVES[negative](**given)
    except TypeError as err:
        raise ValueError(f"bad parameters {sorted(given)} for negative branch {negative!r}: {err}") from err
    check_negative(branch)
    return branch


def check_negative(branch: Any) -> NegativeBranch:
    """``branch`` itself, if it is a branch of one of the three kinds.

    Raises:
        TypeError: not an instance of :class:`ObservationNegative`, :class:`TimestepNegative` or
            :class:`ModelNegative` (adapters would not know what to call).
    """
    if not isinstance(branch, (ObservationNegative, TimestepNegative, ModelNegative)):
        raise TypeError(
            f"a negative branch must be an ObservationNegative, TimestepNegative or ModelNegative, got "
            f"{type(branch).__name__}"
        )
    return branch
