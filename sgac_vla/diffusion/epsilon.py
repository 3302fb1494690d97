"""ε self-guidance for LeRobot's ``DiffusionPolicy`` (diffusers' DDPM and DDIM schedulers).

LeRobot's sampler loops ``ε = unet(x, t, global_cond)`` and ``x ← scheduler.step(ε, t, x)``, where
``global_cond`` (B, n_obs_steps·F) encodes the observation window the policy conditions on
(``n_obs_steps = 2`` by default). After :func:`apply_epsilon_guidance` every step uses

    ε = ε(x, t, s_t) + w·(ε(x, t, s_t) − ε(x, t, s_neg))          (:func:`sgac_vla.guidance.guide`)

with the UNet run once at 2B. For self-guidance the negative condition is the observation **window one step
older**: the ``n_obs_steps`` frames ending Δt recorded calls before the current one (an
:class:`~sgac_vla.history.ObservationHistory` with the policy's ``n_obs_steps``, warm-up frames repeated as
LeRobot's own queues repeat them). Other negatives: a noised copy of the current window (``"noised"``), a
noisier timestep t̃ (``"timestep"``, clipped to the last training timestep) or a weaker DiffusionPolicy
(``"weak"``).

Observations are recorded at ``select_action`` and ``predict_action_chunk`` (outside calls only). Per-step
observations (state (B, D)) form windows; a batch that already carries windows (state (B, n_obs_steps, D), the
offline ``predict_action_chunk`` use) is taken as the window itself, and the window recorded Δt calls
earlier is the past (``reset(rows=...)``: see :mod:`sgac_vla.diffusion.base`). The first call after apply /
reset is exactly unguided; the prior noise and DDPM's
per-step noise are drawn for B rows from the same generator as in unguided sampling, so ``w = 0`` is
bit-identical.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Unpack

import torch
from torch import Tensor

from sgac_vla.diffusion.base import LeRobotGuidanceHandle, LeRobotGuidanceOptions, lerobot_class, read_options
from sgac_vla.diffusion.observation_batches import batch_size, repeat_rows, stack_cameras, stack_rows, tile_rows
from sgac_vla.guidance import DEFAULT_W, ModelNegative, ObservationNegative, TimestepNegative, guide
from sgac_vla.history import ObservationHistory
from sgac_vla.patching import PatchSet

__all__ = ["EpsilonGuidanceHandle", "apply_epsilon_guidance"]

STATE_KEY = "observation.state"


class EpsilonGuidanceHandle(LeRobotGuidanceHandle):
    """Handle of ε guidance on a ``DiffusionPolicy`` (see module docstring).

    Attributes:
        negative: the negative branch.
        recorder: the observations recorded since the last reset.
        trace: one :class:`~sgac_vla.handle.GuidanceTrace` per sampled chunk (``path``: ``"unguided"``,
            ``"batched"`` or the negative's name).
    """

    method = "epsilon"

    # ------------------------------------------------------------------ one chunk
    def generate(
        self, original: Callable[..., Tensor], batch: Mapping[str, Any], noise: Tensor | None = None
    ) -> Tensor:
        """Guided ``DiffusionModel.generate_actions(batch, noise)`` through ``original`` (unpatched)."""
        rows = batch_size(batch)
        path = self.open_call(rows).path
        kind = self.negative.kind
        if path == "unguided":
            return original(batch, noise=noise)
        plain = self.unguided_rows(lambda: original(batch, noise=noise))  # rows without a past (reset rows)
        diffusion = self.model.diffusion
        call_patches = PatchSet(f"epsilon guidance call {self.recorder.calls}")
        try:
            with call_patches.installing():
                prepare = diffusion._prepare_global_conditioning
                unet_forward = diffusion.unet.forward
                if kind == "observation":
                    negative_batch = self._negative_batch(batch)
                    call_patches.setattr(
                        diffusion,
                        "_prepare_global_conditioning",
                        self._stacked_condition(prepare, negative_batch),
                    )
                    call_patches.setattr(diffusion.unet, "forward", self._stacked_unet(unet_forward))
                elif kind == "timestep":
                    call_patches.setattr(diffusion.unet, "forward", self._timestep_unet(unet_forward))
                else:
                    weak_condition: list[Tensor] = []
                    call_patches.setattr(
                        diffusion,
                        "_prepare_global_conditioning",
                        self._weak_condition(prepare, weak_condition),
                    )
                    call_patches.setattr(
                        diffusion.unet, "forward", self._weak_unet(unet_forward, weak_condition)
                    )
                return self.merge_rows(plain, original(batch, noise=noise))
        finally:
            call_patches.restore()

    def _negative_batch(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The negative condition (an observation-kind branch) in ``generate_actions``' layout:
        (B, n_obs_steps, ...) per key; for SG the window one guidance step older."""
        branch = self.negative
        assert isinstance(branch, ObservationNegative)
        past = self._past_window(batch) if branch.uses_past else None
        return dict(branch.condition(batch, past))

    def _past_window(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        history = self.recorder.history
        newest = history.frame(0)
        assert isinstance(newest, Mapping)
        windowed = isinstance(newest.get(STATE_KEY), Tensor) and newest[STATE_KEY].dim() == 3
        past = dict(history.frame(history.delta_t) if windowed else history.window(history.delta_t))
        past = stack_cameras(past, list(self.model.config.image_features), windowed=True)
        missing = sorted(set(batch) - set(past))
        if missing:
            raise ValueError(f"the recorded past has no {missing} for the diffusion condition")
        return tile_rows({key: past[key] for key in batch}, batch_size(batch))

    # ------------------------------------------------------------------ replacements
    def _progress(self, timestep: Tensor | int) -> float:
        """k / K for the scheduler step at ``timestep`` (the sampler's timesteps run from noisy to clean)."""
        if self.schedule == "constant":
            return 0.0
        steps = [int(t) for t in self.model.diffusion.noise_scheduler.timesteps]
        value = int(timestep if _scalar(timestep) else timestep.reshape(-1)[0])
        if value not in steps:
            raise RuntimeError(f"schedule {self.schedule!r}: timestep {value} is not one of the scheduler's {steps}")
        return steps.index(value) / len(steps)

    @staticmethod
    def _stacked_condition(
        prepare: Callable[..., Tensor], negative: Mapping[str, Any]
    ) -> Callable[..., Tensor]:
        """``global_cond`` of [current; negative]: (2B, G), encoders run once at 2B."""

        def condition(batch: Mapping[str, Any]) -> Tensor:
            return prepare(stack_rows(batch, negative))

        return condition

    def _stacked_unet(self, forward: Callable[..., Tensor]) -> Callable[..., Tensor]:
        """x (B, T, A) with a 2B condition → one 2B UNet pass → guided ε (B, T, A)."""

        def unet(x: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None) -> Tensor:
            rows = x.shape[0]
            steps = torch.as_tensor(timestep, device=x.device).expand(rows) if _scalar(timestep) else timestep
            eps = forward(repeat_rows(x), repeat_rows(steps), global_cond=global_cond)
            return guide(eps[:rows], eps[rows:], self.weight_at(self._progress(timestep)))

        return unet

    def _timestep_unet(self, forward: Callable[..., Tensor]) -> Callable[..., Tensor]:
        """One 2B UNet pass over [t; t̃] with the same x and condition."""
        shift = self.negative
        assert isinstance(shift, TimestepNegative)
        last = self.model.diffusion.noise_scheduler.config.num_train_timesteps - 1

        def unet(x: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None) -> Tensor:
            rows = x.shape[0]
            steps = torch.as_tensor(timestep, device=x.device).expand(rows) if _scalar(timestep) else timestep
            shifted = shift.shift(steps, t_max=last)
            cond = None if global_cond is None else repeat_rows(global_cond)
            eps = forward(repeat_rows(x), torch.cat([steps, shifted]), global_cond=cond)
            return guide(eps[:rows], eps[rows:], self.weight_at(self._progress(timestep)))

        return unet

    def _weak_condition(self, prepare: Callable[..., Tensor], out: list[Tensor]) -> Callable[..., Tensor]:
        assert isinstance(self.negative, ModelNegative)
        weak = self.negative.model

        def condition(batch: Mapping[str, Any]) -> Tensor:
            out.append(weak.diffusion._prepare_global_conditioning(batch))
            return prepare(batch)

        return condition

    def _weak_unet(
        self, forward: Callable[..., Tensor], weak_condition: list[Tensor]
    ) -> Callable[..., Tensor]:
        assert isinstance(self.negative, ModelNegative)
        weak = self.negative.model

        def unet(x: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None) -> Tensor:
            eps = forward(x, timestep, global_cond=global_cond)
            weak_eps = weak.diffusion.unet(x, timestep, global_cond=weak_condition[-1])
            return guide(eps, weak_eps.to(eps), self.weight_at(self._progress(timestep)))

        return unet


def _scalar(timestep: Tensor | int) -> bool:
    return not isinstance(timestep, Tensor) or timestep.dim() == 0


def apply_epsilon_guidance(
    model: Any, w: float = DEFAULT_W, layers: Any = None, **options: Unpack[LeRobotGuidanceOptions]
) -> EpsilonGuidanceHandle:
    """Make a LeRobot ``DiffusionPolicy`` ε-guided, in place.

    Args:
        model: a ``DiffusionPolicy`` (DDPM or DDIM scheduler; ``prediction_type`` ε or sample: the UNet output
            is guided either way).
        w: guidance weight, finite and ≥ 0.
        layers: must be ``None`` (layer selection belongs to ``method="activation"``).
        **options: see :class:`~sgac_vla.diffusion.base.LeRobotGuidanceOptions`; ``mode`` only
            ``"batched"`` (the UNet has no prefix cache to reuse); for ``"weak"`` a DiffusionPolicy with the
            same inputs and horizon; ``schedule`` varies ``w`` over the scheduler's steps.

    Returns:
        An :class:`EpsilonGuidanceHandle`; ``remove()`` restores the policy exactly.

    Raises:
        ValueError: ``layers`` given, ``mode`` other than ``"batched"``, bad negative branch or weak model.
        TypeError: ``model`` is not a ``DiffusionPolicy``, or an unknown option.
    """
    if lerobot_class(model, "epsilon") is None:
        raise TypeError(f"epsilon guidance supports LeRobot DiffusionPolicy, got {type(model).__name__}")
    weak_fields = ("horizon", "n_obs_steps", "n_action_steps", "input_features")
    branch, mode = read_options(model, layers, options, weak_fields=weak_fields)
    if mode != "batched":
        raise ValueError(f"DiffusionPolicy guidance has only mode='batched' (no prefix cache), got {mode!r}")
    history = ObservationHistory(n_obs_steps=model.config.n_obs_steps, delta_t=branch.lag)
    patches = PatchSet(f"epsilon guidance on {type(model).__name__}")
    handle = EpsilonGuidanceHandle(model, patches, w, negative=branch, history=history,
                                   schedule=options.get("schedule", "constant"))
    with patches.installing():
        handle.claim(model)
        original_generate = model.diffusion.generate_actions

        def generate_actions(batch: Mapping[str, Any], noise: Tensor | None = None) -> Tensor:
            return handle.generate(original_generate, batch, noise)

        patches.setattr(model.diffusion, "generate_actions", generate_actions)
        handle.install_recording(
            {"predict_action_chunk": model.predict_action_chunk, "select_action": model.select_action}
        )
    return handle
