"""Execution rules: when a row wants a chunk, and how a delivered chunk merges into the row's plan.

A *rule* never calls a policy. It sees one row's state (:class:`RowState`: the plan ``Q`` — ``Q[0]`` is the action
planned for the current control step — and a few counters) and answers two questions for the
:class:`~sgac_vla.execution.driver.ChunkDriver`, which holds the rows and calls the rules:

* :meth:`Rule.wants`: does the row want a new chunk now, given the delay ``k̂`` the next call is expected to have?
* :meth:`Rule.merge`: a chunk arrived for the row, already *aligned* to the current step (its stale actions
  dropped: ``C'[0]`` is planned for the current step); what is the row's new plan?

==========  ====================================================================================================
rule        wants / merge (``C'`` the aligned chunk, ``Q`` the row's plan)
==========  ====================================================================================================
``ol``      wants when the plan holds ≤ 0 actions (``prefetch``: ≤ k̂; ``h = 1``: every step); Q ← C'[:h]
``cl``      ``ol`` with ``h = 1``: every step (under latency the next call starts as the previous one arrives)
``ema``     every step; Q ← C' with its first min(|Q|, |C'|) actions λ·Q + (1 − λ)·C' (C' alone when Q is empty)
``ac``      every ``period`` steps (shipped: 2; the paper's: 1); keep when sim(Q, C') passes τ (shipped:
            τ = −1, always): Q ← λ·Q + (1 − λ)·C' on the overlap, C' beyond it (shipped λ = 0.5; the paper's:
            Q ⧺ C'[|Q|:]), else (or Q empty) Q ← C'
``bid``     like ``ol``; the N candidates C'ₙ are scored against the previous selection (advanced with time)
            by backward coherence and forward contrast, Q ← selection[:h]
``rtc``     after ``h`` actions of the current chunk; Q ← C' (the policy inpainted C'[:k] onto what ran meanwhile)
==========  ====================================================================================================

With latency 0 (every chunk merged at the step it was asked for) the rules are the paper's executors: OL executes
``h`` actions per chunk, EMA blends the H − 1 overlapping actions, AC (:meth:`AdaptiveChunkingRule.paper`) compares
the queue head with the new head and appends ``new[H−1]`` when it keeps. Rules are frozen dataclasses: their
fields (AC's: its parts' fields) are the executor's parameters (:meth:`Rule.option_defaults`), and each default is
written once, here.

AC's parts. :class:`AdaptiveChunkingRule` is three frozen parts, each with its own checks, plus a trim (``chunk``):

=====================  ==============================================================================================
part                   question, options (at the paper's value)
=====================  ==============================================================================================
:class:`Comparison`    how similar is the new chunk to the plan, and is that an agreement? sim(Q, C') = the mean
                       over the first ``window`` (1) steps of the action similarity (``metric``: ``cos``; ``l1`` /
                       ``l2`` distances) in ``stats``' space (raw; ``center``: True), the ``gripper`` dimension
                       (None) left out; agree when sim ≥ ``tau`` (0.97; a distance: ≤ τ)
:class:`KeepPolicy`    what the plan becomes when it agrees: ``append`` (True): Q ⧺ C'[|Q|:]; ``keep`` m (None):
                       Q[:m] ⧺ C'[m:]; ``blend`` λ (None): λ·Q + (1 − λ)·C' on the overlap; ``append=False``: Q as
                       it is. A disagreement replaces it: Q ← C'
:class:`Schedule`      when to ask and when a disagreement counts: every ``period`` (1) steps or when the plan ran
                       out; ``confirm`` n (1) samples per query, a disagreement only when none agrees; ``probe`` k
                       (None): the sampler stops after k denoising steps when its x̂₀ agrees
=====================  ==============================================================================================

Invariants of the composition: an agreeing chunk never replaces the plan and a disagreeing one always does; with
several samples the one nearest the plan is merged; the gripper command the comparison leaves out comes from that
chunk over the whole overlap; a merge's ``kept`` count dates the old plan's surviving actions. Two named
compositions: :data:`PAPER_AC_RULE` (every part at its default) and :data:`DEFAULT_AC_RULE`, the shipped rule and
``AdaptiveChunkingRule()``'s default (τ = −1, ``blend`` 0.5, ``period`` 2). :data:`PAPER_AC` / :data:`DEFAULT_AC` are
the options in which the two differ, as mappings for configs. The flat options (``AdaptiveChunkingRule(tau=...,
blend=...)``) set fields of the parts by name, over the shipped rule's parts.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor

__all__ = [
    "DEFAULT_AC",
    "DEFAULT_AC_RULE",
    "DEFAULT_TAU",
    "METRICS",
    "PAPER_AC",
    "PAPER_AC_RULE",
    "PAPER_TAU",
    "RULES",
    "ACRule",
    "ActionStats",
    "AdaptiveChunkingRule",
    "BidirectionalRule",
    "ClosedLoopRule",
    "Comparison",
    "KeepPolicy",
    "Merge",
    "Metric",
    "OpenLoopRule",
    "Probe",
    "RTCRule",
    "RowState",
    "Rule",
    "Schedule",
    "TemporalEnsembleRule",
]

PAPER_TAU: float = 0.97
"""AC's cosine threshold in the paper's closed-loop setting (0.99 in its open-loop setting)."""

Metric = Literal["cos", "l1", "l2"]
"""AC's comparison of two actions: cosine similarity (higher is closer), or L1 / L2 distance (lower is closer)."""
METRICS: tuple[str, ...] = ("cos", "l1", "l2")
"""The values :data:`Metric` takes."""


@dataclass
class RowState:
    """One row's execution state (owned by the driver; rules read and write it in :meth:`Rule.merge`).

    Attributes:
        plan: ``(T, D)`` actions planned from the current step on (``plan[0]`` runs now); ``None``: none yet.
        selection: BID's last selection, advanced with time (its prior for the next one), ``(T', D)``.
        fresh: no chunk merged since the row's reset (the next merge starts the episode's plan).
        executed: actions run from the current chunk (RTC's schedule).
        born: per planned action, the control step of the observation it was predicted from (kept by the driver).
    """

    plan: Tensor | None = None
    selection: Tensor | None = None
    fresh: bool = True
    executed: int = 0
    born: list[int] = field(default_factory=list)

    @property
    def left(self) -> int:
        """Actions still planned (0 for a fresh row)."""
        return 0 if self.fresh or self.plan is None else int(self.plan.shape[0])


