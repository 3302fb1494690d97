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
``ac``      every ``period`` steps (shipped: 2; the paper's: 1); keep when sim(Q[0], C'[0]) passes τ (shipped:
            τ = −1, always): Q ← λ·Q + (1 − λ)·C' on the overlap, C' beyond it (shipped λ = 0.5; the paper's:
            Q ⧺ C'[|Q|:]), else (or Q empty) Q ← C'
``bid``     like ``ol``; the N candidates C'ₙ are scored against the previous selection (advanced with time)
            by backward coherence and forward contrast, Q ← selection[:h]
``rtc``     after ``h`` actions of the current chunk; Q ← C' (the policy inpainted C'[:k] onto what ran meanwhile)
==========  ====================================================================================================

With latency 0 (every chunk merged at the step it was asked for) the rules are the paper's executors: OL executes
``h`` actions per chunk, EMA blends the H − 1 overlapping actions, AC (:meth:`AdaptiveChunkingRule.paper`) compares
the queue head with the new head and appends ``new[H−1]`` when it keeps. Rules are frozen dataclasses: their fields
are the executor's parameters, and each default is written once, here.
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
    "DEFAULT_TAU",
    "METRICS",
    "PAPER_AC",
    "PAPER_TAU",
    "RULES",
    "ACRule",
    "ActionStats",
    "AdaptiveChunkingRule",
    "BidirectionalRule",
    "ClosedLoopRule",
    "Merge",
    "Metric",
    "OpenLoopRule",
    "Probe",
    "RTCRule",
    "RowState",
    "Rule",
    "TemporalEnsembleRule",
]

PAPER_TAU: float = 0.97
"""AC's cosine threshold in the paper's closed-loop setting (0.99 in its open-loop setting)."""
PAPER_AC: Mapping[str, Any] = MappingProxyType({"tau": PAPER_TAU, "blend": None, "period": 1})
"""The paper's AC (:meth:`AdaptiveChunkingRule.paper`): a query every step, keep while cos(Q[0], C'[0]) ≥ 0.97
(appending the new chunk's far end), else replace."""
DEFAULT_AC: Mapping[str, Any] = MappingProxyType({"tau": -1.0, "blend": 0.5, "period": 2})
"""The shipped default of :class:`AdaptiveChunkingRule` (docs/adaptive_rules.md, chosen by the rule
pre-registered there on the reporting set): a query every 2nd control step, every chunk kept (τ = −1: any cosine
passes) and blended into the plan with λ = 0.5 — temporal ensembling at half closed loop's model calls. It never
replaces a plan: on both built-in policies the replacement decision lost to blending (the page's numbers)."""
DEFAULT_TAU: float = DEFAULT_AC["tau"]
"""τ of the shipped default (:data:`DEFAULT_AC`); the paper's is :data:`PAPER_TAU`."""

Metric = Literal["cos", "l1", "l2"]
METRICS: tuple[str, ...] = ("cos", "l1", "l2")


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
        """The rule's parameters (its dataclass fields)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]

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
        if self.metric == "cos":
            return torch.nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-8)
        if self.metric == "l1":
            return (a - b).abs().mean(dim=-1)
        return torch.linalg.vector_norm(a - b, dim=-1)

    def keep(self, similarity: Tensor) -> Tensor:
        """Where the plan is kept, given :meth:`similarity`'s values (same shape, bool)."""
        return similarity >= self.tau if self.metric == "cos" else similarity <= self.tau


