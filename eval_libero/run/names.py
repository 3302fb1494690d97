"""The evaluation arms' names (what ``--methods`` takes); :mod:`eval_libero.run.arms` turns each into a typed
configuration. A leaf module, so the real-time settings can check method names without importing the arms."""

from __future__ import annotations

__all__ = ["GUIDED_METHODS", "METHOD_NAMES"]

METHOD_NAMES: tuple[str, ...] = ("ol", "cl", "ema", "bid", "sg", "ac", "sg+ac", "ag", "rtc")
GUIDED_METHODS = frozenset({"sg", "sg+ac", "ag"})
"""The arms whose configuration guides the model (:attr:`~eval_libero.run.arms.MethodSpec.guided` says so per arm)."""