@dataclass(frozen=True)
class Probe:
    """What a sampler asks after ``steps`` denoising steps.

    Attributes:
        steps: denoising steps before the question, >= 1.
        agrees: ``(B, T, D)`` chunk of clean-sample predictions, in the units ``postprocess`` gives (the robot's)
            and cut like the sampler's output → whether the caller keeps its plan (then the sampler stops).
    """

    steps: int
    agrees: Callable[[Tensor], bool]

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"probe steps must be an int >= 1, got {self.steps!r}")
        if not callable(self.agrees):
            raise ValueError(f"probe agrees must be callable, got {type(self.agrees).__name__}")


@dataclass(frozen=True)
class Merge:
    """What a merge did.

    Attributes:
        replanned: the row replaced its plan.
        similarity: AC's similarity (or distance) of the plan and the new chunk; NaN where not measured.
        kept: the merged plan's first ``kept`` actions are the old plan's (same positions); the rest are the new
            chunk's. The driver dates each planned action by it (an action's *age* when it runs: control steps
            since the observation it was predicted from).
    """

    replanned: bool
    similarity: float = math.nan
    kept: int = 0


def _check_int(name: str, value: Any, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return value


def _check_float(name: str, value: Any, low: float, high: float, what: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if isinstance(value, bool) or not (low <= number <= high):
        raise ValueError(f"{name} ({what}) must lie in [{low:g}, {high:g}], got {value!r}")
    return number


class Rule(ABC):
    """Base of the execution rules (see the module docstring).

    Class attributes:
        name: the registry key (:data:`RULES`), what traces and ``describe()`` report.
        sampled: chunks are ``(N, H, D)`` candidates per row (BID) instead of one ``(H, D)`` chunk.
        requests: each call takes keyword arguments from :meth:`request` (RTC), so it serves one row.
    """

    name: ClassVar[str] = "rule"
    sampled: ClassVar[bool] = False
    requests: ClassVar[bool] = False

    def check_horizon(self, horizon: int) -> None:
        """Raise ``ValueError`` when the parameters do not fit chunks of length H = ``horizon``."""

    def trim(self, chunk: Tensor) -> Tensor:
        """The part of a delivered chunk ``(..., H, D)`` the rule uses (all of it by default)."""
        return chunk

    @abstractmethod
    def wants(self, row: RowState, expected_delay: int) -> bool:
        """Whether ``row`` asks for a chunk now (no call of its own is in flight); ``expected_delay``: k̂."""

    @abstractmethod
    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        """Merge the aligned chunk ``new`` (``(T, D)``; ``(N, T, D)`` candidates when :attr:`sampled`, with
        ``weak`` ``(M, T, D)`` weak samples or ``None``) into ``row.plan``."""

    def request(self, row: RowState | None, expected_delay: int) -> dict[str, Any]:
        """Keyword arguments for the row's next policy call (none by default; RTC's delay and leftover)."""
        return {}

    def params(self) -> dict[str, Any]:
        """The rule's parameters (its dataclass fields): ``type(rule)(**rule.params()) == rule``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        """The keyword options the rule is built from and their defaults (``dataclasses.MISSING``: required); by
        default its dataclass fields."""
        return {f.name: f.default for f in fields(cls)}  # type: ignore[arg-type]

    @classmethod
    def nullable_options(cls) -> frozenset[str]:
        """The options of :meth:`option_defaults` that take ``None`` as a value (read off the field types)."""
        return frozenset(f.name for f in fields(cls) if "None" in str(f.type))  # type: ignore[arg-type]

    def describe(self) -> dict[str, Any]:
        """Name and parameters, for result logs."""
        return {"executor": self.name}


@dataclass(frozen=True)
class OpenLoopRule(Rule):
    """Open loop: execute ``h`` actions of each chunk, then ask again.

    Attributes:
        h: actions executed per chunk, ``1 ≤ h ≤ H`` (``H/2``: the paper's OL; ``1``: closed loop).
        prefetch: ask while the plan still holds the expected delay's worth of actions (``h > 1``), so under
            latency the chunk arrives as the plan runs out (LeRobot's async client's early request).
    """

    name: ClassVar[str] = "ol"
    h: int
    prefetch: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.h, bool) or not isinstance(self.h, int) or self.h < 1:
            raise ValueError(f"h (actions executed per chunk) must be an int >= 1, got {self.h!r}")
        if not isinstance(self.prefetch, bool):
            raise ValueError(f"prefetch must be true or false, got {self.prefetch!r}")
        if self.prefetch and self.h < 2:
            raise ValueError(f"prefetch asks early while h > 1 actions are planned; it needs h >= 2, got h={self.h}")

    def check_horizon(self, horizon: int) -> None:
        if self.h > horizon:
            raise ValueError(f"h={self.h} must lie in [1, H={horizon}]")

    def wants(self, row: RowState, expected_delay: int) -> bool:
        # h = 1 asks every step (under latency: as the previous call arrives); else when h actions are spent
        return self.h == 1 or row.left <= (expected_delay if self.prefetch else 0)

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        row.plan = new[: self.h]
        return Merge(replanned=True)

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "h": self.h}


@dataclass(frozen=True)
class ClosedLoopRule(Rule):
    """Closed loop: a new chunk every step, its first action executed (:class:`OpenLoopRule` with ``h = 1``)."""

    name: ClassVar[str] = "cl"

    def wants(self, row: RowState, expected_delay: int) -> bool:
        return True  # one action per chunk: under latency the next call starts as the previous one arrives

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        row.plan = new[:1]
        return Merge(replanned=True)


def ema_merge(plan: Tensor, new: Tensor, lam: float) -> Tensor:
    """λ·plan + (1 − λ)·new on the overlap of a plan ``(T, D)`` and a chunk ``(T', D)``, the chunk beyond it."""
    overlap = min(plan.shape[0], new.shape[0])
    merged = new.clone()
    merged[:overlap] = lam * plan[:overlap] + (1 - lam) * new[:overlap]
    return merged


@dataclass(frozen=True)
class TemporalEnsembleRule(Rule):
    """EMA temporal ensembling: Q ← λ·Q + (1 − λ)·C' on the overlap, C' beyond it.

    Attributes:
        lam: λ ∈ [0, 1], the weight of the old plan (0.5 in the paper; 0: closed loop).
    """

    name: ClassVar[str] = "ema"
    lam: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "lam", _check_float("lam", self.lam, 0.0, 1.0, "EMA weight of the old plan"))

    def wants(self, row: RowState, expected_delay: int) -> bool:
        return True

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        plan = row.plan
        if row.fresh or plan is None or plan.shape[0] == 0:
            row.plan = new.clone()
            return Merge(replanned=True)
        row.plan = ema_merge(plan, new, self.lam)
        return Merge(replanned=False)

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "lam": self.lam}


@dataclass(frozen=True)
class ActionStats:
    """Per-dimension statistics for comparing actions in a normalised space.

    Either ``mean`` and ``std`` (z-score) or ``min`` and ``max`` (scaled to [−1, 1]); tensors of shape ``(D,)``.
    """

    mean: Tensor | None = None
    std: Tensor | None = None
    min: Tensor | None = None
    max: Tensor | None = None

    def __post_init__(self) -> None:
        zscore = self.mean is not None and self.std is not None
        minmax = self.min is not None and self.max is not None
        if zscore == minmax:
            raise ValueError("ActionStats needs exactly one of (mean, std) or (min, max)")

    @classmethod
    def from_mapping(cls, stats: Mapping[str, Any]) -> ActionStats:
        """From a LeRobot-style stats dict (``{"mean": ..., "std": ...}`` or ``{"min": ..., "max": ...}``)."""
        get = {k: torch.as_tensor(stats[k], dtype=torch.float32) for k in ("mean", "std", "min", "max") if k in stats}
        if "mean" in get and "std" in get:
            return cls(mean=get["mean"], std=get["std"])
        return cls(min=get.get("min"), max=get.get("max"))

    def normalize(self, actions: Tensor, center: bool = True) -> Tensor:
        """Map ``(..., D)`` actions into the normalised space; ``center=False`` only divides by the per-dimension
        scale (σ, or half the range), so zero motion stays zero and no offset enters a cosine."""
        if self.mean is not None and self.std is not None:
            mean, std = self.mean.to(actions), self.std.to(actions)
            return ((actions - mean) if center else actions) / std.clamp_min(1e-8)
        assert self.min is not None and self.max is not None
        lo, hi = self.min.to(actions), self.max.to(actions)
        if not center:
            return 2 * actions / (hi - lo).clamp_min(1e-8)
        return 2 * (actions - lo) / (hi - lo).clamp_min(1e-8) - 1


def _action_similarity(metric: str, a: Tensor, b: Tensor) -> Tensor:
    """``cos``: cosine similarity; ``l1`` / ``l2``: mean absolute / Euclidean distance, over the last dim."""
    if metric == "cos":
        return torch.nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-8)
    if metric == "l1":
        return (a - b).abs().mean(dim=-1)
    return torch.linalg.vector_norm(a - b, dim=-1)


@dataclass(frozen=True)
class ACRule:
    """AC's keep-or-replace comparison of two actions.

    With q the planned action and n the new chunk's action for the same control step, both ``(B, D)``:
    ``cos`` keeps where cos(q, n) ≥ τ; ``l1`` / ``l2`` keep where the mean absolute / Euclidean distance ≤ τ.

    Attributes:
        tau: τ; for ``cos`` in [−1, 1] or ±inf (``inf``: never keep, i.e. closed loop), for a distance ≥ 0
            (default: the paper's 0.97).
        metric: ``"cos"``, ``"l1"`` or ``"l2"``.
        stats: compare in a normalised action space (:class:`ActionStats` or a stats mapping) instead of raw.
        center: with ``stats``, subtract the offset before scaling (``False``: scale only, zero motion stays zero).
    """

    tau: float = PAPER_TAU
    metric: Metric = "cos"
    stats: ActionStats | Mapping[str, Any] | None = None
    center: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.center, bool):
            raise ValueError(f"center must be true or false, got {self.center!r}")
        if self.metric not in METRICS:
            raise ValueError(f"metric must be 'cos', 'l1' or 'l2', got {self.metric!r}")
        tau = self.tau
        if isinstance(tau, bool) or not isinstance(tau, (int, float)) or math.isnan(tau):
            raise ValueError(f"tau must be a number, got {tau!r}")
        if self.metric == "cos" and not (-1.0 <= tau <= 1.0 or math.isinf(tau)):
            raise ValueError(f"tau for cosine similarity must lie in [-1, 1] (or be ±inf), got {tau!r}")
        if self.metric != "cos" and tau < 0:
            raise ValueError(f"tau for the {self.metric} distance must be >= 0, got {tau!r}")
        object.__setattr__(self, "tau", float(tau))
        if isinstance(self.stats, Mapping):
            object.__setattr__(self, "stats", ActionStats.from_mapping(self.stats))

    def similarity(self, a: Tensor, b: Tensor) -> Tensor:
        """Similarity (``cos``) or distance (``l1``/``l2``) between actions ``(B, D)`` and ``(B, D)`` → ``(B,)``."""
        if isinstance(self.stats, ActionStats):
            a, b = self.stats.normalize(a, self.center), self.stats.normalize(b, self.center)
        return _action_similarity(self.metric, a, b)

    def keep(self, similarity: Tensor) -> Tensor:
        """Where the plan is kept, given :meth:`similarity`'s values (same shape, bool)."""
        return similarity >= self.tau if self.metric == "cos" else similarity <= self.tau


