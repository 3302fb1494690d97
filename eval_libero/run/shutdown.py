"""Clean shutdown of ``sgac-eval`` on SIGINT (Ctrl-C) and SIGTERM (``kill``, a job scheduler, ``docker stop``).

:func:`stop_on_signals` turns the first SIGINT or SIGTERM into a :class:`RunInterrupted` exception raised in the
main thread. It derives from ``BaseException`` (like ``KeyboardInterrupt``), so an episode loop that records an
episode's ``Exception`` as data does not swallow it: it unwinds the run, and on its way every ``finally`` runs —
the worker pool is terminated (``multiprocessing.Pool.__exit__`` / the batched workers' ``terminate``), the
results file is closed, the output folder's lock is released. ``sgac-eval`` then writes ``summary.md`` for the
episodes recorded so far, prints one line (no traceback) and exits ``128 + signal``: 130 for SIGINT, 143 for SIGTERM.

Later signals during that cleanup are ignored, so a second Ctrl-C cannot interrupt the pool's termination and
leave workers behind (SIGKILL still ends everything; the records survive it, see :mod:`eval_libero.run.records`).
Worker processes ignore SIGINT (:func:`ignore_sigint`): a Ctrl-C reaches the whole process group, and the parent
alone decides how its workers end.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["RunInterrupted", "exit_code", "ignore_sigint", "stop_on_signals"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunInterrupted(BaseException):  # noqa: N818 - named for what happened, like KeyboardInterrupt
    """The run was stopped by a signal.

    Attributes:
        signum: the signal number (``signal.SIGINT`` or ``signal.SIGTERM``).
    """

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum

    @property
    def name(self) -> str:
        """``"SIGINT"`` or ``"SIGTERM"``."""
        return signal.Signals(self.signum).name


def exit_code(signum: int) -> int:
    """The shell's exit status for a process ended by ``signum``: ``128 + signum`` (130 SIGINT, 143 SIGTERM)."""
    return 128 + int(signum)


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within the block, the first SIGINT / SIGTERM raises :class:`RunInterrupted` in the main thread; later ones
    are ignored. The previous handlers are restored on exit. Outside the main thread (where Python cannot install
    handlers) the block runs with the handlers unchanged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        if fired:
            return  # cleanup of the first one is under way
        fired.append(signum)
        raise RunInterrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in _SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def ignore_sigint() -> None:
    """In a worker process: ignore SIGINT (the parent, which got the same Ctrl-C, terminates its workers)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
