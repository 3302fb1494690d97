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
earlier is the past. The first call after apply / reset is exactly unguided; the prior noise and DDPM's
per-step noise are drawn for B rows from the same generator as in unguided sampling, so ``w = 0`` is
bit-identical.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from sgac_vla.adapters import class_names
from sgac_vla.diffusion.batching import batch_size, repeat_rows, stack_rows, tile_rows
from sgac_vla.diffusion.branches import (
    check_weak_model,
    claim_policy,
    guidance_lag,
    reject_layers,
    resolve_branch,
)
from sgac_vla.diffusion.recording import CallRecorder
from sgac_vla.guidance import NegativeBranch, NoisedObservation, PastObservation, TimestepShift, guide
from sgac_vla.handle import GuidanceHandle
from sgac_vla.history import ObservationHistory
from sgac_vla.patching import PatchSet

__all__ = ["EpsilonGuidanceHandle", "apply_epsilon_guidance"]

IMAGES_KEY = "observation.images"
STATE_KEY = "observation.state"


class EpsilonGuidanceHandle(GuidanceHandle):
    """Handle of ε guidance on a ``DiffusionPolicy`` (see module docstring).

    Attributes:
        negative: the negative branch.
        recorder: the observations recorded since the last reset.
        trace: one dict per sampled chunk: ``call``, ``path`` (``"unguided"``, ``"batched"``, ``"noised"``,
            ``"timestep"`` or ``"weak"``), ``rows`` (B) and ``w``.
    """

    method = "epsilon"

    def __init__(
        self, policy: Any, patches: PatchSet, w: float, *, negative: NegativeBranch, recorder: CallRecorder
    ) -> None:
        super().__init__(policy, patches, w)
        self.negative = negative
        self.recorder = recorder

    @property
    def history(self) -> ObservationHistory:
        """The recorded observations of the current episode (frames ``(B, ...)``)."""
        return self.recorder.history

    def _reset(self) -> None:
        self.recorder.reset()
        if isinstance(self.negative, NoisedObservation):
            self.negative.reset()

    # ------------------------------------------------------------------ one chunk
    def generate(
        self, original: Callable[..., Tensor], batch: Mapping[str, Any], noise: Tensor | None = None
    ) -> Tensor:
        """Guided ``DiffusionModel.generate_actions(batch, noise)`` through ``original`` (unpatched)."""
        rows = batch_size(batch)
        path = self._choose_path()
        self.record(call=self.recorder.calls, path=path, rows=rows, w=self.w)
        if path == "unguided":
            return original(batch, noise=noise)
        diffusion = self.model.diffusion
        call_patches = PatchSet(f"epsilon guidance call {self.recorder.calls}")
        try:
            with call_patches.installing():
                prepare = diffusion._prepare_global_conditioning
                unet_forward = diffusion.unet.forward
                if path in ("batched", "noised"):
                    negative_batch = self._negative_batch(path, batch)
                    call_patches.setattr(
                        diffusion,
                        "_prepare_global_conditioning",
                        self._stacked_condition(prepare, negative_batch),
                    )
                    call_patches.setattr(diffusion.unet, "forward", self._stacked_unet(unet_forward))
                elif path == "timestep":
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
                return original(batch, noise=noise)
        finally:
            call_patches.restore()

    def _choose_path(self) -> str:
        if self.w == 0:
            return "unguided"
        if isinstance(self.negative, PastObservation):
            if not self.recorder.inside_call or not self.recorder.has_past():
                return "unguided"
            return "batched"
        if isinstance(self.negative, NoisedObservation):
            return "noised"
        if isinstance(self.negative, TimestepShift):
            return "timestep"
        return "weak"

    def _negative_batch(self, path: str, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The negative condition in ``generate_actions``' layout: (B, n_obs_steps, ...) per key."""
        if path == "noised":
            assert isinstance(self.negative, NoisedObservation)
            noised = self.negative.perturb(batch)
            assert isinstance(noised, Mapping)
            return dict(noised)
        history = self.recorder.history
        newest = history.frame(0)
        assert isinstance(newest, Mapping)
        windowed = isinstance(newest.get(STATE_KEY), Tensor) and newest[STATE_KEY].dim() == 3
        past = dict(history.frame(history.delta_t) if windowed else history.window(history.delta_t))
        image_keys = list(self.model.config.image_features)
        if image_keys:
            frames = [past[k].unsqueeze(1) if past[k].dim() == 4 else past[k] for k in image_keys]
            past[IMAGES_KEY] = torch.stack(frames, dim=-4)
        missing = sorted(set(batch) - set(past))
        if missing:
            raise ValueError(f"the recorded past has no {missing} for the diffusion condition")
        return tile_rows({key: past[key] for key in batch}, batch_size(batch))

    # ------------------------------------------------------------------ replacements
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
            return guide(eps[:rows], eps[rows:], self.w)

        return unet

    def _timestep_unet(self, forward: Callable[..., Tensor]) -> Callable[..., Tensor]:
        """One 2B UNet pass over [t; t̃] with the same x and condition."""
        shift = self.negative
        assert isinstance(shift, TimestepShift)
        last = self.model.diffusion.noise_scheduler.config.num_train_timesteps - 1

        def unet(x: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None) -> Tensor:
            rows = x.shape[0]
            steps = torch.as_tensor(timestep, device=x.device).expand(rows) if _scalar(timestep) else timestep
            shifted = shift.shift(steps, t_max=last)
            cond = None if global_cond is None else repeat_rows(global_cond)
            eps = forward(repeat_rows(x), torch.cat([steps, shifted]), global_cond=cond)
            return guide(eps[:rows], eps[rows:], self.w)

        return unet

    def _weak_condition(self, prepare: Callable[..., Tensor], out: list[Tensor]) -> Callable[..., Tensor]:
        weak = self.negative.model  # type: ignore[attr-defined]

        def condition(batch: Mapping[str, Any]) -> Tensor:
            out.append(weak.diffusion._prepare_global_conditioning(batch))
            return prepare(batch)

        return condition

    def _weak_unet(
        self, forward: Callable[..., Tensor], weak_condition: list[Tensor]
    ) -> Callable[..., Tensor]:
        weak = self.negative.model  # type: ignore[attr-defined]

        def unet(x: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None) -> Tensor:
            eps = forward(x, timestep, global_cond=global_cond)
            weak_eps = weak.diffusion.unet(x, timestep, global_cond=weak_condition[-1])
            return guide(eps, weak_eps.to(eps), self.w)

        return unet


def _scalar(timestep: Tensor | int) -> bool:
    return not isinstance(timestep, Tensor) or timestep.dim() == 0


def apply_epsilon_guidance(
    model: Any,
    w: float = 1.0,
    layers: Any = None,
    *,
    negative: str | NegativeBranch = "past",
    delta_t: int | None = None,
    mode: str = "batched",
    scale: float | None = None,
    seed: int | None = None,
    alpha: float | None = None,
    keys: Sequence[str] | None = None,
    weak_model: Any = None,
) -> EpsilonGuidanceHandle:
    """Make a LeRobot ``DiffusionPolicy`` ε-guided, in place.

    Args:
        model: a ``DiffusionPolicy`` (DDPM or DDIM scheduler; ``prediction_type`` ε or sample: the UNet output
            is guided either way).
        w: guidance weight, finite and ≥ 0.
        layers: must be ``None`` (layer selection belongs to ``method="activation"``).
        negative: ``"past"`` (SG, the window one step older), ``"noised"``, ``"timestep"``, ``"weak"`` or a
            :class:`~sgac_vla.guidance.NegativeBranch`.
        delta_t: SG lag Δt in calls (default 1).
        mode: only ``"batched"`` (the UNet has no prefix cache to reuse).
        scale: noise scale (``"noised"``, default 0.1) or timestep shift scale (``"timestep"``, default 2).
        seed: seed of the private noise generator (``"noised"``).
        alpha: exponent of the timestep shift (``"timestep"``).
        keys: observation keys to noise (``"noised"``).
        weak_model: the weaker ``DiffusionPolicy`` with the same inputs and horizon (``"weak"``).

    Returns:
        An :class:`EpsilonGuidanceHandle`; ``remove()`` restores the policy exactly.

    Raises:
        ValueError: ``layers`` given, ``mode`` other than ``"batched"``, bad negative branch or weak model.
        TypeError: ``model`` is not a ``DiffusionPolicy``.
    """
    reject_layers(layers)
    if "DiffusionPolicy" not in class_names(model):
        raise TypeError(f"epsilon guidance supports LeRobot DiffusionPolicy, got {type(model).__name__}")
    if mode != "batched":
        raise ValueError(f"DiffusionPolicy guidance has only mode='batched' (no prefix cache), got {mode!r}")
    branch = resolve_branch(
        negative, delta_t=delta_t, scale=scale, seed=seed, alpha=alpha, keys=keys, weak_model=weak_model
    )
    check_weak_model(model, branch, ("horizon", "n_obs_steps", "n_action_steps", "input_features"))
    history = ObservationHistory(n_obs_steps=model.config.n_obs_steps, delta_t=guidance_lag(branch))
    recorder = CallRecorder(history)
    patches = PatchSet(f"epsilon guidance on {type(model).__name__}")
    handle = EpsilonGuidanceHandle(model, patches, w, negative=branch, recorder=recorder)
    with patches.installing():
        claim_policy(model, patches, handle)
        original_generate = model.diffusion.generate_actions

        def generate_actions(batch: Mapping[str, Any], noise: Tensor | None = None) -> Tensor:
            return handle.generate(original_generate, batch, noise)

        patches.setattr(model.diffusion, "generate_actions", generate_actions)
        patches.setattr(model, "predict_action_chunk", recorder.wrap(model.predict_action_chunk))
        patches.setattr(model, "select_action", recorder.wrap(model.select_action))
        original_reset = model.reset

        def reset() -> None:
            original_reset()
            if handle.active:
                handle.reset()

        patches.setattr(model, "reset", reset)
    return handle
