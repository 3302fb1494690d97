"""``ema``: temporal ensembling, and ``bid``: bidirectional decoding (:class:`~sgac_vla.executors.TemporalEnsemble`,
:class:`~sgac_vla.executors.BidirectionalDecoding`).

EMA queries every step and executes the λ-weighted running average of every chunk's prediction for the step
(``lam``). BID samples ``num_samples`` chunks per query, keeps the one closest to the plan (backward coherence,
decay ``beta``) and farthest from ``num_modes`` samples of a weaker checkpoint (forward contrast:
``weak_checkpoint``, an early checkpoint of the same run; ``null``: the one the policy ships in ``<checkpoint>/weak``,
else strong samples only), and executes ``h`` actions of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from eval_libero.methods.base import Method, method, param
from eval_libero.methods.open_loop import Prefetch
from sgac_vla.executors import executor_defaults

__all__ = ["BidirectionalDecodingMethod", "TemporalEnsembleMethod", "WeakCheckpoint", "check_weak_path"]

_EMA = executor_defaults("ema")
_BID = executor_defaults("bid")


def check_weak_path(method: str, path: str | None) -> None:
    """Refuse a ``weak_checkpoint`` that is not a LeRobot checkpoint directory (naming ``methods.<method>``)."""
    if path is not None and not (Path(str(path)) / "config.json").is_file():
        raise ValueError(f"methods.{method}.weak_checkpoint {path!r} is not a LeRobot checkpoint directory")


@dataclass(frozen=True)
class WeakCheckpoint(Method):
    """A method with a weaker checkpoint (BID's forward contrast, AutoGuidance's negative)."""

    weak_checkpoint: str | None = param(None)

    @property
    def weak_checkpoint_param(self) -> str | None:
        return self.weak_checkpoint

    def check_files(self) -> None:
        check_weak_path(self.name, self.weak_checkpoint)
        super().check_files()


@method("ema", executor="ema", order=3)
class TemporalEnsembleMethod(Method):
    """``ema``: query every step, execute the exponentially weighted average of the predictions for it."""

    lam: float = param(_EMA["lam"])


@method("bid", executor="bid", order=4)
class BidirectionalDecodingMethod(WeakCheckpoint, Prefetch):
    """``bid``: sample ``num_samples`` chunks per query and execute ``h`` actions of the most coherent one."""

    samples_weak_model = True

    h: int = param(_BID["h"])
    num_samples: int = param(_BID["num_samples"])
    num_modes: int = param(_BID["num_modes"])
    beta: float = param(_BID["beta"])
