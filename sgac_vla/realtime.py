"""Real-time execution: the world keeps moving while the policy computes a chunk.

Control runs at a fixed period Δ (50 ms: 20 Hz). Every policy call has a latency L (:class:`Latency`) and spans
k = ⌈L / Δ⌉ control steps. :class:`RealtimeExecutor` runs any chunk executor (OL, CL, EMA, AC, BID; guided or
not: guidance lives in the chunk policy) under that latency, independently per row of a batch:

1. A call started at control step t sees the observation of step t.
2. While it runs (steps t … t+k−1) the row executes what its plan still holds, one action per step; when the plan
   is empty it runs the *idle* action ``idle(last_action)`` (default: the last executed action again).
3. The chunk arrives at step t+k. Its first k actions were planned for steps t … t+k−1, which have passed: they
   are stale and dropped (as LeRobot's async inference aligns chunks). The rest, C' = C[k:] (H − k actions,
   C'[0] planned for step t+k), is merged into the row's plan by the executor's own rule, and the step's action
   comes from the merged plan.
4. One call is in flight per row at a time. A row starts a call when its executor would query now (every step for
   CL / EMA / AC, and for OL / BID with ``h = 1``; when its ``h`` actions are spent for OL / BID) and none is in
   flight, so every-step executors start the next call at the step the previous one arrives (the policy never
   idles), while OL runs its ``h`` actions and then waits k steps for the next chunk.
   ``prefetch=True`` (OL / BID with ``h > 1``, as LeRobot's async client asks when its queue runs low) starts
   the next call as soon as the plan holds no more than k̂ actions, k̂ the expected delay (the fixed k, or the
   largest measured so far): the chunk then arrives as the plan runs out, the row never idles after its first chunk,
   and each chunk contributes its actions k … k+h−1 (its first k ran from the previous chunk meanwhile).

Merge rules, on the aligned chunk C' and the row's plan Q (Q[0] is the action planned for the current step):

=========  ========================================================================================================
``ol/cl``  Q ← C'[:h] (OL executes up to ``h`` fresh actions per chunk, fewer when k + h > H; CL: h = 1)
``ema``    Q ← C' with its first min(|Q|, |C'|) actions blended: λ·Q + (1 − λ)·C' (C' alone when Q is empty)
``ac``     ACRule on (Q[0], C'[0]): keep → Q extended by C'[|Q|:]; otherwise (or Q empty) Q ← C'
``bid``    the candidates C'ₙ are scored by :meth:`~sgac_vla.executors.BidirectionalDecoding.select` against the
           previous selection advanced by the time elapsed since it arrived (its prior); Q ← selection[:h]
=========  ========================================================================================================

``rtc=True`` (real-time chunking, Black et al. 2025, as LeRobot ships it for π0 / π0.5 / SmolVLA) runs an
:class:`~sgac_vla.executors.OpenLoop` ``(h)`` executor differently: the row starts its next call once it has run
``h`` actions of its current chunk and keeps running that chunk while the call is in flight (no idle steps while
it lasts); the call gets ``inference_delay=k`` (the fixed k, or the largest measured so far) and
``prev_chunk_left_over`` = the row's remaining plan ``(1, T, D)`` (``None`` before its first chunk) as keyword
arguments, so the policy inpaints the new chunk's first k actions onto what runs meanwhile; on arrival
Q ← C' (all H − k actions). One row per executor (the batched harness gives each environment its own).

With k = 0 each rule is exactly the executor's own step (``tests/test_realtime.py`` checks it bit for bit against
:meth:`~sgac_vla.executors.ChunkExecutor.step`), and a fixed latency of 0 ms simply delegates to the executor.

Invariants: apart from the idle action, an action of a chunk is never executed at a step other than the one it
was planned for (stale ones are dropped, and a plan only advances with time); each row's schedule depends on its
own calls alone (rows that start a call at the same step share one batched call and, measured, its latency), so
rows reset at different times (batched evaluation) do not interact; a row's in-flight call is dropped when the row
is reset (its chunk belongs to the old episode). A call with k ≥ H (every action stale) raises ``ValueError``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from sgac_vla.executors import (
    AdaptiveChunking,
    BidirectionalDecoding,
    ChunkExecutor,
    OpenLoop,
    StepTrace,
    TemporalEnsemble,
)

__all__ = [
    "CONTROL_PERIOD_MS",
    "LATENCY_MODELS",
    "CallRecord",
    "Latency",
    "RealtimeExecutor",
    "delay_steps",
]

CONTROL_PERIOD_MS: float = 50.0
"""One control step at 20 Hz, milliseconds."""

LatencyModel = Literal["fixed", "measured"]
LATENCY_MODELS: tuple[str, ...] = ("fixed", "measured")

IdleRule = Callable[[Tensor | None], Tensor]


def delay_steps(latency_ms: float, period_ms: float = CONTROL_PERIOD_MS) -> int:
    """k = ⌈L / Δ⌉: control steps a call of ``latency_ms`` spans (0 for L = 0; 100 ms → 2 at 20 Hz).

    A ratio within 1e-9 of an integer counts as that integer, so 100 / 50 is 2 whatever the rounding.
    """
    ok = isinstance(latency_ms, (int, float)) and not isinstance(latency_ms, bool)
    if not (ok and math.isfinite(latency_ms) and latency_ms >= 0):
        raise ValueError(f"latency must be a finite number of milliseconds >= 0, got {latency_ms!r}")
    ratio = float(latency_ms) / float(period_ms)
    nearest = round(ratio)
    return int(nearest) if abs(ratio - nearest) < 1e-9 else math.ceil(ratio)


@dataclass(frozen=True)
class Latency:
    """How long each policy call takes, in simulated time.

    Attributes:
        ms: the fixed latency L of every call, milliseconds (``model="fixed"``; finite, >= 0).
        model: ``"fixed"`` (deterministic: L = ``ms`` for every call, so results reproduce) or ``"measured"``
            (L = the call's measured wall time, synchronised on CUDA; ``ms`` is then unused).
        period_ms: the control period Δ (50 ms at 20 Hz).
    """

    ms: float = 0.0
    model: LatencyModel = "fixed"
    period_ms: float = CONTROL_PERIOD_MS

    def __post_init__(self) -> None:
        if self.model not in LATENCY_MODELS:
            raise ValueError(f"latency model must be 'fixed' or 'measured', got {self.model!r}")
        ms = self.ms
        if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms) or ms < 0:
            raise ValueError(f"latency ms must be a finite number >= 0, got {ms!r}")
        period = self.period_ms
        if isinstance(period, bool) or not isinstance(period, (int, float)) or not math.isfinite(period) or period <= 0:
            raise ValueError(f"period_ms must be a finite number > 0, got {period!r}")
        object.__setattr__(self, "ms", float(ms))
        object.__setattr__(self, "period_ms", float(period))

    @property
    def is_zero(self) -> bool:
        """Every call takes no time (fixed 0 ms): execution is exactly the executor's own."""
        return self.model == "fixed" and self.ms == 0.0

    def call_ms(self, measured_ms: float) -> float:
        """L of a call whose wall time was ``measured_ms``."""
        return self.ms if self.model == "fixed" else float(measured_ms)

    def steps(self, latency_ms: float) -> int:
        """k for a call of ``latency_ms`` (see :func:`delay_steps`)."""
        return delay_steps(latency_ms, self.period_ms)

    def describe(self) -> dict[str, Any]:
        """JSON-friendly settings."""
        if self.model == "measured":
            return {"model": "measured", "period_ms": self.period_ms}
        steps = self.steps(self.ms)
        return {"model": "fixed", "latency_ms": self.ms, "delay_steps": steps, "period_ms": self.period_ms}


@dataclass(frozen=True)
class CallRecord:
    """One policy call under latency.

    Attributes:
        step: the control step it started at (it saw that step's observation).
        rows: the rows it served.
        latency_ms: its latency L (fixed, or measured).
        delay_steps: k = ⌈L / Δ⌉: it arrived at ``step + delay_steps``.
        measured_ms: its wall time here.
    """

    step: int
    rows: tuple[int, ...]
    latency_ms: float
    delay_steps: int
    measured_ms: float


@dataclass
class _Pending:
    chunk: Tensor  # (H, D), or (N, H, D) for BID
    weak: Tensor | None  # (M, H, D) for BID's weak samples
    arrive: int  # global step the chunk arrives at
    k: int  # stale actions to drop


@dataclass
class _Row:
    plan: Tensor | None = None  # (T, D): plan[0] is the action for the current step
    selection: Tensor | None = None  # BID: the last selection, advanced with time (its prior)
    last: Tensor | None = None  # (D,) the last executed action
    pending: _Pending | None = None
    fresh: bool = True  # no chunk merged since the row's reset
    idle_steps: int = 0
    executed: int = 0  # actions run from the current chunk (RTC's schedule)


@dataclass
class _Merge:
    replanned: bool
    similarity: float = math.nan


class RealtimeExecutor:
    """Runs ``executor`` under a per-call latency (see the module docstring for the semantics).

    A drop-in for the executor in a control loop: ``step(obs) -> (B, D)`` once per control step,
    ``reset(rows=None)``, and the same bookkeeping (:attr:`trace` of :class:`~sgac_vla.executors.StepTrace`,
    :attr:`num_queries`), plus :attr:`calls` (one :class:`CallRecord` per policy call) and :attr:`idle_steps`.

    Args:
        executor: the executor whose chunk policy (and BID's weak policy) is called and whose rule merges chunks
            (:class:`~sgac_vla.executors.OpenLoop` / ``ClosedLoop``, ``TemporalEnsemble``, ``AdaptiveChunking``,
            ``BidirectionalDecoding``).
        latency: the latency model (fixed 0 ms: every call delegates to ``executor.step``, bit-identical).
        idle: the action a row runs when its plan is empty while a call is in flight: ``idle(last)`` with
            ``last`` the row's last executed action ``(D,)``, or ``None`` before its first one; returns ``(D,)``.
            Default: repeat the last action (zeros before the first). For delta (velocity-like) actions,
            "stand still" is ``idle`` returning zero motion.
        force_general: run the latency code path even for a fixed 0 ms (tests compare it with the executor).
        rtc: real-time chunking on an ``OpenLoop(h)`` executor (see the module docstring); its chunk policy must
            take the keyword arguments ``inference_delay`` and ``prev_chunk_left_over``.
        measure: for ``model="measured"``, returns the wall time (ms) of the call just made, when the chunk was
            computed elsewhere (a batched call); default: the time the chunk policy took here.
        prefetch: OL / BID (``h > 1``): start the next call when the plan holds at most the expected delay's
            worth of actions, instead of when it is empty (see the module docstring).

    Re-entrant: when the chunk policy raises (e.g. a batched runner's "chunk not computed yet" signal), nothing
    but the arrivals of this step has happened, and calling :meth:`step` again for the same step resumes it.

    Raises:
        TypeError: an executor type without a latency rule.
    """

    def __init__(
        self,
        executor: ChunkExecutor,
        latency: Latency,
        idle: IdleRule | None = None,
        force_general: bool = False,
        rtc: bool = False,
        measure: Callable[[], float] | None = None,
        prefetch: bool = False,
    ) -> None:
        if not isinstance(executor, (OpenLoop, TemporalEnsemble, AdaptiveChunking, BidirectionalDecoding)):
            raise TypeError(f"RealtimeExecutor has no latency rule for {type(executor).__name__}")
        if not isinstance(latency, Latency):
            raise TypeError(f"latency must be a Latency, got {type(latency).__name__}")
        if idle is not None and not callable(idle):
            raise TypeError(f"idle must be callable (last action -> action), got {type(idle).__name__}")
        if rtc and (type(executor) is not OpenLoop):
            raise TypeError(f"rtc=True runs an OpenLoop(h) executor's chunks, got {type(executor).__name__}")
        if prefetch and (rtc or not isinstance(executor, (OpenLoop, BidirectionalDecoding)) or executor.h < 2):
            h = getattr(executor, "h", None)
            what = "rtc" if rtc else type(executor).__name__ + ("" if h is None else f"(h={h})")
            raise TypeError(
                "prefetch=True asks early for an OpenLoop / BidirectionalDecoding executor with h > 1 (the others "
                f"ask every step; rtc has its own schedule), got {what}"
            )
        self.executor = executor
        self.latency = latency
        self.idle = idle
        self.rtc = rtc
        self.measure = measure
        self.prefetch = bool(prefetch)
        self.name = "rtc" if rtc else executor.name
        self._delegate = latency.is_zero and not force_general and not rtc
        self.calls: list[CallRecord] = []
        self._trace: list[StepTrace] = []
        self._rows: list[_Row] | None = None
        self._like: Tensor | None = None  # an action of the first chunk (device, dtype, D) for the default idle
        self._step = 0
        self._arrived: tuple[int, dict[int, _Merge]] = (-1, {})  # (step, merges) of the arrivals handled

    # ------------------------------------------------------------------ bookkeeping
    @property
    def trace(self) -> list[StepTrace]:
        """Per control step: which rows merged a fresh chunk (``queried``), replaced their plan (``replanned``)
        and AC's similarity (NaN where not measured)."""
        return self.executor.trace if self._delegate else self._trace

    @property
    def num_queries(self) -> int:
        """Policy calls since the last full reset (the executor's count)."""
        return self.executor.num_queries

    @property
    def horizon(self) -> int | None:
        """The chunk length H (known after the first call, or given to the executor)."""
        return self.executor.horizon

    @property
    def idle_steps(self) -> list[int]:
        """Per row, the control steps it ran the idle action since its reset."""
        return [row.idle_steps for row in self._rows or []]

    def plan(self, row: int = 0) -> Tensor | None:
        """The actions row ``row`` has planned from the current step on, ``(T, D)`` (``None``: none yet)."""
        if self._delegate:
            queue = self.executor.queue
            return None if queue is None else queue[row]
        return None if self._rows is None else self._rows[row].plan

    def describe(self) -> dict[str, Any]:
        """The executor's description plus the latency model."""
        out = {**self.executor.describe(), "realtime": self.latency.describe()}
        if self.prefetch:
            out["realtime"] = {**out["realtime"], "prefetch": True}
        return {**out, "executor": "rtc"} if self.rtc else out

    def reset(self, rows: Sequence[int] | Tensor | None = None) -> None:
        """Forget the plans and in-flight calls of all rows (new episodes), or of ``rows`` only (indices or a
        ``(B,)`` bool mask)."""
        if self._delegate or rows is None or self._rows is None:
            self.executor.reset(rows)
        if rows is None or self._rows is None:
            self.calls.clear()
            self._trace.clear()
            self._rows = None
            self._like = None
            self._step = 0
            self._arrived = (-1, {})
            return
        index = torch.as_tensor(rows)
        if index.dtype == torch.bool:
            if index.shape != (len(self._rows),):
                raise ValueError(f"row mask has shape {tuple(index.shape)}, expected ({len(self._rows)},)")
            index = index.nonzero().flatten()
        elif index.is_floating_point() or index.is_complex():
            raise ValueError(f"rows must be integer row indices or a bool mask, got {rows!r}")
        for r in index.long().flatten().tolist():
            if not 0 <= r < len(self._rows):
                raise ValueError(f"row {r} out of range for batch size {len(self._rows)}")
            self._rows[r] = _Row()

    # ------------------------------------------------------------------ stepping
    def step(self, obs: Any) -> Tensor:
        """Advance one control step: the action to execute now, ``(B, D)``."""
        if self._delegate:
            return self.executor.step(obs)
        if self._arrived[0] != self._step:
            self._arrived = (self._step, {})
        merges = self._arrived[1]  # kept if the call below raises and the step is repeated
        rows = self._rows
        if rows is not None:  # 1. the chunks arriving now
            for r, row in enumerate(rows):
                if row.pending is not None and row.pending.arrive == self._step:
                    merges[r] = self._merge(row, row.pending)
                    row.pending = None
        need = None if rows is None else [row.pending is None and self._wants(row) for row in rows]
        if need is None or any(need):  # 2. new calls, for the rows that want a chunk and have none in flight
            chunk, weak, measured_ms = self._call(obs, self._rtc_request(rows))
            if rows is None:
                rows = self._rows = [_Row() for _ in range(chunk.shape[0])]
                self._rtc_request(rows)  # RTC: one row
                need = [True] * len(rows)
                self._like = chunk.reshape(-1, chunk.shape[-1])[0]
            latency_ms = self.latency.call_ms(measured_ms)
            k = self.latency.steps(latency_ms)
            self._check_delay(k, chunk.shape[-2], latency_ms)
            starters = tuple(r for r in range(len(rows)) if need[r])
            self.calls.append(CallRecord(self._step, starters, latency_ms, k, measured_ms))
            for r in starters:
                pending = _Pending(chunk[r], None if weak is None else weak[r], self._step + k, k)
                if k == 0:
                    merges[r] = self._merge(rows[r], pending)
                else:
                    rows[r].pending = pending
        actions = [self._pop(row) for row in rows]  # 3. this step's actions
        batch = range(len(rows))
        self._trace.append(
            StepTrace(
                step=self._step,
                queried=torch.tensor([r in merges for r in batch], dtype=torch.bool),
                replanned=torch.tensor([r in merges and merges[r].replanned for r in batch], dtype=torch.bool),
                similarity=torch.tensor([merges[r].similarity if r in merges else math.nan for r in batch]),
            )
        )
        self._step += 1
        return torch.stack(actions, dim=0)

    def _wants(self, row: _Row) -> bool:
        """Whether the row's executor would query at this step."""
        ex = self.executor
        if self.rtc:  # after h actions of the current chunk (or when it is used up)
            assert isinstance(ex, OpenLoop)
            return row.fresh or row.plan is None or row.plan.shape[0] == 0 or row.executed >= ex.h
        if isinstance(ex, (OpenLoop, BidirectionalDecoding)) and ex.h > 1:  # OL and BID: when h actions are spent
            left = 0 if row.fresh or row.plan is None else row.plan.shape[0]
            return left <= (self._expected_delay() if self.prefetch else 0)  # prefetch: when they soon will be
        return True  # CL (one action per chunk), EMA and AC query every step

    def _expected_delay(self) -> int:
        """k̂, the delay the next call is expected to have: the fixed k, or under the measured model the largest k
        measured so far (0 before any call)."""
        if self.latency.model == "fixed":
            return self.latency.steps(self.latency.ms)
        return max((c.delay_steps for c in self.calls), default=0)

    def _check_delay(self, k: int, horizon: int, latency_ms: float) -> None:
        if k >= horizon:
            raise ValueError(
                f"{self.name}: a call of {latency_ms:g} ms spans k={k} control steps of "
                f"{self.latency.period_ms:g} ms, so all H={horizon} actions of its chunk would be stale (k must be < H)"
            )

    def _rtc_request(self, rows: list[_Row] | None) -> dict[str, Any] | None:
        """RTC's keyword arguments for the next call: the expected delay and the row's remaining plan."""
        if not self.rtc:
            return None
        if rows is not None and len(rows) != 1:
            raise ValueError(f"rtc runs one row per executor, got a batch of {len(rows)}")
        k = self._expected_delay()
        row = None if rows is None else rows[0]
        left = None if row is None or row.fresh or row.plan is None or row.plan.shape[0] == 0 else row.plan
        return {"inference_delay": k, "prev_chunk_left_over": None if left is None else left[None]}

    def _call(self, obs: Any, request: dict[str, Any] | None = None) -> tuple[Tensor, Tensor | None, float]:
        """One policy call (and BID's weak samples) for every row; returns (chunks, weak, wall time in ms)."""
        ex = self.executor
        start = time.perf_counter()
        if request is None:
            chunk = ex._query(obs)  # the executor's validation (rank, H, D, batch) and its query count
        else:
            policy = ex.policy
            ex.policy = lambda o: policy(o, **request)  # the same validation and count, with RTC's arguments
            try:
                chunk = ex._query(obs)
            finally:
                ex.policy = policy
        weak = None
        if isinstance(ex, BidirectionalDecoding):
            if chunk.shape[1] != ex.num_samples:
                raise ValueError(
                    f"bid: the policy returned {chunk.shape[1]} samples per row, expected {ex.num_samples}"
                )
            if ex.weak is not None:
                weak = ex.weak(obs)
                if not isinstance(weak, Tensor) or weak.dim() != 4:
                    raise ValueError("bid (weak policy): expected a Tensor of shape (B, M, H, D)")
                if weak.shape[0] != chunk.shape[0] or weak.shape[2:] != chunk.shape[2:]:
                    raise ValueError(
                        f"bid: weak samples {tuple(weak.shape)} do not match strong samples {tuple(chunk.shape)}"
                    )
        if chunk.is_cuda:
            torch.cuda.synchronize(chunk.device)
        elapsed_ms = (time.perf_counter() - start) * 1000.0
        return chunk, weak, elapsed_ms if self.measure is None else float(self.measure())

    def _merge(self, row: _Row, pending: _Pending) -> _Merge:
        """Merge an arrived chunk into the row's plan by the executor's rule (its stale actions dropped)."""
        ex, k = self.executor, pending.k
        plan = None if row.fresh else row.plan
        row.fresh = False
        if isinstance(ex, BidirectionalDecoding):
            candidates = pending.chunk[:, k:]  # (N, H - k, D)
            weak = None if pending.weak is None else pending.weak[None, :, k:]
            prior = row.selection
            if prior is not None:
                prior = prior[: candidates.shape[1]]
            use_prior = prior is not None and prior.shape[0] > 0
            idx = ex.select(candidates[None], prior[None] if use_prior else None, weak)  # type: ignore[index]
            chosen = candidates[int(idx[0])]
            row.selection = chosen
            row.plan = chosen[: ex.h]
            return _Merge(replanned=True)
        new = pending.chunk[k:]  # (H - k, D)
        if self.rtc:
            row.plan, row.executed = new, 0
            return _Merge(replanned=True)
        if isinstance(ex, OpenLoop):
            row.plan = new[: ex.h]
            return _Merge(replanned=True)
        if isinstance(ex, TemporalEnsemble):
            if plan is None or plan.shape[0] == 0:
                row.plan = new.clone()
                return _Merge(replanned=True)
            overlap = min(plan.shape[0], new.shape[0])
            merged = new.clone()
            merged[:overlap] = ex.lam * plan[:overlap] + (1 - ex.lam) * new[:overlap]
            row.plan = merged
            return _Merge(replanned=False)
        assert isinstance(ex, AdaptiveChunking)
        if plan is None or plan.shape[0] == 0:
            row.plan = new
            return _Merge(replanned=True)
        sim = ex.rule.similarity(plan[:1], new[:1]).float().cpu()
        if bool(ex.rule.keep(sim)[0]):
            row.plan = torch.cat([plan, new[plan.shape[0] :]], dim=0)
            return _Merge(replanned=False, similarity=float(sim[0]))
        row.plan = new
        return _Merge(replanned=True, similarity=float(sim[0]))

    def _pop(self, row: _Row) -> Tensor:
        """The row's action for this step: its plan's head, or the idle action; time advances by one step."""
        if isinstance(self.executor, BidirectionalDecoding) and row.selection is not None:
            row.selection = row.selection[1:]
        if row.plan is not None and row.plan.shape[0] > 0:
            action = row.plan[0]
            row.plan = row.plan[1:]
            row.last = action
            row.executed += 1
            return action
        row.idle_steps += 1
        if self.idle is not None:
            action = self.idle(row.last)
        elif row.last is not None:
            action = row.last  # repeat the last action
        else:
            assert self._like is not None
            action = torch.zeros_like(self._like)
        row.last = action
        return action
