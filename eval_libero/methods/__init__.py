"""The evaluation methods: one registered, typed configuration class per method (:mod:`eval_libero.methods.base`).

==========  ======================================================  ============================================
method      class                                                   module
==========  ======================================================  ============================================
``ol``      :class:`~.open_loop.OpenLoopMethod`                     :mod:`eval_libero.methods.open_loop`
``cl``      :class:`~.open_loop.ClosedLoopMethod`                   :mod:`eval_libero.methods.open_loop`
``ema``     :class:`~.ensembles.TemporalEnsembleMethod`             :mod:`eval_libero.methods.ensembles`
``bid``     :class:`~.ensembles.BidirectionalDecodingMethod`        :mod:`eval_libero.methods.ensembles`
``sg``      :class:`~.guided.SelfGuidanceMethod`                    :mod:`eval_libero.methods.guided`
``ac``      :class:`~.adaptive.AdaptiveChunkingMethod`              :mod:`eval_libero.methods.adaptive`
``sg+ac``   :class:`~.guided.SelfGuidedACMethod`                    :mod:`eval_libero.methods.guided`
``ag``      :class:`~.guided.AutoGuidanceMethod`                    :mod:`eval_libero.methods.guided`
``rtc``     :class:`~.realtime_chunking.RealTimeChunkingMethod`     :mod:`eval_libero.methods.realtime_chunking`
==========  ======================================================  ============================================

Importing this package imports every module in it, so a method defined in a new module of the package (a subclass
of :class:`~eval_libero.methods.base.Method` decorated with :func:`~eval_libero.methods.base.method`) is
registered without touching any other file. Layer: above ``policies``, below ``run``.
"""

from __future__ import annotations

import importlib
import pkgutil

from eval_libero.methods.adaptive import AC_STATS, PAPER_AC_PARAMS
from eval_libero.methods.base import (
    METHODS,
    RECORD_FORMAT,
    Method,
    check_names,
    from_record,
    method,
    method_names,
    method_spec,
    param,
    register,
)
from eval_libero.methods.open_loop import OL_DEFAULT_H

__all__ = [
    "AC_STATS",
    "METHODS",
    "OL_DEFAULT_H",
    "PAPER_AC_PARAMS",
    "RECORD_FORMAT",
    "Method",
    "check_names",
    "default_params",
    "from_record",
    "method",
    "method_names",
    "method_spec",
    "param",
    "register",
]

for _name in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    importlib.import_module(f"{__name__}.{_name}")


def default_params() -> dict[str, dict[str, object]]:
    """Every method's parameters at their defaults (the YAML ``methods:`` section's defaults)."""
    return {name: cls.parameters() for name, cls in METHODS.items()}
