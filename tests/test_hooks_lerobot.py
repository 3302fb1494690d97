"""method="activation" on LeRobot's flow policies (π0, π0.5, SmolVLA): steering their VLM blocks."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor

from sgac_vla import ADAPTERS, apply_self_guidance
from sgac_vla.hooks import current_half, find_blocks, stack_current_past
from sgac_vla.testing import lerobot_policies as tiny

pytestmark = pytest.mark.slow


PI_PATH = "model.paligemma_with_expert.paligemma.model.language_model.layers"
SMOLVLA_PATH = "model.vlm_with_expert.vlm.model.text_model.layers"


@pytest.fixture(scope="module")
def pi0() -> Any:
    return tiny.make_tiny_pi0()


@pytest.fixture(scope="module")
def smolvla(tmp_path_factory: pytest.TempPathFactory) -> Any:
    return tiny.make_tiny_smolvla(Path(tmp_path_factory.mktemp("smolvla")), text_depth=3)


def chunk(policy: Any, batch: dict[str, Tensor], seed: int = 7) -> Tensor:
    """One action chunk with the flow sampler's noise fixed by ``seed`` (rows [0, B) draw the same noise
    whether the batch has B or 2B rows)."""
    torch.manual_seed(seed)
    with torch.no_grad():
        return policy.predict_action_chunk(batch)


def default_adapter(policy: Any) -> str:
    ranked = sorted(ADAPTERS.values(), key=lambda a: -a.priority)
    return next(a.name for a in ranked if a.matches(policy, {}))


def check_policy(
    policy: Any, path: str, tap: str, layer: int, batches: Callable[[int], dict[str, Tensor]]
) -> None:
    assert default_adapter(policy) == "velocity"  # velocity guidance stays the default
    assert find_blocks(policy).path == path
    first, second = batches(0), batches(1)
    plain = chunk(policy, second)
    with apply_self_guidance(policy, w=0.0, layers=[layer], method="activation", mode="cached") as handle:
        chunk(policy, first)
        assert torch.equal(chunk(policy, second), plain)
    assert handle.tap == tap and len(handle.trace) == 2  # the VLM prefix runs once per chunk
    with apply_self_guidance(policy, w=1.5, layers=[layer], method="activation", mode="cached") as handle:
        chunk(policy, first)
        cached = chunk(policy, second)
    assert handle.trace[1].guided and not torch.allclose(cached, plain, atol=1e-4)
    with apply_self_guidance(policy, w=1.5, layers=[layer], method="activation", mode="batched"):
        batched = current_half(chunk(policy, stack_current_past(second, first)))
    assert torch.allclose(cached, batched, atol=1e-5, rtol=0)
    assert torch.equal(chunk(policy, second), plain)  # removed


def test_pi0_vlm_blocks(pi0: Any) -> None:
    check_policy(pi0, PI_PATH, "output", 0, lambda seed: tiny.make_batch(pi0, 1, seed=seed))


def test_pi0_last_vlm_block_does_not_reach_the_actions(pi0: Any) -> None:
    """The expert reads only the prefix's KV cache, which block i writes from its *input*: steering the
    output of the last VLM block changes nothing downstream."""
    first, second = tiny.make_batch(pi0, 1, seed=0), tiny.make_batch(pi0, 1, seed=1)
    plain = chunk(pi0, second)
    with apply_self_guidance(pi0, w=3.0, layers=[-1], method="activation", mode="cached") as handle:
        chunk(pi0, first)
        steered = chunk(pi0, second)
    assert handle.trace[1].guided and torch.equal(steered, plain)


def test_pi05_vlm_blocks() -> None:
    pi05 = tiny.make_tiny_pi05()
    check_policy(pi05, PI_PATH, "output", 0, lambda seed: tiny.make_batch(pi05, 1, seed=seed))


def test_smolvla_vlm_blocks(smolvla: Any) -> None:
    check_policy(
        smolvla, SMOLVLA_PATH, "residual_mlp", 1, lambda seed: tiny.make_batch(smolvla, 1, seed=seed)
    )
