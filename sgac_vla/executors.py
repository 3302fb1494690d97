"""Chunk executors: who owns the action queue and when to ask the policy for a new chunk.

A *chunk policy* is any callable ``policy(obs) -> Tensor`` returning action chunks of shape ``(B, H, D)``
(``B`` environments, horizon ``H`` actions, ``D`` action dims), or ``(B, N, H, D)`` — ``N`` sampled chunks per
row — for the sampling baseline :class:`BidirectionalDecoding`. An executor turns it into a step policy:

    executor.reset()
    action = executor.step(obs)        # (B, D), once per control step

Every executor keeps per-row state (a batch of ``B`` environments replans independently; ``reset(rows=...)``
restarts some rows) and a per-step :attr:`ChunkExecutor.trace` of :class:`StepTrace` records: whether each row
queried the policy, whether it replaced its plan, and the similarity AC measured.

=============================  =================================================================================
:class:`OpenLoop` ``(h)``        query every ``h`` steps, execute the first ``h`` actions (``h = H/2``: the paper's
                                 OL; ``h = 1``: closed loop, :func:`ClosedLoop`)
:class:`TemporalEnsemble`        query every step, execute the EMA Â_t = λ·Â_{t−1} + (1−λ)·A_t of overlapping plans
:class:`AdaptiveChunking`        query every step; keep the queue while sim(queue[0], new[0]) ≥ τ (appending
                                 new[H−1]), else replace it by the new chunk (the paper's AC)
:class:`BidirectionalDecoding`   BID: pick among ``N`` samples by backward coherence and forward contrast
=============================  =================================================================================
"""

from __future__ import annotations

import inspect
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from sgac_vla.history import rows_mask

__all__ = [
    "ChunkPolicy",
    "StepTrace",
    "ChunkExecutor",
    "OpenLoop",
    "ClosedLoop",
    "TemporalEnsemble",
    "ACRule",
    "AdaptiveChunking",
    "BidirectionalDecoding",
    "DEFAULT_TAU",
    "METRICS",
    "ActionStats",
    "EXECUTORS",
    "executor_defaults",
    "make_executor",
]

ChunkPolicy = Callable[[Any], Tensor]

DEFAULT_TAU: float = 0.97
"""AC's cosine threshold in the paper's closed-loop setting (0.99 in its open-loop setting); the one place it is
written: :class:`ACRule`, :class:`AdaptiveChunking`, the deploy flags and the harness take it from here."""


@dataclass(frozen=True)
class StepTrace:
    """What happened at one control step, per row (all tensors have shape ``(B,)``).

    Attributes:
        step: control steps since the last full reset (0-based).
        queried: the row used a freshly queried chunk this step.
        replanned: the row's queue was replaced by a new plan this step.
        similarity: AC's similarity (or distance) between queue head and new head; NaN where not measured.
    """

    step: int
    queried: Tensor
    replanned: Tensor
    similarity: Tensor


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

    def normalize(self, actions: Tensor) -> Tensor:
        """Map ``(..., D)`` actions into the normalised space."""
        if self.mean is not None and self.std is not None:
            mean, std = self.mean.to(actions), self.std.to(actions)
            return (actions - mean) / std.clamp_min(1e-8)
        assert self.min is not None and self.max is not None
        lo, hi = self.min.to(actions), self.max.to(actions)
        return 2 * (actions - lo) / (hi - lo).clamp_min(1e-8) - 1


def _check_chunk(chunk: Any, rank: int, what: str) -> Tensor:
    if not isinstance(chunk, Tensor):
        raise ValueError(f"{what}: the policy must return a Tensor, got {type(chunk).__name__}")
    if chunk.dim() != rank:
        shape = "(B, H, D)" if rank == 3 else "(B, N, H, D)"
        raise ValueError(f"{what}: the policy returned a chunk of shape {tuple(chunk.shape)}; expected {shape}")
    if not torch.isfinite(chunk).all():
        raise ValueError(f"{what}: the policy returned a chunk with NaN or inf values")
    return chunk


