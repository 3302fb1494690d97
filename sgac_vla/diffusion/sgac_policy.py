"""SGAC: a self-guided LeRobot policy driven by a chunk executor, usable wherever a LeRobot policy is.

:class:`SGACPolicy` wraps a π0 / π0.5 / SmolVLA / DiffusionPolicy: it applies self-guidance to it
(:func:`sgac_vla.apply_self_guidance`) and lets an executor from :mod:`sgac_vla.executors` decide, at every
control step, which action to run (adaptive chunking's shipped rule by default: a chunk every 2nd control step,
blended into the plan with λ = 0.5; the paper's rule — a chunk every step, the plan kept while its next action
agrees with the new one — with ``executor_params=dict(PAPER_AC)``). It exposes the LeRobot policy
surface -- ``select_action``, ``predict_action_chunk``, ``reset``, ``config``, ``device``, ``forward`` -- so
it drops into LeRobot's loops (``lerobot_eval``'s rollout, the rollout engines, the async policy server)
unchanged.

It is the :class:`~sgac_vla.composition.Composition` of an :class:`~sgac_vla.composition.SGACConfig` over
the shared :class:`~sgac_vla.diffusion.source.LeRobotChunks` source (the harness runs its LeRobot checkpoints
through the same source). ``select_action(batch)`` → ``Composition.step`` → (B, D) action; every control
step's observation is recorded for self-guidance, also under executors that do not sample every step (open
loop, BID), so s_{t−Δt} is always the observation Δt control steps back. ``predict_action_chunk(batch,
**kwargs)`` is the guided policy's own (B, H, D) chunk, RTC keyword arguments included.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from sgac_vla.composition import Composition, ExecutorConfig, GuidanceConfig, SGACConfig
from sgac_vla.diffusion.base import lerobot_class, supported_names
from sgac_vla.diffusion.source import LeRobotChunks
from sgac_vla.executors import ChunkExecutor
from sgac_vla.guidance import DEFAULT_W
from sgac_vla.handle import GuidanceHandle

__all__ = ["SGACPolicy"]

_GUIDANCE_FIELDS = ("negative", "delta_t", "mode", "layers")


def _config_from_keywords(
    w: float, executor: str, executor_params: Mapping[str, Any] | None, options: Mapping[str, Any]
) -> SGACConfig:
    """The keyword form (``w=``, ``executor=``, ``executor_params=``, ``apply_self_guidance`` options)."""
    options = dict(options)
    fields = {k: options.pop(k) for k in _GUIDANCE_FIELDS if options.get(k) is not None}
    if "layers" in fields and not isinstance(fields["layers"], (list, tuple)):
        fields["layers"] = (fields["layers"],)
    guidance = GuidanceConfig(w=w, kind=options.pop("method", None) or "auto", **fields, options=options)
    return SGACConfig(guidance=guidance, executor=ExecutorConfig(executor, dict(executor_params or {})))


class SGACPolicy(nn.Module):
    """Self-guidance + a chunk executor around a LeRobot policy.

    Args:
        policy: a LeRobot ``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy`` or ``DiffusionPolicy``; it is
            guided in place until :meth:`remove`.
        config: the composition (:class:`~sgac_vla.composition.SGACConfig`); its guidance must not be
            ``None``. Without it, the keyword form below builds one.
        w: guidance weight (finite, ≥ 0; ``0`` = the plain policy under the executor).
        executor: executor short name (``"ac"``, ``"cl"``, ``"ol"``, ``"ema"``, ``"bid"``).
        executor_params: its parameters (defaults: the executor's own, e.g. AC's shipped rule; ``dict(PAPER_AC)``: the
            paper's; ``"ol"`` needs
            ``h``; ``"bid"`` takes ``num_samples`` and gets that many samples per row from one batched call).
        **guidance_options: :func:`~sgac_vla.apply_self_guidance` options (``method``, ``negative``,
            ``delta_t``, ``mode``, ``layers``...).

    Raises:
        TypeError: ``policy`` is not one of the supported LeRobot policies.
        ValueError: bad ``w``, executor name or parameters, or a configuration without guidance.
    """

    def __init__(
        self,
        policy: Any,
        config: SGACConfig | None = None,
        *,
        w: float = DEFAULT_W,
        executor: str = "ac",
        executor_params: Mapping[str, Any] | None = None,
        **guidance_options: Any,
    ) -> None:
        if lerobot_class(policy) is None:
            raise TypeError(f"SGACPolicy supports LeRobot {supported_names()}; got {type(policy).__name__}")
        if config is None:
            config = _config_from_keywords(w, executor, executor_params, guidance_options)
        elif guidance_options or executor_params:
            raise ValueError("pass either config= or the keyword form (w=, executor=, ...), not both")
        if config.guidance is None:
            raise ValueError("SGACPolicy guides its policy: config.guidance must not be None")
        super().__init__()
        self.policy = policy
        self.run: Composition = config.compose(LeRobotChunks(policy), model=policy)

    # ------------------------------------------------------------------ composed parts
    @property
    def executor(self) -> ChunkExecutor:
        """The chunk executor (its trace says which steps queried and replanned)."""
        return self.run.executor

    @property
    def guidance(self) -> GuidanceHandle:
        """The guidance handle on the wrapped policy."""
        assert self.run.guidance is not None, "SGACPolicy.remove() was called"
        return self.run.guidance

    @property
    def sgac_config(self) -> SGACConfig:
        """The composition's configuration."""
        return self.run.config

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
        self.run.reset()

    def drop_queued_actions(self) -> None:
        """Forget the executor's plans (and the wrapped policy's queues), keeping the guidance history: LeRobot
        0.7's engines call it when the task changes mid-episode, so the next step queries a fresh chunk."""
        self.executor.reset()
        drop = getattr(self.policy, "drop_queued_actions", None)
        if callable(drop):
            drop()

    def count_queued_actions(self) -> int:
        """Actions the executor has planned from the current step on (0: the next step queries)."""
        plans = [self.executor.plan(r) for r in range(self.executor.driver.batch_size or 0)]
        return max((0 if p is None else int(p.shape[0]) for p in plans), default=0)

    def chunk_inference_spec(self) -> Any:
        """The wrapped policy's LeRobot ``ChunkPolicySpec`` (guidance changes the chunk's values, not its layout)."""
        return self.policy.chunk_inference_spec()

    def supports_text_generation(self) -> bool:
        """SG + AC drives actions only; LeRobot's text queries are not offered through it."""
        return False

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any]) -> Tensor:
        """One control step: the executor's action for the observation ``batch``, shape (B, action_dim)."""
        self.policy.eval()
        return self.run.step(batch)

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
        if self.run.guidance is not None:
            self.run.guidance.remove()

    def describe(self) -> dict[str, Any]:
        """Guidance and executor parameters, for result logs."""
        return {"policy": self.name, "w": self.w, "method": self.guidance.method, **self.executor.describe()}
