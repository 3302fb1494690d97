"""Adapter options → negative branch, and the checks both LeRobot adapters share."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sgac_vla.guidance import NegativeBranch, WeakModel, resolve_negative

__all__ = ["resolve_branch", "check_weak_model", "reject_layers"]


def reject_layers(layers: Any) -> None:
    """Velocity / ε guidance acts on the whole model: ``layers`` belongs to activation steering."""
    if layers is not None:
        raise ValueError(
            f"layers={layers!r} selects transformer blocks for activation steering; "
            "pass method='activation' to apply_self_guidance to steer layers"
        )


def resolve_branch(
    negative: str | NegativeBranch,
    *,
    delta_t: int | None,
    scale: float | None,
    seed: int | None,
    alpha: float | None,
    keys: Sequence[str] | None,
    weak_model: Any,
) -> NegativeBranch:
    """The :class:`~sgac_vla.guidance.NegativeBranch` for ``negative`` and its parameters.

    Raises:
        ValueError: unknown branch, a parameter the branch does not take (named in the message), or bad
            values.
    """
    name = negative.name if isinstance(negative, NegativeBranch) else negative
    if delta_t is not None and name != "past":
        raise ValueError(f"delta_t={delta_t!r} only applies to negative='past', got negative={name!r}")
    if weak_model is not None and name != "weak":
        raise ValueError(f"weak_model only applies to negative='weak', got negative={name!r}")
    params: dict[str, Any] = {
        "delta_t": delta_t,
        "scale": scale,
        "seed": seed,
        "alpha": alpha,
        "model": weak_model,
    }
    if keys is not None:
        params["keys"] = tuple(keys)
    return resolve_negative(negative, **params)


def check_weak_model(policy: Any, branch: NegativeBranch, fields: Sequence[str]) -> None:
    """For ``negative="weak"``: the weak policy must have the guided policy's type and these config fields.

    Raises:
        ValueError: another type, or a config field (e.g. ``chunk_size``) that differs (named in the message).
    """
    if not isinstance(branch, WeakModel):
        return
    weak = branch.model
    if type(weak) is not type(policy):
        raise ValueError(
            f"weak_model must be a policy of the same type as the guided one ({type(policy).__name__}), "
            f"got {type(weak).__name__}"
        )
    for field in fields:
        mine, theirs = getattr(policy.config, field), getattr(weak.config, field)
        if mine != theirs:
            raise ValueError(f"weak_model has {field}={theirs!r} but the guided policy has {field}={mine!r}")