class ChunkExecutor(ABC):
    """Base class: an action queue per row, fed by a chunk policy.

    Args:
        policy: the chunk policy (``obs -> (B, H, D)``; ``(B, N, H, D)`` for BID).
        horizon: expected H; ``None`` takes it from the first chunk. A chunk of another length is an error.
    """

    name: str = "executor"
    chunk_rank: int = 3

    def __init__(self, policy: ChunkPolicy, horizon: int | None = None) -> None:
        if not callable(policy):
            raise TypeError(f"policy must be callable (obs -> chunk), got {type(policy).__name__}")
        if horizon is not None and (not isinstance(horizon, int) or horizon < 1):
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
        self.policy = policy
        self.horizon = horizon
        self.action_dim: int | None = None  # D, from the first chunk since the last full reset
        self.trace: list[StepTrace] = []
        self.num_queries = 0
        self._queue: Tensor | None = None  # (B, L, D) actions not yet executed; L may vary only through resets
        self._fresh: Tensor | None = None  # (B,) bool: row has no plan (start of its episode)
        self._step = 0

    # ------------------------------------------------------------------ lifecycle
    def reset(self, rows: Sequence[int] | Tensor | None = None) -> None:
        """Forget plans of all rows (new episodes), or of ``rows`` only (indices or a ``(B,)`` bool mask)."""
        if rows is None or self._fresh is None:
            self._queue = None
            self._fresh = None
            self.trace.clear()
            self.num_queries = 0
            self._step = 0
            self.action_dim = None
            self._reset_state(None)
            return
        mask = rows_mask(rows, self._fresh.shape[0])
        self._fresh |= mask
        self._reset_state(mask)

    def _reset_state(self, mask: Tensor | None) -> None:
        """Subclass hook for extra per-row state (``mask=None``: everything)."""

    def _query(self, obs: Any) -> Tensor:
        chunk = _check_chunk(self.policy(obs), self.chunk_rank, self.name)
        horizon, dim = chunk.shape[-2], chunk.shape[-1]
        if self.horizon is None:
            self._validate_horizon(horizon)  # before storing it: a rejected chunk leaves H unset
            self.horizon = horizon
        elif horizon != self.horizon:
            raise ValueError(f"{self.name}: chunk horizon {horizon} differs from the expected H={self.horizon}")
        if self.action_dim is None:
            self.action_dim = dim
        elif dim != self.action_dim:
            raise ValueError(
                f"{self.name}: chunk action dimension D={dim} differs from the D={self.action_dim} of the "
                "earlier chunks; call reset() between episodes with different action spaces"
            )
        if self._queue is not None and chunk.shape[0] != self._queue.shape[0]:
            raise ValueError(
                f"{self.name}: batch size changed from {self._queue.shape[0]} to {chunk.shape[0]}; call reset()"
            )
        self.num_queries += 1
        return chunk

    def _validate_horizon(self, horizon: int) -> None:
        """Subclass hook: check parameters that depend on H once it is known."""

    def step(self, obs: Any) -> Tensor:
        """Advance one control step: returns the action to execute now, shape ``(B, D)``."""
        action, queried, replanned, similarity = self._step_impl(obs)
        self.trace.append(
            StepTrace(step=self._step, queried=queried, replanned=replanned, similarity=similarity)
        )
        self._step += 1
        return action

    @abstractmethod
    def _step_impl(self, obs: Any) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Return (action (B, D), queried (B,), replanned (B,), similarity (B,))."""

    @property
    def queue(self) -> Tensor | None:
        """The actions still planned per row, ``(B, L, D)`` (read-only view)."""
        return self._queue

    def describe(self) -> dict[str, Any]:
        """Name and parameters, for result logs."""
        return {"executor": self.name}


class _IntervalExecutor(ChunkExecutor):
    """Shared logic of executors that replan every ``h`` steps per row (OL/CL and BID)."""

    def __init__(self, policy: ChunkPolicy, h: int, horizon: int | None = None) -> None:
        super().__init__(policy, horizon)
        if isinstance(h, bool) or not isinstance(h, int) or h < 1:
            raise ValueError(f"h (actions executed per chunk) must be an int >= 1, got {h!r}")
        if horizon is not None and h > horizon:
            raise ValueError(f"h={h} must lie in [1, H={horizon}]")
        self.h = h
        self._left: Tensor | None = None  # (B,) actions left before the next query

    def _validate_horizon(self, horizon: int) -> None:
        if self.h > horizon:
            raise ValueError(f"h={self.h} must lie in [1, H={horizon}]")

    def _reset_state(self, mask: Tensor | None) -> None:
        if mask is None:
            self._left = None
        elif self._left is not None:
            self._left[mask] = 0

    def _select(self, chunk: Tensor, need: Tensor, obs: Any) -> Tensor:
        """The plan (B, H, D) to adopt for rows in ``need`` (rows outside may be arbitrary)."""
        return chunk

    def _step_impl(self, obs: Any) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        need = (
            torch.ones(1, dtype=torch.bool)
            if self._left is None
            else (self._left <= 0) | (self._fresh if self._fresh is not None else False)
        )
        if bool(need.any()):
            chunk = self._query(obs)
            batch = chunk.shape[0]
            if self._left is None:
                need = torch.ones(batch, dtype=torch.bool)
                self._left = torch.zeros(batch, dtype=torch.long)
            plan = self._select(chunk, need, obs)
            if self._queue is None:
                self._queue = plan[:, : self.h].clone()
            else:
                sel = need.to(plan.device)
                self._queue = torch.where(sel.view(-1, 1, 1), plan[:, : self.h], self._queue)
            self._left[need] = self.h
        else:
            need = torch.zeros_like(self._left, dtype=torch.bool)
        assert self._queue is not None and self._left is not None
        batch = self._queue.shape[0]
        pos = (self.h - self._left).clamp(0, self.h - 1).to(self._queue.device)
        action = self._queue[torch.arange(batch, device=self._queue.device), pos]
        self._left -= 1
        self._fresh = torch.zeros(batch, dtype=torch.bool)
        nan = torch.full((batch,), math.nan)
        return action, need.clone(), need.clone(), nan



class OpenLoop(_IntervalExecutor):
    """Open-loop chunking: query every ``h`` steps and execute the first ``h`` actions of each chunk.

    Args:
        policy: chunk policy, ``obs -> (B, H, D)``.
        h: actions executed per chunk, ``1 ≤ h ≤ H`` (``H/2`` is the paper's OL, ``1`` is closed loop).
        horizon: expected chunk length H (optional; checked against every chunk).
    """

    name = "ol"

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "h": self.h}


class ClosedLoop(OpenLoop):
    """Closed-loop control: replan every step and execute only the first action (``OpenLoop(h=1)``)."""

    name = "cl"

    def __init__(self, policy: ChunkPolicy, horizon: int | None = None) -> None:
        super().__init__(policy, h=1, horizon=horizon)

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name}


class TemporalEnsemble(ChunkExecutor):
    """EMA temporal ensembling: query every step, blend the overlapping plans, execute the blend's head.

    With the previous (ensembled, shifted by one step) plan Â_{t−1} and the new chunk A_t:
    Â_t[:H−1] = λ·Â_{t−1}[1:] + (1 − λ)·A_t[:H−1],  Â_t[H−1] = A_t[H−1]; the action is Â_t[0].

    Args:
        policy: chunk policy, ``obs -> (B, H, D)``.
        lam: λ ∈ [0, 1], the weight of the old plan (0.5 in the paper; 0 = closed loop).
    """

    name = "ema"

    def __init__(self, policy: ChunkPolicy, lam: float = 0.5, horizon: int | None = None) -> None:
        super().__init__(policy, horizon)
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not (0.0 <= float(lam) <= 1.0):
            raise ValueError(f"lam (EMA weight of the old plan) must lie in [0, 1], got {lam!r}")
        self.lam = float(lam)

    def _step_impl(self, obs: Any) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        chunk = self._query(obs)
        batch = chunk.shape[0]
        plan = chunk.clone()
        if self._queue is not None:
            assert self._fresh is not None
            old = self._queue  # (B, H-1, D)
            blended = self.lam * old + (1 - self.lam) * chunk[:, :-1]
            keep = (~self._fresh).to(chunk.device).view(-1, 1, 1)
            plan[:, :-1] = torch.where(keep, blended, chunk[:, :-1])
            replanned = self._fresh.clone()
        else:
            replanned = torch.ones(batch, dtype=torch.bool)
        action = plan[:, 0]
        self._queue = plan[:, 1:]
        self._fresh = torch.zeros(batch, dtype=torch.bool)
        return action, torch.ones(batch, dtype=torch.bool), replanned, torch.full((batch,), math.nan)

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "lam": self.lam}


Metric = Literal["cos", "l1", "l2"]
METRICS: tuple[str, ...] = ("cos", "l1", "l2")


@dataclass(frozen=True)
class ACRule:
    """AC's keep-or-replace decision, shared by :class:`AdaptiveChunking` and the async client's merge.

    With q the planned action and n the new chunk's action for the same control step, both ``(B, D)``:
    ``cos`` keeps the plan where cos(q, n) ≥ τ; ``l1`` / ``l2`` keep it where the mean absolute / Euclidean
    distance is ≤ τ. ``tau=math.inf`` with ``cos`` never keeps (exactly closed loop).

    Args:
        tau: threshold τ: for ``cos`` in [−1, 1] or ±inf, for ``l1``/``l2`` a distance ≥ 0.
        metric: ``"cos"``, ``"l1"`` or ``"l2"``.
        stats: compare in a normalised action space (:class:`ActionStats` or a stats mapping) instead of raw.
    """

    tau: float = DEFAULT_TAU
    metric: Metric = "cos"
    stats: ActionStats | Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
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
            a, b = self.stats.normalize(a), self.stats.normalize(b)
        if self.metric == "cos":
            return torch.nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-8)
        if self.metric == "l1":
            return (a - b).abs().mean(dim=-1)
        return torch.linalg.vector_norm(a - b, dim=-1)

    def keep(self, similarity: Tensor) -> Tensor:
        """Where the plan is kept, given :meth:`similarity`'s values (same shape, bool)."""
        return similarity >= self.tau if self.metric == "cos" else similarity <= self.tau


class AdaptiveChunking(ChunkExecutor):
    """Adaptive chunking (AC): query every step, keep the plan while it still agrees with the new one.

    Per row, with the queue head q = queue[0] (the action about to run) and the new chunk's head n = new[0]:

    * ``cos``: keep if cos(q, n) ≥ τ;  ``l1`` / ``l2``: keep if ‖q − n‖ ≤ τ (mean absolute / Euclidean);
    * keep → append new[H−1] to the queue (its length stays H), execute q;
    * otherwise → replace the queue with the new chunk and execute new[0].

    Args:
        policy: chunk policy, ``obs -> (B, H, D)``.
        tau: threshold τ. For ``cos`` in [−1, 1] (0.97 closed-loop setting, 0.99 open-loop setting), or
            ``math.inf`` to always replan (exactly closed loop); for ``l1``/``l2`` a distance ≥ 0 (0.1 in the paper).
        metric: ``"cos"`` (default), ``"l1"`` or ``"l2"``.
        stats: compare in a normalised action space (:class:`ActionStats` or a stats mapping) instead of raw.
        chunk: use only the first ``chunk`` actions of every predicted chunk (e.g. the ``n_action_steps`` a
            policy was trained to execute), so H = ``chunk`` for everything the executor does; ``None``: all H.
            A policy returning fewer actions is an error.
    """

    name = "ac"

    def __init__(
        self,
        policy: ChunkPolicy,
        tau: float = DEFAULT_TAU,
        metric: Metric = "cos",
        stats: ActionStats | Mapping[str, Any] | None = None,
        chunk: int | None = None,
        horizon: int | None = None,
    ) -> None:
        if chunk is not None:
            if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
                raise ValueError(f"chunk (actions of each chunk AC uses) must be an int >= 1 or None, got {chunk!r}")
            if horizon is not None and chunk > horizon:
                raise ValueError(f"chunk={chunk} must lie in [1, H={horizon}]")
            policy, horizon = _FirstActions(policy, chunk), None if horizon is None else chunk
        super().__init__(policy, horizon)
        self.chunk = chunk
        self.rule = ACRule(tau=tau, metric=metric, stats=stats)

    @property
    def tau(self) -> float:
        """The threshold τ (see :class:`ACRule`)."""
        return self.rule.tau

    @property
    def metric(self) -> Metric:
        """``"cos"``, ``"l1"`` or ``"l2"``."""
        return self.rule.metric

    @property
    def stats(self) -> ActionStats | None:
        """The normalisation the comparison uses, or ``None`` (raw actions)."""
        return self.rule.stats  # type: ignore[return-value]

    def similarity(self, a: Tensor, b: Tensor) -> Tensor:
        """:meth:`ACRule.similarity`: ``(B, D)`` × ``(B, D)`` → ``(B,)``."""
        return self.rule.similarity(a, b)

    def _step_impl(self, obs: Any) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        new = self._query(obs)
        batch = new.shape[0]
        if self._queue is None:
            plan = new
            replace = torch.ones(batch, dtype=torch.bool)
            sim = torch.full((batch,), math.nan)
        else:
            assert self._fresh is not None
            head = self._queue[:, 0]
            sim = self.rule.similarity(head, new[:, 0]).float().cpu()
            replace = ~self.rule.keep(sim) | self._fresh
            kept = torch.cat([self._queue, new[:, -1:]], dim=1)  # (B, H, D)
            plan = torch.where(replace.to(new.device).view(-1, 1, 1), new, kept)
            sim = torch.where(self._fresh, torch.full_like(sim, math.nan), sim)
        action = plan[:, 0]
        self._queue = plan[:, 1:]
        self._fresh = torch.zeros(batch, dtype=torch.bool)
        return action, torch.ones(batch, dtype=torch.bool), replace, sim

    def describe(self) -> dict[str, Any]:
        out = {"executor": self.name, "tau": self.tau, "metric": self.metric, "normalized": self.stats is not None}
        return out if self.chunk is None else {**out, "chunk": self.chunk}


class _FirstActions:
    """``policy`` with each ``(B, H, D)`` chunk cut to its first ``n`` actions (AC's ``chunk``)."""

    def __init__(self, policy: ChunkPolicy, n: int) -> None:
        self.policy = policy
        self.n = n

    def __call__(self, obs: Any) -> Any:
        chunk = self.policy(obs)
        if not (isinstance(chunk, Tensor) and chunk.dim() == 3):
            return chunk  # the executor's check names what is wrong with it
        if chunk.shape[1] < self.n:
            raise ValueError(f"ac: chunk={self.n} must lie in [1, H={chunk.shape[1]}] (the policy's chunk length)")
        return chunk[:, : self.n]


def _pairwise_chunk_distance(a: Tensor, b: Tensor) -> Tensor:
    """Mean over time of the L2 distance over action dims: (B, N, T, D) × (B, M, T, D) → (B, N, M)."""
    diff = a.unsqueeze(2) - b.unsqueeze(1)  # (B, N, M, T, D)
    return torch.linalg.vector_norm(diff, dim=-1).mean(dim=-1)


class BidirectionalDecoding(_IntervalExecutor):
    """BID (Liu et al.): choose one of ``N`` sampled chunks, then execute it like :class:`OpenLoop` ``(h)``.

    At each query, with candidates C (B, N, H, D) from ``policy`` and the previous selection's unexecuted tail
    ``prior = sel[h:]`` (length H − h):

    1. *backward coherence*: d_b(n) = Σ_i ω_i‖C_n[i] − prior[i]‖ over the overlap, ω_i = βⁱ / Σβⁱ; keep the
       ``N // num_modes`` candidates with the smallest d_b (all of them when there is no prior yet);
    2. *forward contrast*: d_pos(n) = mean distance of C_n to its ``N // 2`` nearest other strong samples;
       with a weak policy, d_neg(n) = mean distance to its ``M // 2`` nearest weak samples (else 0);
    3. pick the kept candidate with the smallest d_b + d_pos − d_neg (chunk distance: L2 over D, mean over time).

    Args:
        policy: sampling chunk policy, ``obs -> (B, N, H, D)``.
        h: actions executed per selection (``1 ≤ h ≤ H``); 8 for H = 16 in the paper.
        num_samples: N expected from ``policy`` (15 in the paper).
        num_modes: candidates kept after backward coherence: ``N // num_modes`` (3 in the paper).
        beta: decay β of the coherence weights (0.99).
        weak: optional weak sampling policy, ``obs -> (B, M, H, D)``.
    """

    name = "bid"
    chunk_rank = 4

    def __init__(
        self,
        policy: ChunkPolicy,
        h: int = 8,
        num_samples: int = 15,
        num_modes: int = 3,
        beta: float = 0.99,
        weak: ChunkPolicy | None = None,
        horizon: int | None = None,
    ) -> None:
        super().__init__(policy, h, horizon)
        if not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}")
        if not isinstance(num_modes, int) or not (1 <= num_modes <= num_samples):
            raise ValueError(f"num_modes must be an int in [1, num_samples={num_samples}], got {num_modes!r}")
        if not (0.0 < float(beta) <= 1.0):
            raise ValueError(f"beta must lie in (0, 1], got {beta!r}")
        if weak is not None and not callable(weak):
            raise TypeError(f"weak must be a chunk policy (callable), got {type(weak).__name__}")
        self.num_samples = num_samples
        self.num_modes = num_modes
        self.beta = float(beta)
        self.weak = weak
        self._prior: Tensor | None = None  # (B, H - h, D) unexecuted tail of the last selection
        self._has_prior: Tensor | None = None  # (B,)

    def _reset_state(self, mask: Tensor | None) -> None:
        super()._reset_state(mask)
        if mask is None:
            self._prior = None
            self._has_prior = None
        elif self._has_prior is not None:
            self._has_prior[mask] = False

    def select(self, candidates: Tensor, prior: Tensor | None, weak: Tensor | None = None) -> Tensor:
        """Indices ``(B,)`` of the chosen candidates.

        Args:
            candidates: (B, N, H, D) strong samples.
            prior: (B, T, D) the previous plan's tail aligned with candidates[:, :, :T], or ``None``.
            weak: (B, M, H, D) weak samples, or ``None``.
        """
        batch, n = candidates.shape[:2]
        score = torch.zeros(batch, n, dtype=candidates.dtype, device=candidates.device)
        if prior is not None and prior.shape[1] > 0:
            overlap = prior.shape[1]
            weights = self.beta ** torch.arange(overlap, dtype=candidates.dtype, device=candidates.device)
            weights = weights / weights.sum()
            dist = torch.linalg.vector_norm(candidates[:, :, :overlap] - prior.unsqueeze(1), dim=-1)  # (B, N, T)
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

    def _select(self, chunk: Tensor, need: Tensor, obs: Any) -> Tensor:
        if chunk.shape[1] != self.num_samples:
            raise ValueError(f"bid: the policy returned {chunk.shape[1]} samples per row, expected {self.num_samples}")
        weak = None
        if self.weak is not None:
            weak = _check_chunk(self.weak(obs), 4, "bid (weak policy)")
            if weak.shape[0] != chunk.shape[0] or weak.shape[2:] != chunk.shape[2:]:
                raise ValueError(
                    f"bid: weak samples {tuple(weak.shape)} do not match strong samples {tuple(chunk.shape)}"
                )
        batch = chunk.shape[0]
        if self._has_prior is None:
            self._has_prior = torch.zeros(batch, dtype=torch.bool)
        prior = self._prior
        idx_all = self.select(chunk, prior, weak)
        if prior is not None and not bool(self._has_prior.all()):
            idx_free = self.select(chunk, None, weak)
            idx_all = torch.where(self._has_prior.to(idx_all.device), idx_all, idx_free)
        chosen = chunk[torch.arange(batch, device=chunk.device), idx_all]  # (B, H, D)
        tail = chosen[:, self.h :]
        if self._prior is None or tail.shape[1] != self._prior.shape[1]:
            self._prior = tail.clone()
        else:
            self._prior = torch.where(need.to(tail.device).view(-1, 1, 1), tail, self._prior)
        self._has_prior = self._has_prior | need
        return chosen

    def describe(self) -> dict[str, Any]:
        return {
            "executor": self.name,
            "h": self.h,
            "num_samples": self.num_samples,
            "num_modes": self.num_modes,
            "beta": self.beta,
            "weak": self.weak is not None,
        }


