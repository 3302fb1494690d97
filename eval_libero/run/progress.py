"""Progress of a run: a tqdm bar over the planned episodes (finished ones counted from the start)."""

from __future__ import annotations

from typing import Any

__all__ = ["Progress"]


class Progress:
    """A progress bar of ``total`` episodes, ``initial`` of them already done; a no-op when not ``enabled``.

    :meth:`update` advances it by one finished episode and shows ``postfix`` (e.g. the method, P and task).
    """

    def __init__(self, total: int, initial: int = 0, desc: str = "episodes", enabled: bool = True) -> None:
        self._bar: Any = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit="ep", dynamic_ncols=True)

    def update(self, postfix: str = "") -> None:
        if self._bar is not None:
            self._bar.update(1)
            if postfix:
                self._bar.set_postfix_str(postfix)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
