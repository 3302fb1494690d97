"""SGAC: a self-guided LeRobot policy driven by a chunk executor, usable wherever a LeRobot policy is.

:class:`SGACPolicy` wraps a π0 / π0.5 / SmolVLA / DiffusionPolicy: it applies self-guidance to it
(:func:`sgac_vla.apply_self_guidance`) and lets an executor from :mod:`sgac_vla.executors` decide, at every
control step, which action to run (adaptive chunking with τ = 0.97 by default: a chunk is sampled every
step and the plan is kept while its next action agrees with the new one). It exposes the LeRobot policy
surface -- ``select_action``, ``predict_action_chunk``, ``reset``, ``config``, ``device``, ``forward`` -- so
it drops into LeRobot's loops (``lerobot_eval``'s rollout, the rollout engines, the async policy server)
unchanged.

``select_action(batch)`` → executor step → (B, D) action; every control step's observation is recorded for
self-guidance, also under executors that do not sample every step (open loop, BID), so s_{t−Δt} is always the
observation Δt control steps back. ``predict_action_chunk(batch, **kwargs)`` is the guided policy's own
(B, H, D) chunk, RTC keyword arguments included.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from sgac_vla.adapters import apply_self_guidance, class_names
from sgac_vla.diffusion.batching import batch_size, repeat_rows
from sgac_vla.executors import ChunkExecutor, make_executor
from sgac_vla.handle import GuidanceHandle

__all__ = ["SGACPolicy"]

_DEFAULT_EXECUTOR_PARAMS: dict[str, dict[str, Any]] = {"ac": {"tau": 0.97}}
_SUPPORTED = ("PI0Policy", "PI05Policy", "SmolVLAPolicy", "DiffusionPolicy")


class SGACPolicy(nn.Module):
    """Self-guidance + a chunk executor around a LeRobot policy.

    Args:
        policy: a LeRobot ``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy`` or ``DiffusionPolicy``; it is
            guided in place until :meth:`remove`.
        w: guidance weight (finite, ≥ 0; ``0`` = the plain policy under the executor).
        executor: executor short name (``"ac"``, ``"cl"``, ``"ol"``, ``"ema"``, ``"bid"``).
        executor_params: its parameters (default for ``"ac"``: ``tau=0.97``; ``"ol"`` needs ``h``; ``"bid"``
            takes ``num_samples`` and gets that many samples per row from one batched policy call).
        **guidance_options: forwarded to :func:`~sgac_vla.apply_self_guidance` (``negative``, ``delta_t``,
            ``mode``...).

    Raises:
        TypeError: ``policy`` is not one of the supported LeRobot policies.
        ValueError: bad ``w``, executor name or parameters.
    """

    def __init__(
        self,
        policy: Any,
        *,
        w: float = 1.0,
        executor: str = "ac",
        executor_params: Mapping[str, Any] | None = None,
        **guidance_options: Any,
    ) -> None:
        names = class_names(policy)
        if not names & set(_SUPPORTED):
            raise TypeError(
                f"SGACPolicy supports LeRobot {', '.join(_SUPPORTED)}; got {type(policy).__name__}"
            )
        super().__init__()
        params = dict(_DEFAULT_EXECUTOR_PARAMS.get(executor, {}))
        params.update(executor_params or {})
        self.num_samples = int(params.get("num_samples", 15)) if executor == "bid" else 1
        self.executor: ChunkExecutor = make_executor(executor, self._sample_chunks, **params)
        self.policy = policy
        self.guidance: GuidanceHandle = apply_self_guidance(policy, w=w, **guidance_options)
        self._is_diffusion = "DiffusionPolicy" in names
        recorder = getattr(self.guidance, "recorder", None)  # velocity / ε handles record observations
        self._step = self._control_step if recorder is None else recorder.wrap(self._control_step)

    # ------------------------------------------------------------------ LeRobot policy surface
    @property
    def config(self) -> Any:
        """The wrapped policy's config (features, chunk size, device...)."""
        return self.policy.config

    @property
    def name(self) -> str:
        """The wrapped policy's LeRobot name (``"pi0"``, ``"smolvla"``, ``"diffusion"``...)."""
        return str(getattr(self.policy, "name", type(self.policy).__name__))

    @property
    def device(self) -> torch.device:
        """Device of the wrapped policy's parameters."""
        return next(self.policy.parameters()).device

    @property
    def w(self) -> float:
        """Guidance weight (settable)."""
        return self.guidance.w

    @w.setter
    def w(self, value: float) -> None:
        self.guidance.w = value

    def reset(self) -> None:
        """New episode: the policy's queues, the guidance history and the executor's plans are cleared."""
        self.policy.reset()
        self.guidance.reset()
        self.executor.reset()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any]) -> Tensor:
        """One control step: the executor's action for the observation ``batch``, shape (B, action_dim)."""
        self.policy.eval()
        return self._step(batch)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """The guided chunk (B, H, action_dim); ``kwargs`` go to the policy (e.g. RTC's ``inference_delay``,
        ``prev_chunk_left_over``, ``execution_horizon``)."""
        self.policy.eval()
        return self.policy.predict_action_chunk(batch, **kwargs)

    def forward(self, batch: dict[str, Any], *args: Any, **kwargs: Any) -> Any:
        """Training forward of the wrapped policy (guidance only changes sampling)."""
        return self.policy.forward(batch, *args, **kwargs)

    def remove(self) -> None:
        """Undo the guidance patches; the wrapped policy is exactly as before. Idempotent."""
        self.guidance.remove()

    # ------------------------------------------------------------------ chunk source of the executor
    def _sample_chunks(self, batch: Mapping[str, Any]) -> Tensor:
        """(B, H, D) chunks, or (B, N, H, D) for BID (N copies of each row in one batched call)."""
        if self.num_samples == 1:
            return self._one_chunk(dict(batch))
        rows = batch_size(batch)
        repeated = {k: repeat_rows(v, self.num_samples) for k, v in batch.items()}
        chunks = self._one_chunk(repeated)  # (N·B, H, D), sample-major
        return chunks.view(self.num_samples, rows, *chunks.shape[1:]).transpose(0, 1)

    def _control_step(self, batch: Mapping[str, Any]) -> Tensor:
        if self._is_diffusion:
            self._queue_diffusion_observation(batch)
        return self.executor.step(batch)

    def _one_chunk(self, batch: dict[str, Any]) -> Tensor:
        if self._is_diffusion:
            batch = self._diffusion_layout(batch)
        return self.policy.predict_action_chunk(batch)

    def _diffusion_layout(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The batch as DiffusionPolicy's ``select_action`` shapes it: no action, cameras stacked."""
        from lerobot.utils.constants import ACTION, OBS_IMAGES

        out = {k: v for k, v in batch.items() if k != ACTION}
        if self.policy.config.image_features:
            out[OBS_IMAGES] = torch.stack([out[k] for k in self.policy.config.image_features], dim=-4)
        return out

    def _queue_diffusion_observation(self, batch: Mapping[str, Any]) -> None:
        """Feed DiffusionPolicy's observation window every control step, as its ``select_action`` does (the
        executor owns the actions). With BID the window holds the N copies of each row the sampler uses."""
        from lerobot.policies.utils import populate_queues

        layout = self._diffusion_layout(batch)
        if self.num_samples > 1:
            layout = {k: repeat_rows(v, self.num_samples) for k, v in layout.items()}
        self.policy._queues = populate_queues(self.policy._queues, layout)

    def describe(self) -> dict[str, Any]:
        """Guidance and executor parameters, for result logs."""
        return {"policy": self.name, "w": self.w, "method": self.guidance.method, **self.executor.describe()}