EXECUTORS: dict[str, type[ChunkExecutor]] = {
    cls.name: cls for cls in (OpenLoop, ClosedLoop, TemporalEnsemble, AdaptiveChunking, BidirectionalDecoding)
}
"""Executors by short name; the key is each class's ``name`` (what ``describe()`` and traces report)."""

_RUNTIME_PARAMS = ("policy", "horizon", "weak")


def executor_defaults(name: str) -> dict[str, Any]:
    """The parameters of executor ``name`` and their defaults (``inspect.Parameter.empty``: required).

    Read off the class's signature, so each default (e.g. ``tau``) is written only there. Runtime arguments
    (``policy``, ``horizon``, BID's ``weak`` policy) are not parameters.

    Raises:
        ValueError: unknown ``name``.
    """
    if name not in EXECUTORS:
        raise ValueError(f"unknown executor {name!r}; registered: {sorted(EXECUTORS)}")
    signature = inspect.signature(EXECUTORS[name].__init__)
    return {
        key: param.default
        for key, param in signature.parameters.items()
        if key != "self" and key not in _RUNTIME_PARAMS
    }


def make_executor(name: str, policy: ChunkPolicy, **params: Any) -> ChunkExecutor:
    """Build an executor by short name (``ol``, ``cl``, ``ema``, ``ac``, ``bid``) with its parameters.

    Raises:
        ValueError: unknown ``name``, a parameter it does not take, a missing required one, or a bad value.
    """
    known = executor_defaults(name)
    unknown = sorted(set(params) - set(known) - set(_RUNTIME_PARAMS))
    if unknown:
        raise ValueError(f"executor {name!r} has no parameter {unknown}; its parameters: {sorted(known)}")
    missing = sorted(k for k, v in known.items() if v is inspect.Parameter.empty and k not in params)
    if missing:
        raise ValueError(f"executor {name!r} needs {missing}")
    return EXECUTORS[name](policy, **params)
