"""The ``--sgac.*`` guidance flags ``sgac-rollout`` and ``sgac-policy-server`` share, read into the typed
:class:`~sgac_vla.composition.GuidanceConfig` (one validation; errors name the flag and the value).

No ``from __future__ import annotations``: draccus reads these dataclasses' annotations as objects.
"""

from dataclasses import dataclass

from sgac_vla.composition import GuidanceConfig, SettingError
from sgac_vla.guidance import DEFAULT_W

__all__ = ["FLAG_NAMES", "GuidanceFlags", "flag_error"]

FLAG_NAMES: dict[str, str] = {
    "w": "--sgac.w",
    "kind": "--sgac.method",
    "layers": "--sgac.layers",
    "mode": "--sgac.mode",
    "negative": "--sgac.negative",
    "delta_t": "--sgac.delta_t",
    "executor": "--sgac.executor",
    "ac_rule": "--sgac.ac_rule",
    "tau": "--sgac.tau",
    "metric": "--sgac.metric",
    "period": "--sgac.period",
    "h": "--sgac.h",
    "lam": "--sgac.lam",
}
"""How the composition's settings are spelled on the command line."""


def flag_error(err: SettingError) -> ValueError:
    """``err`` with its settings named as ``--sgac.*`` flags."""
    return ValueError(err.render(FLAG_NAMES))


@dataclass
class GuidanceFlags:
    """``--sgac.w`` ``--sgac.method`` ``--sgac.layers`` ``--sgac.mode`` ``--sgac.negative`` ``--sgac.delta_t``.

    Attributes:
        w: guidance weight (≥ 0; 0 runs the plain policy).
        method: ``"auto"`` (velocity for π0/π0.5/SmolVLA, ε for DiffusionPolicy), ``"velocity"``,
            ``"epsilon"`` or ``"activation"`` (activation steering on the policy's transformer blocks; needs
            ``layers``).
        layers: blocks to steer for ``method="activation"`` (negative indices count from the top).
        mode: ``"batched"`` (one 2B pass) or ``"cached"`` (velocity SG reuses the prefix KV cache of s_{t−Δt};
            activation steering reuses the past block outputs); unset: the adapter's default (batched for
            velocity and ε, cached for activation).
        negative: the negative branch (``"past"`` = SG, ``"noised"``, ``"timestep"``).
        delta_t: SG lag Δt in control steps (``negative="past"``).

    Raises:
        ValueError: a bad flag, named (e.g. ``--sgac.w (guidance weight) must be a finite number >= 0``).
    """

    w: float = DEFAULT_W
    method: str = "auto"
    layers: list[int] | None = None
    mode: str | None = None
    negative: str = "past"
    delta_t: int = 1

    def __post_init__(self) -> None:
        self.guidance_config()

    def guidance_config(self) -> GuidanceConfig:
        """The flags as a :class:`~sgac_vla.composition.GuidanceConfig`."""
        try:
            return GuidanceConfig(
                w=self.w,
                kind=self.method,
                negative=self.negative,
                delta_t=self.delta_t,
                mode=self.mode,
                layers=tuple(self.layers) if self.layers else None,
            )
        except SettingError as err:
            raise flag_error(err) from None
