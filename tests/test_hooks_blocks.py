"""Block discovery, layer selection, dispatch through ``apply_self_guidance`` and bad input."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from torch import Tensor, nn

from sgac_vla import apply_self_guidance
from sgac_vla.hooks import BLOCK_PATHS, ActivationSteeringHandle, find_blocks, select_layers
from sgac_vla.hooks.reference_vla import BACKBONES, ReferenceVLA, ReferenceVLAConfig


def tiny_lm(backbone: str = "llama", layers: int = 3) -> nn.Module:
    config = ReferenceVLAConfig(
        backbone=backbone, hidden_size=16, num_layers=layers, num_heads=2, num_kv_heads=1
    )
    torch.manual_seed(0)
    return BACKBONES[backbone][1](config.text_config()).eval()


@pytest.mark.parametrize("backbone", ["llama", "gemma", "qwen2"])
def test_finds_hf_decoder_layers(backbone: str) -> None:
    lm = tiny_lm(backbone)
    path, blocks = find_blocks(lm)
    assert path == "model.layers" and blocks is lm.model.layers
    assert find_blocks(lm.model) == ("layers", lm.model.layers)


def test_finds_openvla_layout() -> None:
    vla = ReferenceVLA(ReferenceVLAConfig(hidden_size=16, num_layers=2, num_heads=2, num_kv_heads=1))
    path, blocks = find_blocks(vla)
    assert path == "language_model.model.layers" and blocks is vla.language_model.model.layers


def test_no_blocks_lists_the_paths_tried() -> None:
    with pytest.raises(ValueError) as err:
        find_blocks(nn.Sequential(nn.Linear(2, 2)))
    for path in BLOCK_PATHS:
        assert path in str(err.value) and f"base_model.model.{path}" in str(err.value)
    with pytest.raises(TypeError, match="nn.Module"):
        find_blocks("not a model")


def test_no_blocks_through_apply_self_guidance() -> None:
    with pytest.raises(TypeError, match="does not support Linear"):
        apply_self_guidance(nn.Linear(2, 2), w=1.0, layers=0)
    with pytest.raises(ValueError, match="tried model.layers"):
        apply_self_guidance(nn.Linear(2, 2), w=1.0, layers=0, method="activation")


@pytest.mark.parametrize(
    ("layers", "expected"),
    [
        (0, (0,)),
        (-1, (4,)),
        ([3, -5, 1], (0, 1, 3)),
        (slice(1, None, 2), (1, 3)),
        (range(2), (0, 1)),
        ("all", (0, 1, 2, 3, 4)),
    ],
)
def test_select_layers(layers: object, expected: tuple[int, ...]) -> None:
    assert select_layers(layers, 5) == expected


@pytest.mark.parametrize(
    ("layers", "message"),
    [
        (5, "layer 5 is out of range for a stack of 5 blocks"),
        ([-6], "layer -6 is out of range for a stack of 5 blocks"),
        (None, "needs layers="),
        ("last", "only string accepted is 'all'"),
        (slice(7, 9), "selects no block of a stack of 5 blocks"),
        ([], "is empty"),
        ([1, -4], "names a block twice"),
        ([1.0], "must be ints, got 1.0"),
        (True, "not understood"),
    ],
)
def test_bad_layers(layers: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        select_layers(layers, 5)


def test_dispatch_picks_activation_and_validates_options() -> None:
    lm = tiny_lm()
    with apply_self_guidance(lm, w=0.5, layers=[-1]) as handle:
        assert isinstance(handle, ActivationSteeringHandle) and handle.layers == (2,)
        assert handle.stack.path == "model.layers" and handle.mode == "cached"
    cases = [
        ({"w": -0.1, "layers": 0}, "w must be a finite number >= 0, got -0.1"),
        ({"w": 1.0, "layers": 3}, "out of range for a stack of 3 blocks"),
        ({"w": 1.0, "layers": 0, "mode": "lazy"}, "mode='lazy' is not one of"),
        ({"w": 1.0, "layers": 0, "negative": "noised"}, r"negative 'noised' \(kind 'observation'\) cannot apply"),
        ({"w": 1.0, "layers": 0, "mode": "batched", "delta_t": 2}, "delta_t=2 applies to mode='cached'"),
        ({"w": 1.0, "layers": 0, "mode": "cached", "delta_t": 0}, "delta_t must be an int >= 1"),
        ({"w": 1.0, "layers": 0, "tap": "input"}, "tap='input' is not one of"),
        ({"w": 1.0, "layers": 0, "positions": 1.5}, "positions=1.5 is not understood"),
        ({"w": 1.0, "layers": 0, "positions": []}, "selects no token"),
        ({"w": 1.0, "layers": 0, "positions": torch.zeros(2, 2, dtype=torch.long)}, "1-D integer indices"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            apply_self_guidance(lm, method="activation", **kwargs)
    assert all(len(layer._forward_hooks) == 0 for layer in lm.model.layers)
    with pytest.raises(TypeError, match="unexpected keyword argument 'layer'"):
        apply_self_guidance(lm, w=1.0, layers=0, method="activation", layer=1)


def test_weight_setter_validates() -> None:
    with apply_self_guidance(tiny_lm(), w=1.0, layers=0) as handle:
        with pytest.raises(ValueError, match="got -1"):
            handle.w = -1
        handle.w = 0
        assert handle.w == 0.0


def test_positions_out_of_range_is_reported_at_call_time() -> None:
    lm = tiny_lm()
    with (
        apply_self_guidance(lm, w=1.0, layers=0, positions=[0, 9]),
        pytest.raises(ValueError, match=r"\[9\] are out of range for a sequence of 4 tokens"),
    ):
        lm(input_ids=torch.ones(2, 4, dtype=torch.long))
    assert len(lm.model.layers[0]._forward_hooks) == 0


class TupleBlock(nn.Module):
    """A block returning ``(hidden, extra)``, as older HF layers do."""

    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(4, 4)

    def forward(self, hidden: Tensor) -> tuple[Tensor, str]:
        return self.linear(hidden) + hidden, "extra"


class Stack(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.stages = nn.ModuleList(TupleBlock() for _ in range(3))

    def forward(self, hidden: Tensor) -> Tensor:
        for stage in self.stages:
            hidden, extra = stage(hidden)
            assert extra == "extra"
        return hidden


def test_explicit_blocks_returning_tuples() -> None:
    torch.manual_seed(0)
    model, x = Stack(), torch.randn(4, 3, 4)
    with pytest.raises(ValueError, match="no transformer block stack"):
        apply_self_guidance(model, w=1.0, layers=0, method="activation")
    with torch.no_grad():
        out0 = model.stages[0](x[:2])[0], model.stages[0](x[2:])[0]
        steered = out0[0] + 2.0 * (out0[0] - out0[1])
        expected = model.stages[2](model.stages[1](steered)[0])[0]
        with apply_self_guidance(model, w=2.0, layers=[0], mode="batched", blocks=model.stages) as handle:
            got = model(x)[:2]
    assert handle.stack.path == "blocks=" and torch.allclose(got, expected, atol=1e-6)
    with pytest.raises(TypeError, match="blocks= must be"):
        apply_self_guidance(model, w=1.0, layers=0, blocks="stages")
    with pytest.raises(ValueError, match="blocks= is empty"):
        apply_self_guidance(model, w=1.0, layers=0, blocks=[])


def test_block_with_an_unusable_output_raises() -> None:
    class DictBlock(nn.Module):
        def forward(self, hidden: Tensor) -> dict[str, Tensor]:
            return {"hidden": hidden}

    blocks = nn.ModuleList([DictBlock()])
    with (
        apply_self_guidance(nn.Module(), w=1.0, layers=0, blocks=blocks),
        pytest.raises(TypeError, match="returned dict"),
    ):
        blocks[0](torch.zeros(2, 1, 1))


def test_blocks_module_imports_without_transformers() -> None:
    code = "import sys, sgac_vla.hooks, sgac_vla.hooks.blocks; print('transformers' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.strip() == "False"
