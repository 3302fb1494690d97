"""``apply_self_guidance``: one call, dispatched through a registry of adapters.

Built-in adapters (each lives in its own subpackage and is imported only when used, so ``import sgac_vla``
needs neither LeRobot nor transformers):

=============  ==============================================================  ===============================
method         models                                                          module
=============  ==============================================================  ===============================
``velocity``   LeRobot flow-matching policies: ``PI0Policy``, ``PI05Policy``,   ``sgac_vla.diffusion``
               ``SmolVLAPolicy``
``epsilon``    LeRobot ``DiffusionPolicy`` (DDPM / DDIM)                        ``sgac_vla.diffusion``
``activation`` transformer stacks (HF decoders, OpenVLA-OFT, PEFT, or           ``sgac_vla.hooks``
               ``blocks=``): activation steering with forward hooks
=============  ==============================================================  ===============================

Third parties add their own with :func:`register_adapter`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sgac_vla.diffusion.base import lerobot_class, supported_names
from sgac_vla.guidance import DEFAULT_W, check_weight
from sgac_vla.handle import GuidanceHandle

__all__ = ["Adapter", "ADAPTERS", "register_adapter", "apply_self_guidance"]


@dataclass(frozen=True)
class Adapter:
    """A registered adapter.

    Attributes:
        name: the ``method=`` value selecting it.
        kinds: human-readable names of the models it supports (shown in errors).
        matches: ``matches(model, options) -> bool``, cheap, must not import heavy libraries.
        target: ``"module:function"``; the function is called as ``fn(model, w=w, layers=layers, **options)``
            and returns a :class:`GuidanceHandle`.
        priority: higher is tried first during automatic dispatch.
    """

    name: str
    kinds: tuple[str, ...]
    matches: Callable[[Any, dict[str, Any]], bool]
    target: str
    priority: int = 0

    def load(self) -> Callable[..., GuidanceHandle]:
        module, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module), attr)


ADAPTERS: dict[str, Adapter] = {}
"""The registered adapters by ``method=`` name (``velocity``, ``epsilon``, ``activation`` built in); automatic
dispatch tries them by descending :attr:`Adapter.priority`. Add one with :func:`register_adapter`."""


def register_adapter(
    name: str,
    *,
    kinds: tuple[str, ...],
    matches: Callable[[Any, dict[str, Any]], bool],
    target: str,
    priority: int = 0,
    replace: bool = False,
) -> Adapter:
    """Register an adapter under ``name`` (``replace=True`` to override an existing one)."""
    if name in ADAPTERS and not replace:
        raise ValueError(f"adapter {name!r} is already registered")
    adapter = Adapter(name=name, kinds=tuple(kinds), matches=matches, target=target, priority=priority)
    ADAPTERS[name] = adapter
    return adapter


def _is_lerobot(adapter: str) -> Callable[[Any, dict[str, Any]], bool]:
    """Matcher: ``model`` is an instance of a LeRobot class guided by ``adapter`` (see ``LEROBOT_POLICIES``)."""
    return lambda model, options: lerobot_class(model, adapter) is not None


def _has_blocks(model: Any, options: dict[str, Any]) -> bool:
    if options.get("blocks") is not None:
        return True
    from sgac_vla.hooks.blocks import find_blocks  # torch-only module

    try:
        find_blocks(model)
    except (TypeError, ValueError):
        return False
    return True


for _name, _target in (
    ("velocity", "sgac_vla.diffusion.velocity:apply_velocity_guidance"),
    ("epsilon", "sgac_vla.diffusion.epsilon:apply_epsilon_guidance"),
):
    register_adapter(
        _name, kinds=(f"LeRobot {supported_names(_name)}",), matches=_is_lerobot(_name), target=_target, priority=20
    )
register_adapter(
    "activation",
    kinds=("transformer models with a decoder block stack (HF Llama/Gemma/Qwen2, OpenVLA-OFT, PEFT) or blocks=",),
    matches=_has_blocks,
    target="sgac_vla.hooks.steering:apply_activation_steering",
    priority=0,
)


def _supported() -> str:
    return "; ".join(f"{a.name}: {', '.join(a.kinds)}" for a in ADAPTERS.values())


def apply_self_guidance(
    model: Any, w: float = DEFAULT_W, layers: Any = None, *, method: str | None = None, **options: Any
) -> GuidanceHandle:
    """Make ``model`` self-guided in place and return the handle that undoes it.

    Args:
        model: a LeRobot policy (π0, π0.5, SmolVLA, DiffusionPolicy) or a transformer model.
        w: guidance weight, finite and ≥ 0 (``0`` = exactly the unguided model).
        layers: transformer blocks to steer (``method="activation"`` only): ints, negative ints, a slice
            or ``"all"``.
        method: force an adapter (``"velocity"``, ``"epsilon"``, ``"activation"`` or a registered name);
            by default the first adapter, by priority, that recognises ``model``.
        **options: adapter options, e.g. ``negative="past"|"noised"|"timestep"|"weak"``, ``delta_t``,
            ``mode="batched"|"cached"``, ``positions``, ``blocks``.

    Returns:
        A :class:`GuidanceHandle`: ``remove()``, ``reset()``, and a context manager.

    Raises:
        ValueError: bad ``w`` or unknown ``method``.
        TypeError: no adapter supports ``model``.
    """
    w = check_weight(w)
    if method is not None:
        if method not in ADAPTERS:
            raise ValueError(f"unknown guidance method {method!r}; registered: {sorted(ADAPTERS)}")
        adapter = ADAPTERS[method]
    else:
        ranked = sorted(ADAPTERS.values(), key=lambda a: -a.priority)
        adapter = next((a for a in ranked if a.matches(model, options)), None)
        if adapter is None:
            raise TypeError(
                f"apply_self_guidance does not support {type(model).__name__}; supported kinds: {_supported()}"
            )
    return adapter.load()(model, w=w, layers=layers, **options)
