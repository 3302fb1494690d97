"""The chunk driver: per-row plans and in-flight calls, fed chunks from outside, one action per row per step.

The driver never calls a policy. Whoever owns the loop (a :class:`~sgac_vla.composition.Composition`, an executor
convenience, the harness's episode loop, the deploy server) does, once per control step::

    need = driver.wants()                      # (B,) bool, or None before the first chunk (every row; B unknown)
    if need is None or need.any():
        chunks = source(obs)                   # (B, H, D) — or (B, N, H, D) for a sampled rule (BID)
        driver.deliver(rows, chunks[rows], latency_ms=measured)   # rows: the wanting rows (None: all)
    action = driver.act()                      # (B, D)

:func:`drive_step` is that loop for a callable chunk source. Per row and step:

1. chunks whose call arrives now are merged (a call started at step t with latency L arrives at t + k,
   k = ⌈L / Δ⌉; its first k actions are stale and dropped, so the merged chunk is aligned to the current step);
2. the row *wants* a chunk when its rule says so (:meth:`~sgac_vla.execution.rules.Rule.wants`, given the
   expected delay k̂: the fixed k, or the largest measured so far, or the caller's estimate) and no call of its
   own is in flight;
3. a delivered chunk with k = 0 merges at once (the synchronous case: latency 0 is not a separate path);
4. the row executes its plan's head, or the *idle* action while its plan is empty and a call is in flight
   (``idle(last)``; default: the last action again, zeros before the first).

A call timed outside the driver (a remote server: the caller counts the actions executed between the call's
observation and its arrival) is delivered when it arrives, with ``deliver(..., steps_ago=k)``: it is merged at
once, exactly as a call started k steps earlier whose latency spanned k steps would be merged now — its first k
actions dropped, its :class:`~sgac_vla.execution.latency.CallRecord` dated k steps back with delay k, its actions
dated to that observation (their ages count from it).

Invariants: apart from the idle action, an action of a chunk is never executed at a step other than the one it was
planned for; each row's schedule depends on its own calls alone, so rows reset at different times do not
interact; a reset row's in-flight call is dropped (it belongs to the old episode); a call with k ≥ H raises.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from sgac_vla.execution.latency import CallRecord, Latency
from sgac_vla.execution.rules import Merge, RowState, Rule
from sgac_vla.history import rows_mask

__all__ = ["ChunkDriver", "IdleRule", "StepTrace", "drive_step"]

IdleRule = Callable[[Tensor | None], Tensor]
"""``idle(last)``: the action of a row whose plan is empty while its call is in flight; ``last`` is the row's last
executed action ``(D,)`` or ``None`` before its first; returns ``(D,)``."""


@dataclass(frozen=True)
class StepTrace:
    """What happened at one control step, per row (all tensors have shape ``(B,)``).

    Attributes:
        step: control steps since the last full reset (0-based).
        queried: the row merged a fresh chunk this step.
        replanned: the row's plan was replaced by a new one this step.
        similarity: AC's similarity (or distance) between plan head and new head; NaN where not measured.
        age: the executed action's age: control steps since the observation it was predicted from (0: predicted
            from this step's observation; NaN: the idle action). ``None`` in traces made without ages.
    """

    step: int
    queried: Tensor
    replanned: Tensor
    similarity: Tensor
    age: Tensor | None = None


@dataclass
class _Pending:
    chunk: Tensor  # (H, D), or (N, H, D) for a sampled rule
    weak: Tensor | None  # (M, H, D) weak samples (BID)
    arrive: int  # the step the chunk arrives at
    k: int  # stale actions to drop


@dataclass
class _Row:
    state: RowState = field(default_factory=RowState)
    pending: _Pending | None = None
    last: Tensor | None = None
    idle_steps: int = 0


def _check_chunk(chunk: Any, rank: int, what: str) -> Tensor:
    if not isinstance(chunk, Tensor):
        raise ValueError(f"{what}: the policy must return a Tensor, got {type(chunk).__name__}")
    if chunk.dim() != rank:
        shape = "(B, H, D)" if rank == 3 else "(B, N, H, D)"
        raise ValueError(
            f"{what}: the policy returned a chunk of shape {tuple(chunk.shape)}; expected {shape} (a LeRobot policy's "
            "select_action returns one action (B, D): wrap the policy with sgac_vla.diffusion.SGACPolicy instead)"
        )
    if not torch.isfinite(chunk).all():
        raise ValueError(f"{what}: the policy returned a chunk with NaN or inf values")
    return chunk


class ChunkDriver:
    """Per-row plans and in-flight calls under one :class:`~sgac_vla.execution.rules.Rule` (module docstring).

    Args:
        rule: when rows want chunks and how chunks merge.
        latency: the latency model of calls (default: fixed 0 ms, the synchronous executors).
        idle: the action of a row with an empty plan while its call is in flight (see :data:`IdleRule`).
        horizon: expected chunk length H (after :meth:`~sgac_vla.execution.rules.Rule.trim`); ``None``: taken
            from the first chunk. A chunk of another length is an error.

    Attributes:
        trace: one :class:`StepTrace` per :meth:`act` since the last full reset.
        calls: one :class:`~sgac_vla.execution.latency.CallRecord` per :meth:`deliver`.
        num_queries: calls delivered since the last full reset.
        action_dim: D, from the first chunk since the last full reset.
    """

    def __init__(
        self, rule: Rule, latency: Latency | None = None, idle: IdleRule | None = None, horizon: int | None = None
    ) -> None:
        if not isinstance(rule, Rule):
            raise TypeError(f"rule must be an execution Rule, got {type(rule).__name__}")
        latency = Latency() if latency is None else latency
        if not isinstance(latency, Latency):
            raise TypeError(f"latency must be a Latency, got {type(latency).__name__}")
        if idle is not None and not callable(idle):
            raise TypeError(f"idle must be callable (last action -> action), got {type(idle).__name__}")
        if horizon is not None:
            if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
                raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
            rule.check_horizon(horizon)
        self.rule = rule
        self.latency = latency
        self.idle = idle
        self.horizon = horizon
        self.action_dim: int | None = None
        self.trace: list[StepTrace] = []
        self.calls: list[CallRecord] = []
        self.num_queries = 0
        self._rows: list[_Row] | None = None
        self._like: Tensor | None = None  # an action of the first chunk (device, dtype, D) for the default idle
        self._step = 0
        self._merged_at = -1
        self._merges: dict[int, Merge] = {}

    # ------------------------------------------------------------------ state
    @property
    def batch_size(self) -> int | None:
        """B, known from the first delivered chunk (``None`` before)."""
        return None if self._rows is None else len(self._rows)

    @property
    def idle_steps(self) -> list[int]:
        """Per row, the control steps it ran the idle action since its reset."""
        return [row.idle_steps for row in self._rows or []]

    def plan(self, row: int = 0) -> Tensor | None:
        """The actions row ``row`` has planned from the current step on, ``(T, D)`` (``None``: none yet)."""
        if self._rows is None:
            return None
        state = self._rows[row].state
        return None if state.plan is None else state.plan

    def row_state(self, row: int = 0) -> RowState:
        """Row ``row``'s :class:`~sgac_vla.execution.rules.RowState` (read it, do not change it)."""
        if self._rows is None:
            raise RuntimeError("no chunk delivered yet: the driver has no rows")
        return self._rows[row].state

    def expected_delay(self) -> int:
        """k̂: the fixed k, or under the measured model the largest k measured so far (0 before any call)."""
        if self.latency.model == "fixed":
            return self.latency.steps(self.latency.ms)
        return max((c.delay_steps for c in self.calls), default=0)

    def describe(self) -> dict[str, Any]:
        """The rule's description plus, when calls take time (or are asked for early), the latency model."""
        out = self.rule.describe()
        prefetch = bool(getattr(self.rule, "prefetch", False))
        if self.latency.is_zero and not prefetch:
            return out
        realtime = self.latency.describe()
        return {**out, "realtime": {**realtime, "prefetch": True} if prefetch else realtime}

    # ------------------------------------------------------------------ lifecycle
    def reset(self, rows: Sequence[int] | Tensor | None = None) -> None:
        """Forget the plans and in-flight calls of all rows (new episodes), or of ``rows`` only (indices or a
        ``(B,)`` bool mask)."""
        if rows is None or self._rows is None:
            self._rows = None
            self.trace.clear()
            self.calls.clear()
            self.num_queries = 0
            self.action_dim = None
            self._like = None
            self._step = 0
            self._merged_at = -1
            self._merges = {}
            return
        for r in self._indices(rows):
            self._rows[r] = _Row()

    def _indices(self, rows: Sequence[int] | Tensor) -> list[int]:
        """``rows`` (indices, in their order, or a ``(B,)`` mask) as a list of row indices (validated)."""
        assert self._rows is not None
        mask = rows_mask(rows, len(self._rows))  # refuses fractions, other mask shapes, out-of-range rows
        index = torch.as_tensor(rows)
        return mask.nonzero().flatten().tolist() if index.dtype == torch.bool else index.long().flatten().tolist()

    # ------------------------------------------------------------------ one control step
    def _arrive(self) -> None:
        """Merge the chunks arriving at the current step (once per step)."""
        if self._merged_at == self._step:
            return
        self._merged_at, self._merges = self._step, {}
        for r, row in enumerate(self._rows or []):
            if row.pending is not None and row.pending.arrive == self._step:
                self._merges[r] = self._merge(row, row.pending)
                row.pending = None

    def wants(self, expected_delay: int | None = None) -> Tensor | None:
        """Which rows want a chunk now, ``(B,)`` bool; ``None`` before the first chunk (every row; B unknown).

        Args:
            expected_delay: k̂ the rules see, control steps (``None``: :meth:`expected_delay`); a caller that times
                calls itself (``deliver(..., steps_ago=k)``) passes its own estimate of the next call's delay.
        """
        self._arrive()
        if self._rows is None:
            return None
        if expected_delay is None:
            k = self.expected_delay()
        elif isinstance(expected_delay, bool) or not isinstance(expected_delay, int) or expected_delay < 0:
            raise ValueError(f"expected_delay must be an int >= 0 (control steps), got {expected_delay!r}")
        else:
            k = expected_delay
        return torch.tensor([row.pending is None and self.rule.wants(row.state, k) for row in self._rows])

    def request(self, row: int | None = None) -> dict[str, Any]:
        """The rule's keyword arguments for a call of row ``row`` (RTC's delay and leftover; ``{}`` for the others)."""
        self._arrive()
        state = None if self._rows is None or row is None else self._rows[row].state
        return self.rule.request(state, self.expected_delay())

    def deliver(
        self,
        rows: Sequence[int] | Tensor | None,
        chunks: Tensor,
        latency_ms: float = 0.0,
        weak: Tensor | None = None,
        steps_ago: int | None = None,
    ) -> dict[int, Merge]:
        """Hand over the chunks of one policy call that saw the current step's observation (or, with ``steps_ago``,
        the observation ``steps_ago`` control steps back, arriving now).

        Args:
            rows: the rows served (indices or a ``(B,)`` mask); ``None``: every row (the first call must serve all).
            chunks: ``(R, H, D)`` for the R rows (``(R, N, H, D)`` candidates for a sampled rule).
            latency_ms: the call's measured wall time, ms (what the ``measured`` latency model uses; with
                ``steps_ago``, recorded as the call's latency).
            weak: ``(R, M, H, D)`` weak samples (BID's forward contrast), or ``None``.
            steps_ago: ``None``: the latency model says when the chunk arrives (k = ⌈L / Δ⌉ steps from now).
                An int k ≥ 0: the call was timed outside the driver; it saw the observation of the step k steps
                back and arrives now, so it merges at once with its first k actions stale (the module docstring);
                its rows must have no call of their own in flight.

        Returns:
            The merges made at once, by row (empty when the chunk is still in flight).

        Raises:
            ValueError: a malformed chunk (rank, NaN, H or D changed, wrong row count), k ≥ H, or a bad
                ``steps_ago`` (not an int ≥ 0, before the driver's first step, a row with a call in flight).
        """
        self._arrive()
        if steps_ago is not None and (isinstance(steps_ago, bool) or not isinstance(steps_ago, int) or steps_ago < 0):
            raise ValueError(f"steps_ago must be an int >= 0 (control steps), got {steps_ago!r}")
        if steps_ago is not None and steps_ago > self._step:
            raise ValueError(
                f"{self.rule.name}: steps_ago={steps_ago} reaches before the driver's first step (now step "
                f"{self._step})"
            )
        rank = 4 if self.rule.sampled else 3
        chunks = _check_chunk(chunks, rank, self.rule.name)
        chunks = self.rule.trim(chunks)
        horizon, dim = chunks.shape[-2], chunks.shape[-1]
        if self.horizon is None:
            self.rule.check_horizon(horizon)  # before storing it: a rejected chunk leaves H unset
            self.horizon = horizon
        elif horizon != self.horizon:
            raise ValueError(f"{self.rule.name}: chunk horizon {horizon} differs from the expected H={self.horizon}")
        if self.action_dim is None:
            self.action_dim = dim
        elif dim != self.action_dim:
            raise ValueError(
                f"{self.rule.name}: chunk action dimension D={dim} differs from the D={self.action_dim} of the "
                "earlier chunks; call reset() between episodes with different action spaces"
            )
        if weak is not None:
            weak = _check_chunk(weak, 4, f"{self.rule.name} (weak policy)")
            weak = self.rule.trim(weak)
            if weak.shape[0] != chunks.shape[0] or weak.shape[2:] != chunks.shape[2:]:
                raise ValueError(
                    f"{self.rule.name}: weak samples {tuple(weak.shape)} do not match strong samples "
                    f"{tuple(chunks.shape)}"
                )
        if self.rule.requests and chunks.shape[0] != 1:
            raise ValueError(f"{self.rule.name} runs one row per executor, got a batch of {chunks.shape[0]}")
        if self._rows is None:
            if rows is not None:
                raise ValueError("the first chunk must serve every row (rows=None): the batch size is not known yet")
            self._rows = [_Row() for _ in range(chunks.shape[0])]
            self._like = chunks.reshape(-1, dim)[0]
        index = list(range(len(self._rows))) if rows is None else self._indices(rows)
        if len(index) != chunks.shape[0]:
            raise ValueError(
                f"{self.rule.name}: {chunks.shape[0]} chunks delivered for {len(index)} rows "
                f"(batch size {len(self._rows)}); call reset() when the batch size changes"
            )
        if steps_ago is None:
            call_ms = self.latency.call_ms(latency_ms)
            k = self.latency.steps(call_ms)
            start, arrive = self._step, self._step + k
            span = f"a call of {call_ms:g} ms spans k={k} control steps of {self.latency.period_ms:g} ms"
        else:
            ok = isinstance(latency_ms, (int, float)) and not isinstance(latency_ms, bool)
            if not (ok and math.isfinite(latency_ms) and latency_ms >= 0):
                raise ValueError(f"latency must be a finite number of milliseconds >= 0, got {latency_ms!r}")
            busy = [r for r in index if self._rows[r].pending is not None]
            if busy:
                raise ValueError(f"{self.rule.name}: rows {busy} have a call in flight; steps_ago delivers a call "
                                 "that arrives now, for rows without one")
            call_ms, k = float(latency_ms), steps_ago
            start, arrive = self._step - k, self._step
            span = f"a call that saw the observation of step {start} arrives at step {arrive}: k={k}"
        if k >= horizon:
            raise ValueError(
                f"{self.rule.name}: {span}, so all H={horizon} actions of its chunk would be stale (k must be < H)"
            )
        self.num_queries += 1
        self.calls.append(CallRecord(start, tuple(index), call_ms, k, float(latency_ms)))
        merged: dict[int, Merge] = {}
        for i, r in enumerate(index):
            pending = _Pending(chunks[i], None if weak is None else weak[i], arrive, k)
            if arrive == self._step:
                merged[r] = self._merges[r] = self._merge(self._rows[r], pending)
            else:
                self._rows[r].pending = pending
        return merged

    def _merge(self, row: _Row, pending: _Pending) -> Merge:
        k = pending.k
        new = pending.chunk[..., k:, :]
        weak = None if pending.weak is None else pending.weak[..., k:, :]
        state = row.state
        born = state.born if not state.fresh else []
        merge = self.rule.merge(state, new, weak)
        state.fresh = False
        planned = 0 if state.plan is None else int(state.plan.shape[0])
        kept = min(merge.kept, len(born), planned)
        state.born = born[:kept] + [pending.arrive - k] * (planned - kept)  # new actions: the call's observation
        return merge

    def act(self) -> Tensor:
        """This step's action per row, ``(B, D)``; time advances by one control step.

        Raises:
            RuntimeError: no chunk was delivered yet.
        """
        self._arrive()
        if self._rows is None:
            raise RuntimeError(f"{self.rule.name}: act() before any chunk was delivered")
        popped = [self._pop(row) for row in self._rows]
        actions = [action for action, _ in popped]
        batch = range(len(self._rows))
        merges = self._merges
        self.trace.append(
            StepTrace(
                step=self._step,
                queried=torch.tensor([r in merges for r in batch], dtype=torch.bool),
                replanned=torch.tensor([r in merges and merges[r].replanned for r in batch], dtype=torch.bool),
                similarity=torch.tensor([merges[r].similarity if r in merges else math.nan for r in batch]),
                age=torch.tensor([math.nan if born is None else float(self._step - born) for _, born in popped]),
            )
        )
        self._step += 1
        return torch.stack(actions, dim=0)

    def _pop(self, row: _Row) -> tuple[Tensor, int | None]:
        """The row's action for this step and the step it was predicted at (``None``: the idle action)."""
        state = row.state
        if state.selection is not None:
            state.selection = state.selection[1:]
        if state.plan is not None and state.plan.shape[0] > 0:
            action = state.plan[0]
            state.plan = state.plan[1:]
            born = state.born.pop(0) if state.born else None
            state.executed += 1
            row.last = action
            return action, born
        row.idle_steps += 1
        if self.idle is not None:
            action = self.idle(row.last)
        elif row.last is not None:
            action = row.last
        else:
            assert self._like is not None
            action = torch.zeros_like(self._like)
        row.last = action
        return action, None


