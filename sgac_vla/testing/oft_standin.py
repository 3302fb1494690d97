"""A test stand-in for OpenVLA-OFT's ``OpenVLAForActionPrediction`` (7 B) on the reference VLA's tiny core.

:class:`OFTStandIn` has the real model's attribute layout (decoder blocks at ``language_model.model.layers``),
vocabulary size and ``predict_action(input_ids, unnorm_key, proprio, proprio_projector, action_head,
**kwargs)`` calling convention: batch 1, the empty token 29871 appended, actions un-normalised from
``norm_stats`` (BOUNDS_Q99), returning ``(actions (K, D) numpy, action hidden states (1, K·D, H))``. It is
deliberately *not* named like the real class, so no name-based check can take it for OpenVLA-OFT; activation
steering finds its blocks by attribute path, as it finds the real model's.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from sgac_vla.hooks.reference_vla import L1RegressionActionHead, PrismaticCore, ReferenceVLAConfig

__all__ = ["OFTStandIn", "OPENVLA_VOCAB_SIZE", "OPENVLA_EMPTY_TOKEN_ID", "openvla_standin_config"]

OPENVLA_VOCAB_SIZE = 32064
"""OpenVLA's padded Llama-2 vocabulary (32000 + 64)."""
OPENVLA_EMPTY_TOKEN_ID = 29871
"""The empty token ``''`` OpenVLA-OFT appends after ``"Out:"`` when the prompt does not end with it."""



def openvla_standin_config(**overrides: Any) -> ReferenceVLAConfig:
    """A tiny config with OpenVLA's vocabulary, empty token and LIBERO sizes (K = 8, D = 7, proprio 8)."""
    base = ReferenceVLAConfig(
        hidden_size=32,
        num_layers=2,
        num_heads=4,
        num_kv_heads=2,
        intermediate_size=64,
        vocab_size=OPENVLA_VOCAB_SIZE,
        empty_token_id=OPENVLA_EMPTY_TOKEN_ID,
    )
    return replace(base, **overrides)


def _default_norm_stats(action_dim: int) -> dict[str, dict[str, Any]]:
    return {"reference": {"action": {"q01": [-1.0] * action_dim, "q99": [1.0] * action_dim}}}


class OFTStandIn(PrismaticCore):
    """Test stand-in for OpenVLA-OFT's ``OpenVLAForActionPrediction``: its layout and calling convention.

    Args:
        config: sizes (see :func:`openvla_standin_config`).
        norm_stats: ``{dataset: {"action": {"q01": [...], "q99": [...]}}}`` used to un-normalise actions
            (BOUNDS_Q99, as OFT on LIBERO); default: identity on [-1, 1].
    """

    def __init__(self, config: ReferenceVLAConfig, norm_stats: Mapping[str, Any] | None = None) -> None:
        super().__init__(config)
        self.norm_stats = (
            dict(norm_stats) if norm_stats is not None else _default_norm_stats(config.action_dim)
        )

    def _unnormalize_actions(self, normalized: np.ndarray, unnorm_key: str | None) -> np.ndarray:
        if unnorm_key is None:
            if len(self.norm_stats) != 1:
                raise ValueError(f"pass unnorm_key=, one of {sorted(self.norm_stats)}")
            unnorm_key = next(iter(self.norm_stats))
        if unnorm_key not in self.norm_stats:
            raise ValueError(f"unnorm_key={unnorm_key!r} is not one of {sorted(self.norm_stats)}")
        stats = self.norm_stats[unnorm_key]["action"]
        low, high = np.asarray(stats["q01"]), np.asarray(stats["q99"])
        return 0.5 * (normalized + 1.0) * (high - low + 1e-8) + low

    @torch.no_grad()
    def predict_action(
        self,
        input_ids: Tensor,
        unnorm_key: str | None = None,
        proprio: Tensor | np.ndarray | None = None,
        proprio_projector: nn.Module | None = None,
        action_head: L1RegressionActionHead | None = None,
        **kwargs: Tensor,
    ) -> tuple[np.ndarray, Tensor]:
        """The real model's call: ``predict_action(**inputs, unnorm_key=, proprio=, proprio_projector=,
        action_head=)`` with ``inputs = {"input_ids", "attention_mask", "pixel_values"}`` (batch 1).

        Returns:
            ``(actions, actions_hidden_states)``: un-normalised ``(K, D)`` actions (NumPy, float32 compute)
            and the ``(1, K·D, H)`` action hidden states.
        """
        if action_head is None:
            raise ValueError("this stand-in decodes with OFT's L1 regression head: pass action_head=")
        if proprio is not None:
            proprio = torch.as_tensor(proprio)
        hidden = self.action_hidden_states(
            input_ids, kwargs["pixel_values"], kwargs.get("attention_mask"), proprio, proprio_projector
        )
        config = self.vla_config
        normalized = action_head.predict_action(hidden).reshape(config.chunk_size, config.action_dim)
        actions = self._unnormalize_actions(normalized.float().cpu().numpy(), unnorm_key)
        return actions, hidden