def _check_pairs(first: Tensor, second: Tensor, quantile: float) -> None:
    if first.shape != second.shape or first.dim() != 3:
        raise ValueError(f"calibration needs two (B, H, D) sample sets of one shape, got {tuple(first.shape)} "
                         f"and {tuple(second.shape)}")
    if not 0.0 < float(quantile) < 1.0:
        raise ValueError(f"quantile must lie in (0, 1), got {quantile!r}")


@dataclass(frozen=True)
class Comparison(ACRule):
    """AC's comparison: how similar a new chunk is to the plan, and whether that similarity is an agreement.

    With the plan Q ``(T, D)`` and the new chunk C' ``(T', D)``, aligned (Q[i] and C'[i] are planned for the same
    control step), k = min(``window``, T, T') and s the action similarity of :class:`ACRule` (``cos``, or the
    ``l1`` / ``l2`` distance):

        sim(Q, C') = (1/k) Σ_{i<k} s(φ(Q[i]), φ(C'[i])),

    φ normalising every dimension with ``stats`` (raw actions without) and then dropping the ``gripper``
    dimension. The chunk agrees with the plan when sim ≥ τ (``cos``) or sim ≤ τ (a distance). The gripper
    dimension is never compared; it follows the newest chunk instead (:meth:`newest_gripper`), so a gripper
    command never replans the arm and reacts at every query.

    Attributes:
        tau, metric, stats, center: the action comparison (:class:`ACRule`; τ is unitless for ``cos``, in action
            units — or normalised units with ``stats`` — for a distance).
        window: k ≥ 1, the planned actions compared (1: the heads, the paper's).
        gripper: index ≥ 0 of the gripper dimension in D, or ``None``: every dimension is compared.

    The defaults are the paper's comparison (τ = 0.97 on the heads' cosine, raw actions, every dimension).
    """

    window: int = 1
    gripper: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int("window (actions AC compares)", self.window)
        if self.gripper is not None:
            _check_int("gripper (index of the gripper dimension)", self.gripper, 0)

    def chunk_similarity(self, plan: Tensor, new: Tensor) -> Tensor:
        """sim(Q, C') of a plan ``(T, D)`` and a chunk ``(T', D)`` (class docstring): shape ``(1,)``, float32 on the
        CPU (normalised over all D first, then the gripper dropped)."""
        k = min(self.window, plan.shape[0], new.shape[0])
        a, b = plan[:k], new[:k]
        if isinstance(self.stats, ActionStats):  # the stats cover every dimension, the gripper's included
            a, b = self.stats.normalize(a, self.center), self.stats.normalize(b, self.center)
        if self.gripper is not None:
            dims = [d for d in range(a.shape[-1]) if d != self.gripper]
            a, b = a[..., dims], b[..., dims]
        sims = _action_similarity(self.metric, a, b).float().cpu()
        return sims[:1] if k == 1 else sims.mean(dim=0, keepdim=True)

    def nearest(self, similarities: Tensor) -> int:
        """The index of the chunk nearest the plan among ``(n,)`` similarities (the largest cosine, the smallest
        distance; the first of ties)."""
        return int(torch.argmax(similarities) if self.metric == "cos" else torch.argmin(similarities))

    def newest_gripper(self, merged: Tensor, new: Tensor) -> Tensor:
        """``merged`` ``(T, D)`` with its gripper command taken from ``new`` ``(T', D)`` on their overlap (a new
        tensor; ``merged`` itself when every dimension is compared)."""
        if self.gripper is None:
            return merged
        n = min(merged.shape[0], new.shape[0])
        merged = merged.clone()
        merged[:n, self.gripper] = new[:n, self.gripper]
        return merged

    def calibrated(self, first: Tensor, second: Tensor, quantile: float = 0.05) -> Comparison:
        """This comparison with τ set from a policy's own sampling noise.

        ``first`` and ``second`` are two chunks sampled at each of ``B`` observations, ``(B, H, D)`` each; τ becomes
        the ``quantile`` of their :meth:`chunk_similarity` values (the 1 − ``quantile`` quantile of the distances
        for ``l1`` / ``l2``), clamped to τ's range, so two samples of the same observation — a static phase —
        disagree with probability ≈ ``quantile``.
        """
        _check_pairs(first, second, quantile)
        sims = torch.cat([self.chunk_similarity(a, b) for a, b in zip(first, second, strict=True)])
        q = float(quantile) if self.metric == "cos" else 1.0 - float(quantile)
        tau = float(torch.quantile(sims.double(), q))
        return dataclasses.replace(self, tau=min(max(tau, -1.0), 1.0) if self.metric == "cos" else max(tau, 0.0))


