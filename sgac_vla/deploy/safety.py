"""Keeping guided actions inside the range the policy was trained on, before they reach the motors.

Self-guidance extrapolates, ``(1 + w)·cond − w·neg``, so a guided action can leave the range of the
dataset's actions. :class:`ActionClamp` clips every action sent to the robot to per-dimension bounds taken
from the dataset's action statistics (:class:`ActionBounds`) and counts what it clipped. In a LeRobot rollout
it runs as :class:`~sgac_vla.deploy.steps.ActionClampStep`, a step of the robot-side action pipeline, so it
acts on the absolute joint targets (robot units: degrees, gripper 0–100) of both the sync and the RTC
inference engine.

Order of the safety layers on an SO-100 / SO-101::

    policy → postprocessor (unnormalise) → ActionClamp (dataset range) → robot.send_action
                                                                         └ max_relative_target (per step)

LeRobot's ``max_relative_target`` runs inside ``SOFollower.send_action`` after the clamp and is unchanged
by it: the clamp bounds *where* the arm may go, ``max_relative_target`` bounds *how far it moves in one step*.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor

__all__ = [
    "BoundsSource",
    "BOUNDS_SOURCES",
    "ActionBounds",
    "ClampEvent",
    "ActionClamp",
    "NonFiniteAction",
    "action_stats_from_postprocessor",
    "check_finite",
    "clamp_from_postprocessor",
]

class NonFiniteAction(ValueError):
    """An action with NaN or infinite entries: never clamped, never sent (clipping NaN leaves NaN)."""


def check_finite(actions: Tensor, names: Sequence[str] | None = None) -> None:
    """Raise :class:`NonFiniteAction` naming the offending dimensions when ``actions`` ``(..., D)`` is not finite.

    The message names at most the first eight dimensions and never formats the values.
    """
    bad = ~torch.isfinite(actions)
    if not bool(bad.any()):
        return
    dims = bad.reshape(-1, actions.shape[-1]).any(dim=0).nonzero().flatten().tolist()
    label = [names[d] if names is not None and d < len(names) else str(d) for d in dims[:8]]
    more = f" and {len(dims) - 8} more" if len(dims) > 8 else ""
    raise NonFiniteAction(f"non-finite action (NaN or inf) in dimension(s) {', '.join(label)}{more}: refused")


BoundsSource = Literal["minmax", "quantile", "mean_std"]
"""Which of a checkpoint's action statistics give the clamp's bounds (see :data:`BOUNDS_SOURCES`)."""
BOUNDS_SOURCES: tuple[str, ...] = ("minmax", "quantile", "mean_std")
"""The clamp's bound sources: ``minmax`` (the dataset's range), ``quantile`` (its 1st–99th percentiles, ``q01`` /
``q99``) or ``mean_std`` (``mean`` ± ``num_std``·``std``); see :meth:`ActionBounds.from_stats`."""


def _vector(value: Any, what: str) -> Tensor:
    tensor = torch.as_tensor(value, dtype=torch.float64).flatten().cpu()
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{what} contains NaN or inf: {tensor.tolist()}")
    return tensor


@dataclass(frozen=True)
class ActionBounds:
    """Per-dimension action bounds ``low ≤ a ≤ high`` in robot units.

    Attributes:
        names: the action feature names, in tensor order (``"shoulder_pan.pos"``, ...); length D.
        low: lower bounds, shape ``(D,)`` float64.
        high: upper bounds, shape ``(D,)`` float64.
    """

    names: tuple[str, ...]
    low: Tensor
    high: Tensor

    def __post_init__(self) -> None:
        low, high = _vector(self.low, "low bound"), _vector(self.high, "high bound")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "names", tuple(self.names))
        if not (len(self.names) == low.numel() == high.numel()):
            raise ValueError(
                f"bounds need one name per dimension: {len(self.names)} names, low has {low.numel()} values, "
                f"high has {high.numel()}"
            )
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"action names repeat: {list(self.names)}")
        inverted = [n for n, lo, hi in zip(self.names, low.tolist(), high.tolist(), strict=True) if lo > hi]
        if inverted:
            raise ValueError(f"low bound exceeds high bound for {inverted}")

    @property
    def dim(self) -> int:
        return len(self.names)

    @classmethod
    def from_stats(
        cls,
        stats: Mapping[str, Any],
        names: Sequence[str],
        *,
        source: BoundsSource = "minmax",
        margin: float = 0.0,
        num_std: float = 3.0,
    ) -> ActionBounds:
        """Bounds from a LeRobot action-stats dict (``dataset.meta.stats["action"]``).

        Args:
            stats: per-dimension statistics: ``min``/``max``, ``q01``/``q99`` or ``mean``/``std``, each
                ``(D,)``.
            names: the action feature names, in the stats' order.
            source: ``"minmax"`` (the dataset's range, default), ``"quantile"`` (the 1st–99th percentiles)
                or ``"mean_std"`` (mean ± ``num_std``·std).
            margin: widen each side by this fraction of the range ``high − low`` (≥ 0; 0.05 = 5 %).
            num_std: standard deviations for ``source="mean_std"`` (> 0).

        Raises:
            ValueError: unknown ``source``, missing statistics (the message lists the keys present), a
                negative ``margin`` or mismatched lengths.
        """
        if source not in BOUNDS_SOURCES:
            raise ValueError(f"bounds source must be one of {BOUNDS_SOURCES}, got {source!r}")
        if isinstance(margin, bool) or not math.isfinite(float(margin)) or margin < 0:
            raise ValueError(f"clamp margin must be a finite fraction >= 0, got {margin!r}")
        needed = {"minmax": ("min", "max"), "quantile": ("q01", "q99"), "mean_std": ("mean", "std")}[source]
        missing = [k for k in needed if k not in stats]
        if missing:
            raise ValueError(
                f"action stats lack {missing} for bounds source {source!r}; available: {sorted(stats)}"
            )
        if source == "mean_std":
            if not math.isfinite(float(num_std)) or num_std <= 0:
                raise ValueError(f"num_std must be a finite number > 0, got {num_std!r}")
            mean, std = _vector(stats["mean"], "action mean"), _vector(stats["std"], "action std")
            low, high = mean - num_std * std, mean + num_std * std
        else:
            low, high = _vector(stats[needed[0]], f"action {needed[0]}"), _vector(stats[needed[1]], needed[1])
        pad = float(margin) * (high - low)
        return cls(names=tuple(names), low=low - pad, high=high + pad)

    def clip(self, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Clip ``actions`` of shape ``(..., D)``; returns the clipped actions and a ``(..., D)`` bool mask of
        the entries that changed."""
        if actions.shape[-1] != self.dim:
            raise ValueError(f"actions have {actions.shape[-1]} dimensions, the bounds have {self.dim}")
        low, high = self.low.to(actions), self.high.to(actions)
        clipped = torch.minimum(torch.maximum(actions, low), high)
        return clipped, clipped != actions


@dataclass(frozen=True)
class ClampEvent:
    """One clipped action.

    Attributes:
        step: index of the action since the last reset (0-based).
        dims: names of the clipped dimensions.
        requested: the policy's values of those dimensions.
        applied: the values sent instead.
    """

    step: int
    dims: tuple[str, ...]
    requested: tuple[float, ...]
    applied: tuple[float, ...]


@dataclass
class ActionClamp:
    """Clips actions to :class:`ActionBounds` and counts the clips.

    Args:
        bounds: the bounds, or ``None`` to pass actions through (counted, never clipped).
        max_events: :attr:`events` kept (oldest dropped first).

    Attributes:
        actions_seen: actions processed since the last reset.
        actions_clamped: of those, actions with at least one clipped dimension.
        dims_clamped: per dimension, how often it was clipped (``{name: count}``).
        events: one :class:`ClampEvent` per clipped action.
    """

    bounds: ActionBounds | None
    max_events: int = 1000
    actions_seen: int = 0
    actions_clamped: int = 0
    dims_clamped: dict[str, int] = field(default_factory=dict)
    events: list[ClampEvent] = field(default_factory=list)

    def reset(self) -> None:
        """Zero the counters and forget the events."""
        self.actions_seen = 0
        self.actions_clamped = 0
        self.dims_clamped = {}
        self.events.clear()

    def clamp_tensor(self, actions: Tensor) -> Tensor:
        """Clip a batch of actions ``(N, D)`` (or one ``(D,)``); each row counts as one action.

        Raises:
            NonFiniteAction: an entry is NaN or infinite (checked before any clipping or counting).
        """
        check_finite(actions, None if self.bounds is None else self.bounds.names)
        if self.bounds is None:
            self.actions_seen += 1 if actions.dim() == 1 else actions.shape[0]
            return actions
        rows = actions.reshape(-1, actions.shape[-1])
        clipped, changed = self.bounds.clip(rows)
        for row in range(rows.shape[0]):
            self._count(rows[row], clipped[row], changed[row])
        return clipped.reshape(actions.shape)

    def clamp_dict(self, action: Mapping[str, float]) -> dict[str, float]:
        """Clip one robot action ``{name: value}``; names outside the bounds pass unchanged.

        Raises:
            ValueError: the action lacks a bounded dimension (the message names it).
        """
        out = {k: float(v) for k, v in action.items()}
        bad = [k for k, v in out.items() if not math.isfinite(v)]
        if bad:
            raise NonFiniteAction(f"non-finite action (NaN or inf) in {sorted(bad)[:8]}: refused")
        if self.bounds is None:
            self.actions_seen += 1
            return out
        missing = [n for n in self.bounds.names if n not in out]
        if missing:
            raise ValueError(f"action lacks bounded dimensions {missing}; it has {sorted(out)}")
        values = torch.tensor([out[n] for n in self.bounds.names], dtype=torch.float64)
        clipped, changed = self.bounds.clip(values)
        self._count(values, clipped, changed)
        for i, name in enumerate(self.bounds.names):
            out[name] = float(clipped[i])
        return out

    def _count(self, requested: Tensor, applied: Tensor, changed: Tensor) -> None:
        assert self.bounds is not None
        step = self.actions_seen
        self.actions_seen += 1
        if not bool(changed.any()):
            return
        self.actions_clamped += 1
        idx = changed.nonzero().flatten().tolist()
        dims = tuple(self.bounds.names[i] for i in idx)
        for name in dims:
            self.dims_clamped[name] = self.dims_clamped.get(name, 0) + 1
        self.events.append(
            ClampEvent(
                step=step,
                dims=dims,
                requested=tuple(float(requested[i]) for i in idx),
                applied=tuple(float(applied[i]) for i in idx),
            )
        )
        if len(self.events) > self.max_events:
            del self.events[: len(self.events) - self.max_events]

    def summary(self) -> dict[str, Any]:
        """Counts for logs: actions seen / clamped, the clamp rate and the per-dimension counts."""
        rate = self.actions_clamped / self.actions_seen if self.actions_seen else 0.0
        return {
            "enabled": self.bounds is not None,
            "actions_seen": self.actions_seen,
            "actions_clamped": self.actions_clamped,
            "clamp_rate": rate,
            "dims_clamped": dict(self.dims_clamped),
        }


def action_stats_from_postprocessor(postprocessor: Any, key: str = "action") -> dict[str, Tensor]:
    """The action statistics a LeRobot postprocessor unnormalises with (its ``UnnormalizerProcessorStep``).

    Raises:
        ValueError: no unnormaliser step, or it holds no statistics for ``key``.
    """
    from lerobot.processor import UnnormalizerProcessorStep

    steps = [s for s in getattr(postprocessor, "steps", ()) if isinstance(s, UnnormalizerProcessorStep)]
    if not steps:
        raise ValueError(
            "the policy postprocessor has no UnnormalizerProcessorStep: pass action bounds explicitly"
        )
    stats = steps[0].stats or {}
    if key not in stats:
        raise ValueError(f"the policy postprocessor holds no {key!r} statistics (it has {sorted(stats)})")
    return {name: torch.as_tensor(value) for name, value in stats[key].items()}


def clamp_from_postprocessor(
    postprocessor: Any, names: Sequence[str], *, source: str = "minmax", margin: float = 0.0, num_std: float = 3.0
) -> ActionClamp:
    """The clamp a deployment applies: bounds from the action statistics of a checkpoint's postprocessor.

    Args:
        postprocessor: the checkpoint's LeRobot postprocessor (its unnormalizer holds the ``action`` stats).
        names: the action dimensions, in the policy's order (``dataset_features["action"]["names"]``).
        source: :data:`BOUNDS_SOURCES`, or ``"none"`` for a clamp that only counts.
        margin: widen each dimension's range by this fraction.
        num_std: standard deviations for ``source="mean_std"``.

    Raises:
        ValueError: no action statistics in the postprocessor (pass ``source="none"`` to run without a clamp).
    """
    if source == "none":
        return ActionClamp(bounds=None)
    stats = action_stats_from_postprocessor(postprocessor)
    bounds = ActionBounds.from_stats(stats, list(names), source=source, margin=margin, num_std=num_std)
    return ActionClamp(bounds=bounds)
