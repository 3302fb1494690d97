"""The env settings a policy checkpoint may bring (``sgac_env.json``: ``render``, ``image_size``), checked as the
config's ``env.*`` keys are.

Below both :mod:`eval_libero.config` (whose checks of ``env.render`` / ``env.image_size`` these are) and
:mod:`eval_libero.policies` (which reads a checkpoint's file), so neither imports the other for them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["check_env_defaults", "check_image_size", "check_render"]


def check_image_size(v: Any) -> str | None:
    """``None`` for a camera size in pixels (an int >= 8), else what it must be."""
    return None if isinstance(v, int) and not isinstance(v, bool) and v >= 8 else "must be an int >= 8"


def check_render(v: Any) -> str | None:
    """``None`` for a render preset name or a mapping of render passes, else what it must be."""
    from eval_libero.sim.render import RENDER_PRESETS, RenderSettings

    if isinstance(v, str):
        return None if v in RENDER_PRESETS else f"must be one of {', '.join(RENDER_PRESETS)} or a mapping"
    if not isinstance(v, Mapping):
        return f"must be one of {', '.join(RENDER_PRESETS)} or a mapping of reflections / shadows / msaa / mesh_cells"
    try:
        RenderSettings(**v)
    except (TypeError, ValueError) as exc:
        return f"must be a mapping of reflections / shadows / msaa (true / false) and mesh_cells (null / int) ({exc})"
    return None


_CHECKS = {"render": check_render, "image_size": check_image_size}


def check_env_defaults(values: Any, where: str) -> dict[str, Any]:
    """A policy's env defaults (``render``, ``image_size``: :meth:`~eval_libero.policies.PolicySource.env_defaults`)
    checked as the config's ``env.*`` keys are; raises ``ValueError`` naming ``where``, the key and the value."""
    if not isinstance(values, Mapping):
        raise ValueError(f"{where}: must be a mapping of render / image_size, got {values!r}")
    unknown = sorted(set(values) - set(_CHECKS))
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} (expected render, image_size)")
    for key, value in values.items():
        problem = _CHECKS[key](value)
        if problem or value is None:
            raise ValueError(f"{where}: {key} {problem or 'must not be null'}, got {value!r}")
    return dict(values)