@dataclass(frozen=True)
class KeepPolicy:
    """What the plan becomes when the new chunk agrees with it (a *keep*); a disagreement always replaces it.

    With the plan Q ``(T, D)`` and the chosen chunk C' ``(T', D)``, aligned (:class:`Comparison`):

    * replace (no agreement, or no plan): Q ← C';
    * keep, ``append`` (the default, the paper's): Q ← Q ⧺ C'[T:] — the plan's actions as they are, the new
      chunk's far end appended;
    * keep, ``keep = m``: Q ← Q[:m] ⧺ C'[m:] — only the next m planned actions survive, so an executed action is at
      most m steps old (``m = 0``: a keep is a replacement, closed loop);
    * keep, ``blend = λ``: Q ← λ·Q + (1 − λ)·C' on the overlap, C' beyond it (EMA's merge; λ = 1 is ``append``);
    * keep, ``append = False``: Q unchanged (it runs down one action per step and is replaced when a chunk
      disagrees or when it has run out: open loop that replans early on disagreement).

    Attributes:
        append: a keep appends the new chunk's far end (``False``: a keep leaves Q as it is).
        keep: m ≥ 0 planned actions a keep retains, or ``None``: all of them.
        blend: λ ∈ [0, 1], the weight of the old plan in a keep, or ``None``: no blend.

    Invariants: at most one of ``keep``, ``blend`` and ``append=False`` is set; after a keep the merged plan's first
    :meth:`kept` count of actions are Q's, unchanged and at their positions (their ages carry over), the rest are
    C''s (``blend``: none are Q's alone, so the count is 0).
    """

    append: bool = True
    keep: int | None = None
    blend: float | None = None

    def __post_init__(self) -> None:
        if self.keep is not None:
            _check_int("keep (planned actions a keep retains)", self.keep, 0)
        if self.blend is not None:
            object.__setattr__(self, "blend", _check_float("blend", self.blend, 0.0, 1.0,
                                                           "weight of the old plan in a keep"))
            if self.keep is not None or self.append is False:
                raise ValueError(f"blend={self.blend} merges the whole overlap; it cannot be combined with "
                                 f"{'keep=' + str(self.keep) if self.keep is not None else 'append=False'} (pass "
                                 f"blend=None: the shipped rule's keep policy blends, AdaptiveChunkingRule.paper()'s "
                                 f"does not)")
        if not isinstance(self.append, bool):
            raise ValueError(f"append (whether a keep appends the new chunk's far end) must be true or false, got "
                             f"{self.append!r}")
        if not self.append and self.keep is not None:
            raise ValueError(f"append=False keeps the whole plan; it cannot be combined with keep={self.keep}")

    def kept(self, plan: Tensor, new: Tensor) -> tuple[Tensor, int]:
        """The plan after a keep of ``plan`` ``(T, D)`` with the chosen chunk ``new`` ``(T', D)``, and how many of its
        first actions are the old plan's (class docstring)."""
        if not self.append:
            return plan, plan.shape[0]
        if self.blend is not None:
            return ema_merge(plan, new, self.blend), 0
        m = plan.shape[0] if self.keep is None else min(self.keep, plan.shape[0])
        return torch.cat([plan[:m], new[m:]], dim=0), m


