"""A cheap keep/replace probe for adaptive chunking: stop a DiffusionPolicy's sampler early when the plan holds.

AC draws a full sample every control step only to compare its head with the plan's, and keeps the plan most of
the time. The probe decides from a partial sample instead. A DDIM step from ``x_t`` also predicts the clean
sample ``x̂₀`` (the scheduler's ``pred_original_sample``). :func:`probed_generate_actions` runs the policy's own
sampler (``diffusion.unet`` and ``diffusion.noise_scheduler``, as ``DiffusionModel.conditional_sample`` does) and,
after ``probe.steps`` of its K steps, asks ``probe.agrees(x̂₀)``:

* agrees: it stops there and returns ``x̂₀`` (the plan is kept; the keep appends ``x̂₀``'s far end): ``steps``
  denoiser evaluations instead of K;
* disagrees: it goes on from the same ``x_t`` with the same noise to the end, so the sample it returns is
  exactly the one the unprobed sampler returns (bit for bit: the same operations in the same order). Replacing
  costs K evaluations, nothing is wasted.

A probe with ``steps >= K`` never stops early. Each call reports the denoiser evaluations it ran (rows × steps),
which is what the harness records as a method's model compute.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from sgac_vla.execution.rules import Probe

__all__ = ["Probe", "probed_generate_actions"]


def _cut(diffusion: Any, sample: Tensor, n_obs_steps: int) -> Tensor:
    start = n_obs_steps - 1
    return sample[:, start : start + int(diffusion.config.n_action_steps)]


@torch.no_grad()
def probed_generate_actions(
    diffusion: Any,
    batch: Mapping[str, Tensor],
    noise: Tensor,
    probe: Probe | None,
    postprocess: Callable[[Tensor], Tensor] | None = None,
) -> tuple[Tensor, int]:
    """``DiffusionModel.generate_actions(batch, noise)`` with an early stop; returns ``(actions, evaluations)``.

    Args:
        diffusion: LeRobot's ``DiffusionModel`` (``policy.diffusion``).
        batch: its inputs, ``observation.state`` ``(B, n_obs_steps, ·)`` etc. (as ``generate_actions`` takes them).
        noise: ``(B, horizon, D)`` initial noise.
        probe: the question and when to ask it; ``None``: the plain sampler.
        postprocess: normalised actions → the units ``probe.agrees`` compares in (``None``: as sampled).

    Returns:
        the normalised actions ``(B, n_action_steps, D)`` (``x̂₀``'s when the probe agreed) and the denoiser
        evaluations run (rows × steps).
    """
    n_obs_steps = int(batch["observation.state"].shape[1])
    global_cond = diffusion._prepare_global_conditioning(dict(batch))
    scheduler = diffusion.noise_scheduler
    scheduler.set_timesteps(diffusion.num_inference_steps)
    sample = noise
    rows = int(sample.shape[0])
    for i, t in enumerate(scheduler.timesteps):
        output = diffusion.unet(
            sample, torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device), global_cond=global_cond
        )
        step = scheduler.step(output, t, sample)
        sample = step.prev_sample
        last = i + 1 == len(scheduler.timesteps)
        if probe is not None and i + 1 == probe.steps and not last:
            guess = _cut(diffusion, step.pred_original_sample, n_obs_steps)
            shown = guess if postprocess is None else postprocess(guess)
            if probe.agrees(shown):
                return guess, rows * (i + 1)
    return _cut(diffusion, sample, n_obs_steps), rows * len(scheduler.timesteps)