@dataclass(frozen=True)
class AdaptiveChunkingRule(Rule):
    """Adaptive chunking: ask for a chunk (every ``period`` steps); keep the plan while it agrees with the new chunk.

    The paper's rule (:meth:`paper`, :data:`PAPER_AC`: ``tau=0.97, blend=None, period=1``, every other option at its
    default): a chunk every step; keep when sim(Q[0], C'[0]) passes τ, appending C'[|Q|:] (the new chunk's far
    end); otherwise, or with no plan, Q ← C'. The shipped default (:data:`DEFAULT_AC`: ``tau=-1, blend=0.5,
    period=2``) is the rule the reporting-set numbers support (docs/adaptive_rules.md): a chunk every 2nd step,
    always kept and blended with λ = 0.5. The options change what is compared and what a keep retains; each
    reduces to the paper's rule at its paper value (``None`` / 1 / ``True``), and ``tau=math.inf`` with ``period=1``
    is closed loop whatever the others are:

    * ``window = k``: compare the next k actions, sim = mean over i < k of sim(Q[i], C'[i]) (k is cut to the
      shorter of the two);
    * ``gripper = g``: compare the other dimensions only; the gripper command (dimension g) always comes from the
      newest chunk over the whole plan, so it reacts every step and never replans the arm;
    * ``stats`` with ``center=False``: compare actions divided by the per-dimension scale, without the offset;
    * ``keep = m``: a keep retains only the plan's next m actions, the rest comes from the new chunk
      (Q ← Q[:m] ⧺ C'[m:]), so an executed action is at most m steps old (``m = 0``: closed loop);
    * ``confirm = n``: n samples per step (one batched call); keep when any of them agrees with the plan (the
      nearest agreeing one supplies what the keep appends), else replace the plan by the sample nearest to it —
      a sample that merely disagrees by noise no longer replaces the plan with an outlier;
    * ``probe = k``: each call asks the sampler to stop after k denoising steps when the clean-sample prediction
      there agrees with the plan (a :class:`Probe` from :meth:`request`, answered by :meth:`agrees`; the sampler
      is :func:`sgac_vla.diffusion.probe.probed_generate_actions`): a keep then costs k of the K denoiser
      evaluations and appends that prediction's far end; a disagreement finishes the same sample (K in all) and
      merges it as above. ``k >= K`` is the rule without a probe. Latency 0 only (the probe compares with the
      plan at the step it was asked), one sample per step (not with ``confirm``);
    * ``append = False``: a keep appends nothing (Q is left as it is, so it runs down one action per step); the
      plan is replaced when a chunk disagrees or when it has run out — open loop that replans early on
      disagreement. With ``probe``, a keep then never puts the early prediction x̂₀ into the plan. Not with
      ``keep``;
    * ``blend = λ``: a keep merges as EMA does, Q ← λ·Q + (1 − λ)·C' on the overlap and C' beyond it, instead of
      keeping Q's actions as they are; a disagreement still replaces Q by C'. ``λ = 1`` is the paper's keep
      (Q ⧺ C'[|Q|:]); with a threshold every chunk passes (``tau=-1`` for ``cos``) it is EMA with weight λ, and with
      ``tau=math.inf`` closed loop. Not with ``keep`` or ``append=False``;
    * ``period = m``: ask for a chunk only every m steps (and whenever the plan has run out), executing the plan in
      between — the rule's compute is 1/m of closed loop's. ``m = 1`` is the paper's every-step query; with
      ``tau=math.inf`` it is open loop with ``h = m``.

    Attributes:
        tau, metric, stats, center: the comparison (:class:`ACRule`).
        chunk: use only the first ``chunk`` actions of every chunk (e.g. the policy's ``n_action_steps``);
            ``None``: all H.
        window, gripper, keep, confirm, probe, append, blend, period: see above (``None`` / 1 / ``True``: the
            paper's rule; ``blend`` and ``period`` default to the shipped 0.5 and 2).
    """

    name: ClassVar[str] = "ac"
    tau: float = DEFAULT_TAU
    metric: Metric = "cos"
    stats: ActionStats | Mapping[str, Any] | None = None
    chunk: int | None = None
    center: bool = True
    window: int = 1
    gripper: int | None = None
    keep: int | None = None
    confirm: int = 1
    probe: int | None = None
    append: bool = True
    blend: float | None = DEFAULT_AC["blend"]
    period: int = DEFAULT_AC["period"]

    @classmethod
    def paper(cls, **options: Any) -> AdaptiveChunkingRule:
        """The paper's AC (:data:`PAPER_AC`), with ``options`` (any field, e.g. ``tau=0.99``, ``window=3``) over it."""
        return cls(**{**PAPER_AC, **options})

    def __post_init__(self) -> None:
        compare = ACRule(tau=self.tau, metric=self.metric, stats=self.stats, center=self.center)
        object.__setattr__(self, "tau", compare.tau)
        object.__setattr__(self, "stats", compare.stats)
        object.__setattr__(self, "_compare", compare)
        object.__setattr__(self, "_raw_compare", dataclasses.replace(compare, stats=None))
        chunk = self.chunk
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
            raise ValueError(f"chunk (actions of each chunk AC uses) must be an int >= 1 or None, got {chunk!r}")
        _check_int("window (actions AC compares)", self.window)
        if self.gripper is not None:
            _check_int("gripper (index of the gripper dimension)", self.gripper, 0)
        if self.keep is not None:
            _check_int("keep (planned actions a keep retains)", self.keep, 0)
        _check_int("confirm (samples per step)", self.confirm)
        _check_int("period (control steps between AC's queries)", self.period)
        if self.blend is not None:
            object.__setattr__(self, "blend", _check_float("blend", self.blend, 0.0, 1.0,
                                                           "weight of the old plan in a keep"))
            if self.keep is not None or not self.append:
                raise ValueError(f"blend={self.blend} merges the whole overlap; it cannot be combined with "
                                 f"{'keep=' + str(self.keep) if self.keep is not None else 'append=False'} (the "
                                 f"shipped default blends: pass blend=None, or start from "
                                 f"AdaptiveChunkingRule.paper())")
        if self.probe is not None:
            _check_int("probe (denoising steps before the keep/replace question)", self.probe)
            if self.confirm > 1:
                raise ValueError(f"probe={self.probe} takes one sample per step; it cannot be combined with "
                                 f"confirm={self.confirm}")
        if not isinstance(self.append, bool):
            raise ValueError(f"append (whether a keep appends the new chunk's far end) must be true or false, got "
                             f"{self.append!r}")
        if not self.append and self.keep is not None:
            raise ValueError(f"append=False keeps the whole plan; it cannot be combined with keep={self.keep}")
        object.__setattr__(self, "sampled", self.confirm > 1)  # several samples per row: (N, H, D) candidates
        object.__setattr__(self, "requests", self.probe is not None)  # each call carries the row's probe

    @property
    def compare(self) -> ACRule:
        """The keep-or-replace comparison."""
        return self._compare  # type: ignore[attr-defined]

    @property
    def num_samples(self) -> int:
        """Samples per step (``confirm``)."""
        return self.confirm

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
        return self.period == 1 or row.left == 0 or row.executed >= self.period

    def _arm(self, actions: Tensor) -> Tensor:
        if self.gripper is None:
            return actions
        dims = [d for d in range(actions.shape[-1]) if d != self.gripper]
        return actions[..., dims]

    def similarity(self, plan: Tensor, new: Tensor) -> Tensor:
        """The rule's similarity (or distance) of a plan ``(T, D)`` and a chunk ``(T', D)``, shape ``(1,)``: the
        mean over the first ``window`` shared steps, on the compared dimensions (normalised over all D first,
        then the gripper dropped)."""
        k = min(self.window, plan.shape[0], new.shape[0])
        a, b = plan[:k], new[:k]
        compare = self.compare
        if self.gripper is not None and isinstance(compare.stats, ActionStats):  # the stats cover every dimension
            a, b = compare.stats.normalize(a, self.center), compare.stats.normalize(b, self.center)
            compare = self._raw_compare  # type: ignore[attr-defined]
        sims = compare.similarity(self._arm(a), self._arm(b)).float().cpu()
        return sims[:1] if k == 1 else sims.mean(dim=0, keepdim=True)

    def calibrated(self, first: Tensor, second: Tensor, quantile: float = 0.05) -> AdaptiveChunkingRule:
        """This rule with τ set from the policy's own sampling noise.

        ``first`` and ``second`` are two chunks sampled at each of ``B`` observations, ``(B, H, D)`` each; τ becomes
        the ``quantile`` of their similarities (the 1 − ``quantile`` quantile of their distances for ``l1`` /
        ``l2``), so two samples of the same observation — a static phase — replan with probability ≈ ``quantile``.
        """
        if first.shape != second.shape or first.dim() != 3:
            raise ValueError(f"calibration needs two (B, H, D) sample sets of one shape, got {tuple(first.shape)} "
                             f"and {tuple(second.shape)}")
        if not 0.0 < float(quantile) < 1.0:
            raise ValueError(f"quantile must lie in (0, 1), got {quantile!r}")
        sims = torch.cat([self.similarity(a, b) for a, b in zip(self.trim(first), self.trim(second), strict=True)])
        q = float(quantile) if self.metric == "cos" else 1.0 - float(quantile)
        tau = float(torch.quantile(sims.double(), q))
        return dataclasses.replace(self, tau=min(max(tau, -1.0), 1.0) if self.metric == "cos" else max(tau, 0.0))

    def agrees(self, row: RowState, chunk: Tensor) -> bool:
        """Whether the rule keeps ``row``'s plan given ``chunk`` (``(T, D)``, or ``(1, T, D)``), aligned to the current
        step: what a probe asks. A row without a plan never agrees (it needs a full sample)."""
        plan = row.plan
        if row.fresh or plan is None or plan.shape[0] == 0:
            return False
        new = self.trim(chunk[0] if chunk.dim() == 3 else chunk).to(device=plan.device, dtype=plan.dtype)
        return bool(self.compare.keep(self.similarity(plan, new))[0])

    def request(self, row: RowState | None, expected_delay: int) -> dict[str, Any]:
        """With ``probe``: ``{"probe": Probe(probe, agrees)}`` for the row's call (the sampler asks
        :meth:`agrees` after ``probe`` steps); else nothing."""
        if self.probe is None:
            return {}
        if expected_delay:
            raise ValueError(f"ac: probe={self.probe} needs latency 0; the next call is expected to take "
                             f"{expected_delay} control steps")
        if row is None:  # before the first chunk: nothing to keep
            return {"probe": Probe(self.probe, lambda chunk: False)}
        return {"probe": Probe(self.probe, lambda chunk: self.agrees(row, chunk))}

    def _keep(self, plan: Tensor, new: Tensor) -> tuple[Tensor, int]:
        """Q[:m] ⧺ C'[m:] and m (``keep=None``: m = |Q|, the paper's append)."""
        m = plan.shape[0] if self.keep is None else min(self.keep, plan.shape[0])
        return torch.cat([plan[:m], new[m:]], dim=0), m

    def _gripper_from(self, merged: Tensor, new: Tensor) -> Tensor:
        if self.gripper is None:
            return merged
        n = min(merged.shape[0], new.shape[0])
        merged = merged.clone()
        merged[:n, self.gripper] = new[:n, self.gripper]
        return merged

    def merge(self, row: RowState, new: Tensor, weak: Tensor | None = None) -> Merge:
        row.executed = 0  # actions run since this query (``period``)
        candidates = new if self.sampled else new[None]  # (n, T, D)
        plan = row.plan
        if row.fresh or plan is None or plan.shape[0] == 0:
            row.plan = candidates[0]
            return Merge(replanned=True)
        sims = torch.cat([self.similarity(plan, c) for c in candidates])  # (n,)
        keeps = self.compare.keep(sims)
        nearest = int(torch.argmax(sims) if self.metric == "cos" else torch.argmin(sims))
        if not self.sampled and self.keep is None and self.gripper is None and self.append and self.blend is None:
            if bool(keeps[0]):
                row.plan = torch.cat([plan, new[plan.shape[0] :]], dim=0)
                return Merge(replanned=False, similarity=float(sims[0]), kept=plan.shape[0])
            row.plan = new
            return Merge(replanned=True, similarity=float(sims[0]))
        chosen = candidates[nearest]  # the agreeing sample nearest the plan, or (none agrees) the nearest one
        if bool(keeps.any()):
            if not self.append:  # the plan as it is: it runs down and is replaced when it disagrees or runs out
                row.plan = self._gripper_from(plan, chosen)
                return Merge(replanned=False, similarity=float(sims[nearest]), kept=plan.shape[0])
            if self.blend is not None:  # EMA's merge: every planned action is partly the new chunk's (age 0)
                row.plan = self._gripper_from(ema_merge(plan, chosen, self.blend), chosen)
                return Merge(replanned=False, similarity=float(sims[nearest]))
            merged, m = self._keep(plan, chosen)
            row.plan = self._gripper_from(merged, chosen)  # the arm's kept actions keep their age
            return Merge(replanned=False, similarity=float(sims[nearest]), kept=m)
        row.plan = chosen
        return Merge(replanned=True, similarity=float(sims[nearest]))

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"executor": self.name, "tau": self.tau, "metric": self.metric,
                               "normalized": self.stats is not None}
        if self.chunk is not None:
            out["chunk"] = self.chunk
        defaults = {"center": True, "window": 1, "gripper": None, "keep": None, "confirm": 1, "probe": None,
                    "append": True, "blend": None, "period": 1}
        return {**out, **{k: getattr(self, k) for k, v in defaults.items() if getattr(self, k) != v}}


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