ChunkFn = Callable[..., Tensor]


def drive_step(
    driver: ChunkDriver,
    chunks: ChunkFn,
    obs: Any,
    weak: ChunkFn | None = None,
    measure: Callable[[], float] | None = None,
) -> Tensor:
    """One control step of the loop in the module docstring: ask ``chunks(obs)`` for the wanting rows, deliver,
    act. Returns the actions ``(B, D)``.

    Args:
        driver: the driver.
        chunks: ``obs -> (B, H, D)`` (``(B, N, H, D)`` for a sampled rule); RTC's keyword arguments are passed when
            the rule has any (one row).
        obs: the control step's observation (passed through).
        weak: BID's weak sampling policy ``obs -> (B, M, H, D)``, called with each strong call.
        measure: the wall time (ms) of the call just made, when it was computed elsewhere; default: timed here.
    """
    need = driver.wants()
    if need is None or bool(need.any()):
        rows = None if need is None or bool(need.all()) else need.nonzero().flatten()
        start = time.perf_counter()
        request = driver.request(0) if driver.rule.requests else {}
        if request and (driver.batch_size or 1) != 1:
            raise ValueError(f"{driver.rule.name} passes one row's arguments to each call; got a batch of "
                             f"{driver.batch_size}")
        chunk = chunks(obs, **request) if request else chunks(obs)
        if not isinstance(chunk, Tensor):
            raise ValueError(f"{driver.rule.name}: the policy must return a Tensor, got {type(chunk).__name__}")
        if driver.batch_size is not None and chunk.dim() > 0 and chunk.shape[0] != driver.batch_size:
            raise ValueError(
                f"{driver.rule.name}: batch size changed from {driver.batch_size} to {chunk.shape[0]}; call reset()"
            )
        weak_chunk = weak(obs) if weak is not None else None
        if chunk.is_cuda:
            torch.cuda.synchronize(chunk.device)
        elapsed_ms = (time.perf_counter() - start) * 1000.0 if measure is None else float(measure())
        if rows is not None:
            index = rows.to(chunk.device)
            chunk = chunk.index_select(0, index)
            if weak_chunk is not None:
                weak_chunk = weak_chunk.index_select(0, rows.to(weak_chunk.device))
        driver.deliver(rows, chunk, latency_ms=elapsed_ms, weak=weak_chunk)
    return driver.act()
