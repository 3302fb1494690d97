"""Recording the observations that pass through a LeRobot policy's public entry points.

Self-guidance needs s_{t−Δt}: the observation recorded Δt calls before the current one. A
:class:`CallRecorder` wraps ``select_action`` and ``predict_action_chunk`` so that every call made from
outside records its observation exactly once (LeRobot's ``select_action`` calls ``predict_action_chunk``
internally; that inner call is not a new observation). The frames go into an
:class:`~sgac_vla.history.ObservationHistory`, which also checks that keys and shapes stay the same within an
episode.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any

from sgac_vla.diffusion.observation_batches import snapshot
from sgac_vla.history import ObservationHistory

__all__ = ["CallRecorder"]


class CallRecorder:
    """Counts and records the observations of outside calls to a policy.

    Args:
        history: where frames go (``n_obs_steps`` = the policy's observation window, ``delta_t`` = Δt).

    Attributes:
        calls: observations recorded since the last :meth:`reset` (the index of the current call, 1-based).
    """

    def __init__(self, history: ObservationHistory) -> None:
        self.history = history
        self.calls = 0
        self._depth = 0

    @property
    def delta_t(self) -> int:
        """The guidance lag Δt, in calls."""
        return self.history.delta_t

    @property
    def inside_call(self) -> bool:
        """True while a recorded call is running (inner calls are not recorded again)."""
        return self._depth > 0

    def record(self, batch: Mapping[str, Any]) -> None:
        """Record ``batch`` as the observation of a new call (a copy; targets dropped).

        Raises:
            ValueError: keys or shapes differ from the recorded past (nothing is recorded).
        """
        self.history.push(snapshot(batch))
        self.calls += 1

    @contextmanager
    def inside(self) -> Iterator[None]:
        """Calls made inside are part of the current recorded call (not recorded again)."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1

    def wrap(
        self, entry: Callable[..., Any], check: Callable[[Mapping[str, Any]], None] | None = None
    ) -> Callable[..., Any]:
        """``entry`` (``fn(batch, *args, **kwargs)``) recording ``batch`` first when called from outside.

        ``check(batch)`` runs before recording and may refuse the batch by raising. A batch whose keys or
        shapes differ from the recorded past raises ``ValueError`` before the policy runs and is not recorded.
        """

        def recorded(batch: Mapping[str, Any], *args: Any, **kwargs: Any) -> Any:
            if self._depth == 0:
                if check is not None:
                    check(batch)
                self.record(batch)
            with self.inside():
                return entry(batch, *args, **kwargs)

        recorded.__wrapped__ = entry  # type: ignore[attr-defined]
        recorded.__doc__ = getattr(entry, "__doc__", None)
        return recorded

    def has_past(self) -> bool:
        """True when the current call has an observation recorded Δt calls earlier."""
        return self.history.has_past()

    def reset(self) -> None:
        """Forget every recorded observation (the next call has no past)."""
        self.history.reset()
        self.calls = 0