@dataclass(frozen=True)
class Schedule:
    """When AC asks for a chunk, how many samples a query draws, and when a disagreement counts.

    * ``period = m``: a row asks every m control steps, and whenever its plan has run out, executing its plan in
      between (AC's compute is 1/m of closed loop's; m = 1: every step, the paper's);
    * ``confirm = n``: a query draws n samples in one batched call (the policy returns ``(B, n, H, D)``); the plan
      is kept when any of them agrees (the nearest agreeing one is merged) and replaced by the sample nearest to it
      only when none does, so noise in one sample no longer replaces the plan with an outlier;
    * ``probe = k``: each call asks the sampler to stop after k denoising steps when its clean-sample prediction
      x̂₀ already agrees with the plan (a :class:`Probe`; the sampler is
      :func:`sgac_vla.diffusion.probe.probed_generate_actions`): a keep then costs k of the K denoiser evaluations
      and merges x̂₀; a disagreement finishes the sample. Latency 0 only, one sample per query.

    Attributes:
        period: m ≥ 1, control steps between queries.
        confirm: n ≥ 1, samples per query.
        probe: k ≥ 1 denoising steps before the keep-or-replace question, or ``None``: no probe.

    Invariants: ``probe`` with ``confirm = 1`` only. The defaults are the paper's (every step, one sample).
    """

    period: int = 1
    confirm: int = 1
    probe: int | None = None

    def __post_init__(self) -> None:
        _check_int("confirm (samples per step)", self.confirm)
        _check_int("period (control steps between AC's queries)", self.period)
        if self.probe is not None:
            _check_int("probe (denoising steps before the keep/replace question)", self.probe)
            if self.confirm > 1:
                raise ValueError(f"probe={self.probe} takes one sample per step; it cannot be combined with "
                                 f"confirm={self.confirm}")

    @property
    def sampled(self) -> bool:
        """A query draws several samples per row (``(N, H, D)`` candidates)."""
        return self.confirm > 1

    def wants(self, row: RowState) -> bool:
        """Whether ``row`` asks now: every step at ``period = 1``, else once ``period`` actions ran since its last
        query or its plan is empty."""
        return self.period == 1 or row.left == 0 or row.executed >= self.period

    def request(self, expected_delay: int, agrees: Callable[[Tensor], bool] | None) -> dict[str, Any]:
        """``{"probe": Probe(probe, agrees)}`` for a call with a probe (``agrees``: the row's question; ``None``: a
        row without a plan, which never agrees), else nothing.

        Raises:
            ValueError: a probe while the call is expected to take ``expected_delay`` > 0 control steps.
        """
        if self.probe is None:
            return {}
        if expected_delay:
            raise ValueError(f"ac: probe={self.probe} needs latency 0; the next call is expected to take "
                             f"{expected_delay} control steps")
        return {"probe": Probe(self.probe, agrees if agrees is not None else (lambda chunk: False))}


_PARTS: tuple[tuple[str, type], ...] = (("comparison", Comparison), ("keeping", KeepPolicy), ("schedule", Schedule))
"""AC's parts: the rule's field and its class."""
_OPTION_PART: dict[str, str] = {f.name: part for part, cls in _PARTS for f in fields(cls)}
"""Each of AC's flat options (a field of one part) and the part that holds it."""


