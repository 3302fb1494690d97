"""The chunk source over a LeRobot policy that :class:`~sgac_vla.diffusion.sgac_policy.SGACPolicy` and the
harness's LeRobot checkpoints share (a :class:`~sgac_vla.composition.ChunkSource`).

Per control step, ``observe(batch)`` gets one observation batch (LeRobot layout, B rows, preprocessed):

* a live velocity / ε guidance handle on the policy records it as the step's observation (so s_{t−Δt} is the
  observation Δt control steps back, also under executors that do not query every step);
* a ``DiffusionPolicy`` gets it in its own observation queues, exactly as its ``select_action`` feeds them
  (cameras stacked, the first frame repeated to fill the window), so the window is the policy's own.

``source(batch)`` then samples one chunk ``(B, H, D)``: π0 / π0.5 / SmolVLA through ``predict_action_chunk``,
a DiffusionPolicy through ``diffusion.generate_actions`` on its queued window (what its
``predict_action_chunk`` does); ``sample(batch, n)`` samples ``n`` per row in one batched call, sample-major
(``(B, n, H, D)``, for BID). ``postprocess`` (e.g. a LeRobot postprocessor) maps chunks to robot units.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from sgac_vla.diffusion.base import LeRobotGuidanceHandle, lerobot_class, supported_names
from sgac_vla.diffusion.observation_batches import batch_size, repeat_rows, stack_cameras

__all__ = ["LeRobotChunks"]

ACTION_KEY = "action"


class LeRobotChunks:
    """Chunks of a LeRobot π0 / π0.5 / SmolVLA / DiffusionPolicy for each control step's observation.

    Args:
        policy: the LeRobot policy.
        postprocess: applied to every chunk (normalised actions → robot units); ``None``: chunks as sampled.
        guidance: the live velocity / ε guidance handle on ``policy`` (or ``None``); a
            :class:`~sgac_vla.composition.Composition` hands it over with :meth:`attach`.

    Raises:
        TypeError: ``policy`` is not one of the supported LeRobot policies.
    """

    def __init__(
        self,
        policy: Any,
        postprocess: Callable[[Tensor], Tensor] | None = None,
        guidance: LeRobotGuidanceHandle | None = None,
    ) -> None:
        entry = lerobot_class(policy)
        if entry is None:
            raise TypeError(f"LeRobotChunks supports LeRobot {supported_names()}; got {type(policy).__name__}")
        self.policy = policy
        self.postprocess = postprocess
        self.is_diffusion = entry.adapter == "epsilon"
        self.guidance: LeRobotGuidanceHandle | None = None
        self.attach(guidance)

    def attach(self, handle: Any) -> None:
        """Use ``handle`` (a live guidance handle on :attr:`policy`, or ``None``) from now on: it records every
        observation and marks every query. Handles of other kinds (activation steering hooks the model itself)
        need nothing from the source and are ignored."""
        self.guidance = handle if isinstance(handle, LeRobotGuidanceHandle) else None

    def _handle(self) -> LeRobotGuidanceHandle | None:
        handle = self.guidance
        return handle if handle is not None and handle.active else None

    def reset(self) -> None:
        """New episode: the policy's queues (and, through its chained ``reset``, its guidance's past)."""
        self.policy.reset()

    def observe(self, batch: Mapping[str, Any]) -> None:
        """Record the control step's observation for guidance and the DiffusionPolicy window."""
        handle = self._handle()
        if handle is not None:
            handle.observe(batch)
        if self.is_diffusion:
            from lerobot.policies.utils import populate_queues

            self.policy._queues = populate_queues(self.policy._queues, self._diffusion_layout(batch))

    def __call__(self, batch: Mapping[str, Any], **kwargs: Any) -> Tensor:
        """One chunk per row, ``(B, H, D)``; ``kwargs`` go to ``predict_action_chunk`` of π0 / π0.5 / SmolVLA (RTC's
        ``inference_delay``, ``prev_chunk_left_over``, ``execution_horizon``).

        Raises:
            ValueError: keyword arguments for a DiffusionPolicy (its sampler takes none).
        """
        if kwargs and self.is_diffusion and set(kwargs) != {"probe"}:
            raise ValueError(f"a DiffusionPolicy's sampler takes only probe=, got {sorted(kwargs)}")
        if kwargs and not self.is_diffusion and "probe" in kwargs:
            raise ValueError("probe= (AC's early stop) needs a DiffusionPolicy's DDIM sampler")
        return self._chunks(self.policy, batch, 1, **kwargs)

    def sample(self, batch: Mapping[str, Any], n: int) -> Tensor:
        """``n`` chunks per row from one batched call, ``(B, n, H, D)``."""
        chunks = self._chunks(self.policy, batch, n)  # (n·B, H, D), sample-major
        return chunks.view(n, batch_size(batch), *chunks.shape[1:]).transpose(0, 1)

    def sample_with(self, model: Any, batch: Mapping[str, Any], n: int) -> Tensor:
        """``n`` chunks per row from another ``model`` of the same type and features (BID's weak policy)
        on this policy's inputs, ``(B, n, H, D)``."""
        chunks = self._chunks(model, batch, n)
        return chunks.view(n, batch_size(batch), *chunks.shape[1:]).transpose(0, 1)

    # ------------------------------------------------------------------ internals
    def _diffusion_layout(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The batch as DiffusionPolicy's ``select_action`` shapes it: no action, cameras stacked."""
        out = {k: v for k, v in batch.items() if k != ACTION_KEY}
        return stack_cameras(out, list(self.policy.config.image_features))

    def _inputs(self, batch: Mapping[str, Any], copies: int) -> dict[str, Any]:
        if self.is_diffusion:
            queues = self.policy._queues
            batch = {k: torch.stack(list(q), dim=1) for k, q in queues.items() if k != ACTION_KEY and len(q)}
            if not batch:
                raise RuntimeError("LeRobotChunks: observe() the control step's observation before sampling")
        else:
            batch = dict(batch)
        return {k: repeat_rows(v, copies) for k, v in batch.items()} if copies > 1 else batch

    @torch.no_grad()
    def _chunks(self, model: Any, batch: Mapping[str, Any], copies: int, **kwargs: Any) -> Tensor:
        inputs = self._inputs(batch, copies)
        handle = self._handle() if model is self.policy else None
        if handle is not None:
            with handle.querying():
                chunk = self._sample(model, inputs, **kwargs)
        else:
            chunk = self._sample(model, inputs, **kwargs)
        return chunk if self.postprocess is None else self.postprocess(chunk)

    def _sample(self, model: Any, inputs: dict[str, Any], **kwargs: Any) -> Tensor:
        if self.is_diffusion and kwargs.get("probe") is not None:
            if self._handle() is not None:
                raise ValueError("probe= (AC's early stop) is not available with guidance yet: the guided sampler "
                                 "has no early stop")
            from sgac_vla.diffusion.probe import probed_generate_actions

            config = model.config
            shape = (batch_size(inputs), int(config.horizon), int(config.action_feature.shape[0]))
            parameter = next(model.parameters())
            noise = torch.randn(shape, dtype=parameter.dtype, device=parameter.device)  # as conditional_sample draws
            chunk, _ = probed_generate_actions(model.diffusion, inputs, noise, kwargs["probe"], self.postprocess)
            return chunk
        if self.is_diffusion:
            return model.diffusion.generate_actions(inputs)
        return model.predict_action_chunk(inputs, **kwargs)
