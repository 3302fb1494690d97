"""One control step of many independent drivers, with batched policy calls: :func:`drive_many`.

Each :class:`~sgac_vla.execution.driver.ChunkDriver` runs one robot (one environment, one row, its own rule); a
:class:`RowSource` serves the chunks of several rows. At every control step :func:`drive_many`

1. asks each driver whether it wants a chunk (:meth:`~sgac_vla.execution.driver.ChunkDriver.wants`);
2. groups the asking rows by what they ask — ``copies`` samples per row (0: one chunk; BID's candidates and AC's
   confirming samples: the rule's ``num_samples``) and whether the rule passes its own call arguments (RTC) — in
   the order the rows first ask;
3. serves each group by **one** call when the source batches it (:meth:`RowSource.batches`) and the rule passes no
   arguments, else by one call per row; the weak samples of a row (BID's forward contrast) are a second call of
   the same query, and their time is part of the query's latency;
4. delivers each row's chunk to its driver and then takes every driver's action for this step.

Invariants: a driver sees exactly the calls :func:`~sgac_vla.execution.driver.drive_step` would make for it alone
(the grouping only decides which rows share a call), so a row's chunks, merges and actions do not depend on which
other rows run beside it, provided the source's batched call returns what its per-row calls would. A failure is
the failing rows' alone: a driver whose ``wants``, delivery or action raises, and every row of a call that raises,
gets that exception as its outcome (nothing is delivered to it this step) while the other rows go on.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from torch import Tensor

from sgac_vla.execution.driver import ChunkDriver

__all__ = ["CallHook", "RowOutcome", "RowSource", "drive_many"]


class RowSource(Protocol):
    """The chunks of several rows (row ``i`` is driver ``i`` of :func:`drive_many`)."""

    def batches(self, copies: int) -> bool:
        """Whether the rows asking for ``copies`` samples (0: one chunk) are served by one call."""
        ...

    def chunks(self, rows: Sequence[int], copies: int, request: Mapping[str, Any]) -> Sequence[Tensor]:
        """Per row of ``rows``, a chunk ``(1, H, D)`` (``copies == 0``) or ``(1, copies, H, D)``; ``request``: the
        rule's call arguments (RTC's delay and leftover; then ``rows`` is one row)."""
        ...

    def weak(self, row: int, copies: int) -> Tensor | None:
        """BID's weak samples of ``row`` for the query just made, ``(1, copies, H, D)``; ``None``: the row has no
        weak model."""
        ...


@dataclass
class RowOutcome:
    """What one control step did for one driver.

    Attributes:
        action: the driver's action for this step, ``(1, D)`` (``None`` after an error).
        error: the exception that ended this row's step, or ``None``.
        chunk: the chunk delivered this step (``(1, H, D)`` or ``(1, N, H, D)``), or ``None`` (no call).
        latency_ms: the delivered query's wall time in ms (strong and weak calls), or ``None`` (no call).
    """

    action: Tensor | None = None
    error: BaseException | None = None
    chunk: Tensor | None = None
    latency_ms: float | None = None


CallHook = Callable[[Sequence[int], float, bool], None]
"""``hook(rows, seconds, weak)``: called right after each policy call (``weak``: a row's weak samples)."""


def _copies(driver: ChunkDriver) -> int:
    return int(driver.rule.num_samples) if driver.rule.sampled else 0  # type: ignore[attr-defined]


def drive_many(
    drivers: Sequence[ChunkDriver], source: RowSource, on_call: CallHook | None = None
) -> list[RowOutcome]:
    """One control step of every driver in ``drivers`` (one row each); returns one :class:`RowOutcome` per driver,
    in order. ``on_call``: told of each call as it ends (for counting calls and their time).

    Each driver's plan must hold one row (``batch_size`` 1 or ``None``).
    """
    outcomes = [RowOutcome() for _ in drivers]
    asking: dict[tuple[int, bool], list[int]] = {}
    for i, driver in enumerate(drivers):
        try:
            need = driver.wants()
            if need is None or bool(need[0]):
                asking.setdefault((_copies(driver), bool(driver.rule.requests)), []).append(i)
        except Exception as exc:  # noqa: BLE001 - this row's failure, the others go on
            outcomes[i].error = exc
    for (copies, requests), group in asking.items():
        calls = [group] if source.batches(copies) and not requests else [[i] for i in group]
        for call in calls:
            first = drivers[call[0]]
            request = first.request(0) if first.rule.requests else {}
            start = time.perf_counter()
            try:
                chunks = source.chunks(call, copies, request)
            except Exception as exc:  # noqa: BLE001 - the call failed for every row in it
                for i in call:
                    outcomes[i].error = exc
                continue
            elapsed = time.perf_counter() - start
            if on_call is not None:
                on_call(call, elapsed, False)
            for i, chunk in zip(call, chunks, strict=True):
                _deliver(drivers[i], source, i, chunk, copies, elapsed, outcomes[i], on_call)
    for driver, outcome in zip(drivers, outcomes, strict=True):
        if outcome.error is None:
            try:
                outcome.action = driver.act()
            except Exception as exc:  # noqa: BLE001
                outcome.error = exc
    return outcomes


def _deliver(  # noqa: PLR0913 - one row's delivery
    driver: ChunkDriver,
    source: RowSource,
    row: int,
    chunk: Tensor,
    copies: int,
    seconds: float,
    outcome: RowOutcome,
    on_call: CallHook | None,
) -> None:
    try:
        start = time.perf_counter()
        weak = source.weak(row, copies)
        if weak is not None:  # the weak samples belong to the same query as the strong ones
            elapsed = time.perf_counter() - start
            seconds += elapsed
            if on_call is not None:
                on_call([row], elapsed, True)
        driver.deliver(None if driver.batch_size is None else [0], chunk, latency_ms=1000.0 * seconds, weak=weak)
        outcome.chunk, outcome.latency_ms = chunk, 1000.0 * seconds
    except Exception as exc:  # noqa: BLE001
        outcome.error = exc