@dataclass(frozen=True, init=False)
class AdaptiveChunkingRule(Rule):
    """Adaptive chunking: ask for a chunk (every ``period`` steps); keep the plan while it agrees with the new chunk.

    The rule is three parts and a trim:

    * :attr:`comparison` (:class:`Comparison`): how similar the new chunk is to the plan, and whether it agrees;
    * :attr:`keeping` (:class:`KeepPolicy`): what the plan becomes when it agrees (a disagreement replaces it);
    * :attr:`schedule` (:class:`Schedule`): when a row asks, how many samples it draws, whether the sampler is
      asked early;
    * :attr:`chunk`: use only the first ``chunk`` actions of every chunk (e.g. the policy's ``n_action_steps``);
      ``None``: all H.

    At a query with plan Q and the aligned new chunk(s): no plan → Q ← C'[0]; else the comparison scores each
    sample, the nearest one is chosen, and if any agrees the keep policy merges it into Q (the gripper command,
    when the comparison leaves it out, taken from the chosen chunk), else Q ← the chosen sample.

    Two named compositions: :data:`PAPER_AC_RULE` (:meth:`paper`; every part at its own default: τ = 0.97 on the
    heads' cosine, append, every step) and :data:`DEFAULT_AC_RULE`, the shipped rule and the default of
    ``AdaptiveChunkingRule()`` (τ = −1: every chunk agrees, blend λ = 0.5, every 2nd step; docs/adaptive_rules.md).
    ``tau=math.inf`` with ``period=1`` is closed loop whatever the other options are; with ``period=m`` it is
    open loop with ``h = m``.

    Construction: ``AdaptiveChunkingRule(comparison, keeping, schedule, chunk, **options)``: a part not given is
    the shipped rule's; ``options`` are the parts' fields by name (``tau``, ``metric``, ``stats``, ``center``,
    ``window``, ``gripper``; ``append``, ``keep``, ``blend``; ``period``, ``confirm``, ``probe``), each set on its
    part. Every option can be read off the rule by the same name (``rule.tau`` is ``rule.comparison.tau``), and
    ``dataclasses.replace(rule, tau=0.99)`` changes one.

    Attributes:
        comparison, keeping, schedule: the parts.
        chunk: actions of each chunk the rule uses, ≥ 1, or ``None``: all.
    """

    name: ClassVar[str] = "ac"
    comparison: Comparison
    keeping: KeepPolicy
    schedule: Schedule
    chunk: int | None = None

    def __init__(
        self,
        comparison: Comparison | None = None,
        keeping: KeepPolicy | None = None,
        schedule: Schedule | None = None,
        chunk: int | None = None,
        **options: Any,
    ) -> None:
        unknown = sorted(set(options) - set(_OPTION_PART))
        if unknown:
            raise TypeError(f"AdaptiveChunkingRule takes no option {unknown}; its options: {list(_OPTION_PART)} "
                            f"and chunk, or the parts comparison, keeping, schedule")
        given = {"comparison": comparison, "keeping": keeping, "schedule": schedule}
        for part, cls in _PARTS:
            value = given[part]
            if value is None:
                value = getattr(DEFAULT_AC_RULE, part)  # a part not given: the shipped rule's
            elif not isinstance(value, cls):
                raise TypeError(f"AdaptiveChunkingRule {part} must be a {cls.__name__}, got {type(value).__name__}")
            mine = {k: v for k, v in options.items() if _OPTION_PART[k] == part}
            object.__setattr__(self, part, dataclasses.replace(value, **mine) if mine else value)
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
            raise ValueError(f"chunk (actions of each chunk AC uses) must be an int >= 1 or None, got {chunk!r}")
        object.__setattr__(self, "chunk", chunk)
        object.__setattr__(self, "sampled", self.schedule.sampled)  # several samples per row: (N, H, D) candidates
        object.__setattr__(self, "requests", self.schedule.probe is not None)  # each call carries the row's probe

    @classmethod
    def paper(cls, **options: Any) -> AdaptiveChunkingRule:
        """The paper's AC (:data:`PAPER_AC_RULE`), with ``options`` (any option or part, e.g. ``tau=0.99``,
        ``window=3``) over it."""
        return cls(**{**PAPER_AC_RULE.parts(), **options})

    @classmethod
    def option_defaults(cls) -> dict[str, Any]:
        """The flat options and their defaults: the shipped rule's (:data:`DEFAULT_AC_RULE`)."""
        return DEFAULT_AC_RULE.params()

    @classmethod
    def nullable_options(cls) -> frozenset[str]:
        """The flat options that take ``None`` as a value (read off the parts' field types)."""
        parts = (f for _, part in _PARTS for f in fields(part))
        return frozenset(f.name for f in parts if "None" in str(f.type)) | {"chunk"}

    def parts(self) -> dict[str, Any]:
        """``{"comparison": ..., "keeping": ..., "schedule": ..., "chunk": ...}``: the rule's own fields."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def params(self) -> dict[str, Any]:
        """The flat options (each part's fields, then ``chunk``): ``AdaptiveChunkingRule(**rule.params())`` is the
        rule."""
        out = {name: getattr(getattr(self, part), name) for name, part in _OPTION_PART.items()}
        return {**out, "chunk": self.chunk}

    @property
    def compare(self) -> Comparison:
        """The comparison (:attr:`comparison`; as an :class:`ACRule`, the comparison of two actions)."""
        return self.comparison

    @property
    def num_samples(self) -> int:
        """Samples per step (``confirm``)."""
        return self.schedule.confirm

    def check_horizon(self, horizon: int) -> None:
        if self.chunk is not None and self.chunk > horizon:
            raise ValueError(f"chunk={self.chunk} must lie in [1, H={horizon}]")

    def trim(self, chunk: Tensor) -> Tensor:
        if self.chunk is None or chunk.dim() < 2:
            return chunk
        if chunk.shape[-2] < self.chunk:
            raise ValueError(f"ac: chunk={self.chunk} must lie in [1, H={chunk.shape[-2]}] (the policy's chunk length)")
        return chunk[..., : self.chunk, :]

    def wants(self, row: RowState, expected_delay: int) -> bool:
        return self.schedule.wants(row)

    def similarity(self, plan: Tensor, new: Tensor) -> Tensor:
        """:meth:`Comparison.chunk_similarity` of a plan ``(T, D)`` and a chunk ``(T', D)``: shape ``(1,)``."""
        return self.comparison.chunk_similarity(plan, new)

    def calibrated(self, first: Tensor, second: Tensor, quantile: float = 0.05) -> AdaptiveChunkingRule:
        """This rule with τ set from the policy's own sampling noise (:meth:`Comparison.calibrated` on the trimmed
        chunks ``(B, H, D)``)."""
        _check_pairs(first, second, quantile)
        comparison = self.comparison.calibrated(self.trim(first), self.trim(second), quantile)
        return dataclasses.replace(self, comparison=comparison)

    def agrees(self, row: RowState, chunk: Tensor) -> bool:
        """Whether the rule keeps ``row``'s plan given ``chunk`` (``(T, D)``, or ``(1, T, D)``), aligned to the current
        step: what a probe asks. A row without a plan never agrees (it needs a full sample)."""
        plan = row.plan
        if row.fresh or plan is None or plan.shape[0] == 0:
            return False
        new = self.trim(chunk[0] if chunk.dim() == 3 else chunk).to(device=plan.device, dtype=plan.dtype)
        return bool(self.comparison.keep(self.similarity(plan, new))[0])

    def request(self, row: RowState | None, expected_delay: int) -> dict[str, Any]:
        """With ``probe``: ``{"probe": Probe(probe, agrees)}`` for the row's call (the sampler asks
        :meth:`agrees` after ``probe`` steps); else nothing."""
        agrees = None if row is None else (lambda chunk: self.agrees(row, chunk))
        return self.schedule.request(expected_delay, agrees)

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        row.executed = 0  # actions run since this query (``period``)
        candidates = new if self.sampled else new[None]  # (n, T, D)
        plan = row.plan
        if row.fresh or plan is None or plan.shape[0] == 0:
            row.plan = candidates[0]
            return Merge(replanned=True)
        compare = self.comparison
        sims = torch.cat([compare.chunk_similarity(plan, c) for c in candidates])  # (n,)
        nearest = compare.nearest(sims) if self.sampled else 0
        chosen = candidates[nearest] if self.sampled else new  # the agreeing sample nearest the plan, or the nearest
        similarity = float(sims[nearest])
        if not bool(compare.keep(sims).any()):
            row.plan = chosen
            return Merge(replanned=True, similarity=similarity)
        merged, kept = self.keeping.kept(plan, chosen)
        row.plan = compare.newest_gripper(merged, chosen)  # the arm's kept actions keep their age
        return Merge(replanned=False, similarity=similarity, kept=kept)

    def describe(self) -> dict[str, Any]:
        """``tau``, ``metric``, whether the comparison is ``normalized``, ``chunk`` when set, and every other option
        away from its part's default (the paper's value)."""
        out: dict[str, Any] = {"executor": self.name, "tau": self.comparison.tau, "metric": self.comparison.metric,
                               "normalized": self.comparison.stats is not None}
        if self.chunk is not None:
            out["chunk"] = self.chunk
        for part, cls in _PARTS:
            value = getattr(self, part)
            out.update({f.name: getattr(value, f.name) for f in fields(cls)
                        if f.name not in ("tau", "metric", "stats") and getattr(value, f.name) != f.default})
        return out


def _option_property(name: str, part: str) -> property:
    doc = f"``{name}`` of :attr:`{part}` (read-only; ``dataclasses.replace(rule, {name}=...)`` changes it)."
    return property(lambda self: getattr(getattr(self, part), name), doc=doc)


for _name, _part in _OPTION_PART.items():
    setattr(AdaptiveChunkingRule, _name, _option_property(_name, _part))
del _name, _part

PAPER_AC_RULE: AdaptiveChunkingRule = AdaptiveChunkingRule(Comparison(), KeepPolicy(), Schedule())
"""The paper's AC: a query every step; keep while cos(Q[0], C'[0]) ≥ 0.97, appending the new chunk's far end
(C'[H−1] in steady state); otherwise, or with no plan, Q ← C'. Every part at its own default."""
DEFAULT_AC_RULE: AdaptiveChunkingRule = AdaptiveChunkingRule(
    Comparison(tau=-1.0), KeepPolicy(blend=0.5), Schedule(period=2)
)
"""The shipped AC, ``AdaptiveChunkingRule()`` (docs/adaptive_rules.md, chosen by the rule pre-registered there on
the reporting set): a query every 2nd control step, every chunk kept (τ = −1: any cosine passes) and blended into
the plan with λ = 0.5 — temporal ensembling at half closed loop's model calls. It never replaces a plan: on both
built-in policies the replacement decision lost to blending (the page's numbers)."""


def _options_apart(rule: AdaptiveChunkingRule, other: AdaptiveChunkingRule) -> MappingProxyType[str, Any]:
    theirs = other.params()
    return MappingProxyType({k: v for k, v in rule.params().items() if v != theirs[k]})


PAPER_AC: Mapping[str, Any] = _options_apart(PAPER_AC_RULE, DEFAULT_AC_RULE)
"""The paper's AC as options over the shipped one, ``{"tau": 0.97, "blend": None, "period": 1}``:
``AdaptiveChunkingRule(**PAPER_AC) == PAPER_AC_RULE`` (what configs and ``executor_params`` pass)."""
DEFAULT_AC: Mapping[str, Any] = _options_apart(DEFAULT_AC_RULE, PAPER_AC_RULE)
"""The shipped AC as options over the paper's, ``{"tau": -1.0, "blend": 0.5, "period": 2}``:
``AdaptiveChunkingRule.paper(**DEFAULT_AC) == DEFAULT_AC_RULE``."""
DEFAULT_TAU: float = DEFAULT_AC_RULE.comparison.tau
"""τ of the shipped default (:data:`DEFAULT_AC_RULE`); the paper's is :data:`PAPER_TAU`."""


def _pairwise_chunk_distance(a: Tensor, b: Tensor) -> Tensor:
    """Mean over time of the L2 distance over action dims: (B, N, T, D) × (B, M, T, D) → (B, N, M)."""
    diff = a.unsqueeze(2) - b.unsqueeze(1)  # (B, N, M, T, D)
    return torch.linalg.vector_norm(diff, dim=-1).mean(dim=-1)


@dataclass(frozen=True)
class BidirectionalRule(Rule):
    """BID (Liu et al.): choose one of ``N`` sampled chunks, then execute ``h`` of its actions like OL.

    At each choice, with candidates C (N, T, D) and the previous selection advanced to the current step (its
    prior, the actions of it not yet executed):

    1. *backward coherence*: d_b(n) = Σ_i ω_i‖C_n[i] − prior[i]‖ over the overlap, ω_i = βⁱ / Σβⁱ; keep the
       ``N // num_modes`` candidates with the smallest d_b (all of them when there is no prior yet);
    2. *forward contrast*: d_pos(n) = mean distance of C_n to its ``N // 2`` nearest other strong samples;
       with weak samples, d_neg(n) = mean distance to its ``M // 2`` nearest weak samples (else 0);
    3. pick the kept candidate with the smallest d_b + d_pos − d_neg (chunk distance: L2 over D, mean over time).

    Attributes:
        h: actions executed per selection (8 for H = 16 in the paper).
        num_samples: N per row (15 in the paper).
        num_modes: candidates kept after backward coherence: ``N // num_modes`` (3).
        beta: decay β of the coherence weights (0.99).
        prefetch: as :class:`OpenLoopRule`'s.
    """

    name: ClassVar[str] = "bid"
    sampled: ClassVar[bool] = True
    h: int = 8
    num_samples: int = 15
    num_modes: int = 3
    beta: float = 0.99
    prefetch: bool = False

    def __post_init__(self) -> None:
        OpenLoopRule(h=self.h, prefetch=self.prefetch)  # the same checks of h and prefetch
        _check_int("num_samples", self.num_samples)
        if isinstance(self.num_modes, bool) or not isinstance(self.num_modes, int) or not (
            1 <= self.num_modes <= self.num_samples
        ):
            raise ValueError(f"num_modes must be an int in [1, num_samples={self.num_samples}], got {self.num_modes!r}")
        if isinstance(self.beta, bool) or not (0.0 < float(self.beta) <= 1.0):
            raise ValueError(f"beta must lie in (0, 1], got {self.beta!r}")
        object.__setattr__(self, "beta", float(self.beta))

    def check_horizon(self, horizon: int) -> None:
        if self.h > horizon:
            raise ValueError(f"h={self.h} must lie in [1, H={horizon}]")

    def wants(self, row: RowState, expected_delay: int) -> bool:
        return self.h == 1 or row.left <= (expected_delay if self.prefetch else 0)

    def select(self, candidates: Tensor, prior: Tensor | None, weak: Tensor | None = None) -> Tensor:
        """Indices ``(B,)`` of the chosen candidates.

        Args:
            candidates: (B, N, T, D) strong samples.
            prior: (B, T', D) the previous selection's actions aligned with candidates[:, :, :T'], or ``None``.
            weak: (B, M, T, D) weak samples, or ``None``.
        """
        batch, n = candidates.shape[:2]
        score = torch.zeros(batch, n, dtype=candidates.dtype, device=candidates.device)
        if prior is not None and prior.shape[1] > 0:
            overlap = prior.shape[1]
            weights = self.beta ** torch.arange(overlap, dtype=candidates.dtype, device=candidates.device)
            weights = weights / weights.sum()
            dist = torch.linalg.vector_norm(candidates[:, :, :overlap] - prior.unsqueeze(1), dim=-1)  # (B, N, T')
            coherence = (dist * weights).sum(dim=-1)  # (B, N)
            keep = max(1, n // self.num_modes)
            kept = torch.topk(coherence, keep, dim=1, largest=False).indices
            mask = torch.ones_like(coherence, dtype=torch.bool).scatter_(1, kept, False)
            score = coherence.masked_fill(mask, math.inf)
        if n > 1:
            pos = _pairwise_chunk_distance(candidates, candidates)  # (B, N, N)
            pos = pos + torch.diag_embed(torch.full((batch, n), math.inf, dtype=pos.dtype, device=pos.device))
            k = max(1, n // 2)
            score = score + torch.topk(pos, min(k, n - 1), dim=-1, largest=False).values.mean(dim=-1)
        if weak is not None:
            neg = _pairwise_chunk_distance(candidates, weak)  # (B, N, M)
            k = max(1, weak.shape[1] // 2)
            score = score - torch.topk(neg, k, dim=-1, largest=False).values.mean(dim=-1)
        return torch.argmin(score, dim=1)

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        if new.shape[0] != self.num_samples:
            raise ValueError(f"bid: the policy returned {new.shape[0]} samples per row, expected {self.num_samples}")
        prior = None if row.fresh else row.selection
        if prior is not None:
            prior = prior[: new.shape[1]]
        use_prior = prior is not None and prior.shape[0] > 0
        idx = self.select(new[None], prior[None] if use_prior else None, None if weak is None else weak[None])  # type: ignore[index]
        chosen = new[int(idx[0])]
        row.selection = chosen
        row.plan = chosen[: self.h]
        return Merge(replanned=True)

    def describe(self) -> dict[str, Any]:
        return {
            "executor": self.name,
            "h": self.h,
            "num_samples": self.num_samples,
            "num_modes": self.num_modes,
            "beta": self.beta,
        }


@dataclass(frozen=True)
class RTCRule(Rule):
    """Real-time chunking (Black et al. 2025, LeRobot's RTC for π0 / π0.5 / SmolVLA): the next call starts once
    ``h`` actions of the current chunk ran, while the chunk keeps running; the call gets ``inference_delay`` = k̂
    and ``prev_chunk_left_over`` = the row's remaining plan ``(1, T, D)`` (``None`` before its first chunk), so
    the policy inpaints the new chunk's first k actions onto what runs meanwhile; on arrival Q ← C'.

    Attributes:
        h: actions of a chunk run before the next call starts.
    """

    name: ClassVar[str] = "rtc"
    requests: ClassVar[bool] = True
    h: int = 8

    def __post_init__(self) -> None:
        _check_int("h (actions executed per chunk)", self.h)

    def check_horizon(self, horizon: int) -> None:
        if self.h > horizon:
            raise ValueError(f"h={self.h} must lie in [1, H={horizon}]")

    def wants(self, row: RowState, expected_delay: int) -> bool:
        return row.left == 0 or row.executed >= self.h

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        row.plan, row.executed = new, 0
        return Merge(replanned=True)

    def request(self, row: RowState | None, expected_delay: int) -> dict[str, Any]:
        left = None if row is None or row.left == 0 else row.plan
        return {"inference_delay": expected_delay, "prev_chunk_left_over": None if left is None else left[None]}

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "h": self.h}


RULES: dict[str, type[Rule]] = {
    cls.name: cls
    for cls in (OpenLoopRule, ClosedLoopRule, TemporalEnsembleRule, AdaptiveChunkingRule, BidirectionalRule, RTCRule)
}
"""Rules by name; a rule's fields are its executor's parameters (with their defaults)."""
