"""Activation steering across model families: Llama/Gemma/Qwen2 backbones, LoRA (peft), OpenVLA stand-in."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import Tensor, nn

from sgac_vla import apply_self_guidance
from sgac_vla.hooks import current_half, find_blocks, stack_current_past
from sgac_vla.hooks.reference_vla import (
    L1RegressionActionHead,
    MLPProjector,
    ReferenceVLA,
    ReferenceVLAConfig,
    reference_inputs,
)
from sgac_vla.testing.oft_standin import OFTStandIn, openvla_standin_config

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)  # peft 0.22 warns about transformers < 5.6
    from peft import LoraConfig, get_peft_model


def small(backbone: str = "llama") -> ReferenceVLAConfig:
    return ReferenceVLAConfig(backbone=backbone, hidden_size=32, num_layers=3, num_heads=4, num_kv_heads=2)


def build(config: ReferenceVLAConfig) -> ReferenceVLA:
    torch.manual_seed(0)
    return ReferenceVLA(config).eval()


def block_output(model: nn.Module, layer: nn.Module, run) -> Tensor:
    """Output of ``layer`` (after any earlier-registered hooks) during ``run()``."""
    seen: list[Tensor] = []
    probe = layer.register_forward_hook(lambda m, a, o: seen.append(o))
    try:
        run()
    finally:
        probe.remove()
    return seen[0]


@pytest.mark.parametrize("backbone", ["llama", "gemma", "qwen2"])
def test_backbones_cached_matches_batched_and_w0_exact(backbone: str) -> None:
    config = small(backbone)
    vla = build(config)
    episode = [reference_inputs(config, seed=s) for s in range(2)]
    plain = vla.predict_action(**episode[1])
    with apply_self_guidance(vla, w=0.0, layers=[1], mode="cached"):
        vla.predict_action(**episode[0])
        assert torch.equal(vla.predict_action(**episode[1]), plain)
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="cached"):
        vla.predict_action(**episode[0])
        cached = vla.predict_action(**episode[1])
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="batched"):
        batched = current_half(vla.predict_action(**stack_current_past(episode[1], episode[0])))
    assert torch.allclose(cached, batched, atol=1e-5, rtol=0)
    assert not torch.allclose(cached, plain, atol=1e-4)


def test_residual_mlp_tap_equals_output_tap() -> None:
    config = small()
    vla = build(config)
    stacked = stack_current_past(reference_inputs(config, seed=1), reference_inputs(config, seed=0))
    plain = vla.predict_action(**stacked)
    results = {}
    for tap in ("output", "residual_mlp"):
        with apply_self_guidance(vla, w=1.5, layers=[0, 2], mode="batched", tap=tap) as handle:
            results[tap] = vla.predict_action(**stacked)
        assert handle.tap == tap
    with apply_self_guidance(vla, w=0.0, layers=[0, 2], mode="batched", tap="residual_mlp") as handle:
        assert torch.equal(vla.predict_action(**stacked), plain)
    assert len(handle.trace) == 1  # one call: the lowest block's tap opened it
    assert torch.allclose(results["residual_mlp"], results["output"], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="needs a block with post_attention_layernorm"):
        apply_self_guidance(vla, w=1.0, layers=0, tap="residual_mlp", blocks=[nn.Linear(2, 2)])


def lora(model: nn.Module) -> nn.Module:
    config = LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"], init_lora_weights=False)
    torch.manual_seed(1)
    return get_peft_model(model, config)


def test_lora_causal_lm_and_merge_and_unload() -> None:
    config = small()
    peft_lm = lora(build(config).language_model)
    assert find_blocks(peft_lm).path == "base_model.model.model.layers"
    ids = torch.randint(3, config.vocab_size, (2, 7), generator=torch.Generator().manual_seed(0))
    layers = peft_lm.base_model.model.model.layers
    with torch.no_grad():
        plain = block_output(peft_lm, layers[0], lambda: peft_lm(input_ids=ids))
        handle = apply_self_guidance(peft_lm, w=1.0, layers=[0, 1], mode="batched")
        steered = block_output(peft_lm, layers[0], lambda: peft_lm(input_ids=ids))
        assert torch.allclose(steered[:1], plain[:1] + (plain[:1] - plain[1:]), atol=1e-6)
        logits_lora = peft_lm(input_ids=ids).logits
        merged = peft_lm.merge_and_unload()
        assert merged.model.layers is layers  # the blocks (and our hooks on them) survive the merge
        logits_merged = merged(input_ids=ids).logits
        handle.remove()
        with apply_self_guidance(merged, w=1.0, layers=[0, 1], mode="batched") as fresh:
            logits_fresh = merged(input_ids=ids).logits
    assert fresh.stack.path == "model.layers"
    assert torch.allclose(logits_merged, logits_lora, atol=1e-5) and torch.allclose(
        logits_fresh, logits_merged, atol=1e-6
    )
    assert not torch.allclose(logits_merged, merged(input_ids=ids).logits, atol=1e-4)
    assert all(len(layer._forward_hooks) <= 1 for layer in layers)  # at most transformers' own recorder


def test_lora_wrapped_vla_like_oft_finetuning() -> None:
    config = small()
    vla = build(config)
    episode = [reference_inputs(config, seed=s) for s in range(2)]
    plain = vla.predict_action(**episode[1])
    peft_vla = lora(vla)
    with apply_self_guidance(peft_vla, w=0.0, layers=-1, mode="cached") as handle:
        peft_vla.predict_action(**episode[0])
        lora_plain = peft_vla.predict_action(**episode[1])
    assert handle.stack.blocks is vla.language_model.model.layers  # PeftModel forwards attribute lookups
    assert not torch.allclose(lora_plain, plain, atol=1e-5)  # the adapters are active
    with apply_self_guidance(peft_vla, w=1.0, layers=-1, mode="cached"):
        peft_vla.predict_action(**episode[0])
        steered = peft_vla.predict_action(**episode[1])
    assert not torch.allclose(steered, lora_plain, atol=1e-4)


def test_openvla_standin_layout_and_call() -> None:
    config = openvla_standin_config()
    torch.manual_seed(0)
    vla = OFTStandIn(config).eval()
    proprio_projector, action_head = MLPProjector(config.proprio_dim, 32), L1RegressionActionHead(32, 7, 8)
    assert find_blocks(vla).path == "language_model.model.layers"

    def call(seed: int):
        inputs = reference_inputs(config, seed=seed, prompt_len=9)
        proprio = inputs.pop("proprio")
        return vla.predict_action(
            **inputs,
            unnorm_key="reference",
            proprio=proprio,
            proprio_projector=proprio_projector,
            action_head=action_head,
        )

    plain, hidden = call(1)
    assert plain.shape == (8, 7) and hidden.shape == (1, 56, 32)
    positions = vla.action_positions(9 + 1)  # the empty token 29871 is appended to the 9-token prompt
    assert positions == slice(16 + 1 + 9, 16 + 1 + 9 + 56)
    with apply_self_guidance(vla, w=1.0, layers=[0], mode="cached", positions=positions) as handle:
        call(0)
        steered, _ = call(1)
    assert handle.trace[1].guided and not torch.allclose(
        torch.as_tensor(steered), torch.as_tensor(plain), atol=1e-4
    )
    with apply_self_guidance(vla, w=0.0, layers="all", mode="cached", positions=positions):
        call(0)
        assert (call(1)[0] == plain).all()
