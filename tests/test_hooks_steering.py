"""Activation steering on the OFT-structured reference VLA: batched and cached modes vs hand-run blocks."""

from __future__ import annotations

import copy
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from sgac_vla import GuidanceTrace, apply_self_guidance
from sgac_vla.hooks import ActivationSteeringHandle, current_half, stack_current_past
from sgac_vla.hooks.reference_vla import ReferenceVLA, ReferenceVLAConfig, reference_inputs

CONFIG = ReferenceVLAConfig(hidden_size=32, num_layers=4, num_heads=4, num_kv_heads=2, intermediate_size=64)
PROMPT_LEN = 6


@pytest.fixture(scope="module")
def vla() -> ReferenceVLA:
    torch.manual_seed(0)
    model = ReferenceVLA(CONFIG).eval()
    model.predict_action(
        **reference_inputs(CONFIG, prompt_len=PROMPT_LEN)
    )  # transformers installs its recorders
    return model


def obs(seed: int, batch: int = 1, prompt_len: int = PROMPT_LEN) -> dict[str, Tensor]:
    return reference_inputs(CONFIG, batch=batch, prompt_len=prompt_len, seed=seed)


def hook_snapshot(model: nn.Module) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
    return {name: (tuple(m._forward_hooks), tuple(m._forward_pre_hooks)) for name, m in model.named_modules()}


# ------------------------------------------------------------------------------------- hand-run blocks
def block_calls(vla: ReferenceVLA, inputs: dict[str, Tensor]) -> list[tuple[Tensor, dict[str, Any]]]:
    """(hidden entering block i, the keyword arguments block i was called with), from an unhooked run."""
    calls: list[tuple[Tensor, dict[str, Any]]] = []

    def grab(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        calls.append((args[0], {**kwargs, "past_key_values": None, "use_cache": False}))

    layers = vla.language_model.model.layers
    handles = [layer.register_forward_pre_hook(grab, with_kwargs=True) for layer in layers]
    try:
        vla.predict_action(**inputs)
    finally:
        for handle in handles:
            handle.remove()
    return calls


def head(vla: ReferenceVLA, last: Tensor) -> Tensor:
    hidden = vla.language_model.model.norm(last)[:, vla.action_positions(PROMPT_LEN)]
    return vla.action_head.predict_action(hidden)


def manual_batched(
    vla: ReferenceVLA, current: dict, past: dict, w: float, layers: set[int], positions: Any = slice(None)
) -> Tensor:
    """The paper's update done by hand: both observations through every block, the current one steered."""
    with torch.no_grad():
        calls_c, calls_p = block_calls(vla, current), block_calls(vla, past)
        h_c, h_p = calls_c[0][0], calls_p[0][0]
        for i, layer in enumerate(vla.language_model.model.layers):
            out_c, out_p = layer(h_c, **calls_c[i][1]), layer(h_p, **calls_p[i][1])
            if i in layers:
                out_c = out_c.clone()
                out_c[:, positions] = out_c[:, positions] + w * (out_c[:, positions] - out_p[:, positions])
            h_c, h_p = out_c, out_p
        return head(vla, h_c)


def manual_cached(
    vla: ReferenceVLA, current: dict, previous: dict[int, Tensor] | None, w: float, layers: set[int]
) -> tuple[Tensor, dict[int, Tensor]]:
    """Cached mode's documented recursion: block i is steered by its own pre-steering output of the previous
    (itself steered) call. Returns the chunk and this call's pre-steering outputs."""
    with torch.no_grad():
        calls = block_calls(vla, current)
        hidden, stored = calls[0][0], {}
        for i, layer in enumerate(vla.language_model.model.layers):
            out = layer(hidden, **calls[i][1])
            if i in layers:
                stored[i] = out
                if previous is not None:
                    out = out + w * (out - previous[i])
            hidden = out
        return head(vla, hidden), stored


# -------------------------------------------------------------------------------------- w = 0 / remove
@pytest.mark.parametrize("mode", ["batched", "cached"])
def test_w0_is_bit_identical_to_no_hooks(vla: ReferenceVLA, mode: str) -> None:
    inputs = stack_current_past(obs(1), obs(0)) if mode == "batched" else obs(1)
    plain = vla.predict_action(**inputs)
    with apply_self_guidance(vla, w=0.0, layers="all", mode=mode) as handle:
        first, second = vla.predict_action(**inputs), vla.predict_action(**inputs)
    assert torch.equal(first, plain) and torch.equal(second, plain)
    assert [entry.guided for entry in handle.trace] == [False, False]
    assert handle.trace[-1].reason == "w=0"


@pytest.mark.parametrize("mode", ["batched", "cached"])
def test_remove_restores_hooks_and_outputs(vla: ReferenceVLA, mode: str) -> None:
    inputs = stack_current_past(obs(1), obs(0)) if mode == "batched" else obs(1)
    before, plain = hook_snapshot(vla), vla.predict_action(**inputs)
    handle = apply_self_guidance(vla, w=1.5, layers=[0, -1], mode=mode)
    assert isinstance(handle, ActivationSteeringHandle)
    assert hook_snapshot(vla) != before and len(handle.hook_labels) == 2
    vla.predict_action(**(stack_current_past(obs(2), obs(0)) if mode == "batched" else obs(2)))
    steered = vla.predict_action(**inputs)  # cached: steered by the previous call, obs(2)
    assert not torch.equal(steered, plain)
    handle.remove()
    handle.remove()  # idempotent
    assert hook_snapshot(vla) == before and handle.hook_labels == []
    assert torch.equal(vla.predict_action(**inputs), plain)


def test_exception_inside_the_forward_leaves_no_hooks(vla: ReferenceVLA) -> None:
    before, inputs = hook_snapshot(vla), obs(1)
    plain = vla.predict_action(**inputs)

    def explode(module: nn.Module, args: tuple, output: Tensor) -> None:
        raise RuntimeError("boom inside the forward")

    bomb = vla.language_model.model.layers[3].register_forward_hook(explode)
    try:
        with (
            pytest.raises(RuntimeError, match="boom"),
            apply_self_guidance(vla, w=1.0, layers=[1, 2], mode="cached"),
        ):
            vla.predict_action(**inputs)
    finally:
        bomb.remove()
    assert hook_snapshot(vla) == before
    assert torch.equal(vla.predict_action(**inputs), plain)


def test_odd_batch_in_batched_mode_leaves_no_hooks_after_remove(vla: ReferenceVLA) -> None:
    before = hook_snapshot(vla)
    handle = apply_self_guidance(vla, w=1.0, layers=[1], mode="batched")
    with pytest.raises(ValueError, match="odd batch of 3 rows"):
        vla.predict_action(**obs(0, batch=3))
    handle.remove()
    assert hook_snapshot(vla) == before


def test_removes_exactly_its_own_hooks(vla: ReferenceVLA) -> None:
    block = vla.language_model.model.layers[1]
    seen: list[int] = []
    theirs = block.register_forward_hook(lambda m, a, o: seen.append(1))
    others = list(block._forward_hooks)  # transformers' recorder and ours
    try:
        first = apply_self_guidance(vla, w=1.0, layers=[1], mode="cached")
        first_labels = first.hook_labels
        first.remove()
        second = apply_self_guidance(vla, w=1.0, layers=[1, 2], mode="cached")
        assert first.label(1) != second.label(1) and first.hook_labels == []
        assert not set(first_labels) & set(second.hook_labels) and len(second.hook_labels) == 2
        vla.predict_action(**obs(0))
        vla.predict_action(**obs(1))
        assert second.trace[-1].layers == [1, 2] and len(seen) == 2
        second.remove()
        assert list(block._forward_hooks) == others
    finally:
        theirs.remove()


# ---------------------------------------------------------------------------------------- batched mode
@pytest.mark.parametrize("layers", [[2], [0, 2, 3]], ids=["one-layer", "three-layers"])
def test_batched_equals_manual_two_pass(vla: ReferenceVLA, layers: list[int]) -> None:
    current, past, w = obs(1), obs(0), 1.3
    expected = manual_batched(vla, current, past, w, set(layers))
    with apply_self_guidance(vla, w=w, layers=layers, mode="batched") as handle:
        got = current_half(vla.predict_action(**stack_current_past(current, past)))
    assert torch.allclose(got, expected, atol=1e-5, rtol=0)
    assert not torch.allclose(got, vla.predict_action(**current), atol=1e-4)
    assert handle.trace == [GuidanceTrace(call=0, rows=2, w=w, path="batched", guided=True, layers=layers)]


def test_batched_past_rows_are_the_plain_model(vla: ReferenceVLA) -> None:
    current, past = obs(1), obs(0)
    stacked = stack_current_past(current, past)
    plain = vla.predict_action(**stacked)
    with apply_self_guidance(vla, w=2.0, layers=[1, 2], mode="batched"):
        steered = vla.predict_action(**stacked)
    assert torch.equal(steered[1:], plain[1:])


def test_batched_positions_restrict_steering(vla: ReferenceVLA) -> None:
    current, past, w = obs(1), obs(0), 1.0
    actions = vla.action_positions(PROMPT_LEN)
    expected = manual_batched(vla, current, past, w, {1}, positions=actions)
    with apply_self_guidance(vla, w=w, layers=1, mode="batched", positions=actions):
        got = current_half(vla.predict_action(**stack_current_past(current, past)))
    assert torch.allclose(got, expected, atol=1e-5, rtol=0)
    # an index tensor and a boolean mask select the same tokens as the slice
    seq_len = CONFIG.num_patches + PROMPT_LEN + CONFIG.num_action_tokens + 1
    mask = torch.zeros(seq_len, dtype=torch.bool)
    mask[actions] = True
    for spec in (torch.arange(actions.start, actions.stop), mask):
        with apply_self_guidance(vla, w=w, layers=1, mode="batched", positions=spec):
            again = current_half(vla.predict_action(**stack_current_past(current, past)))
        assert torch.equal(again, got)


def test_positions_after_the_readout_change_nothing_in_a_causal_lm(vla: ReferenceVLA) -> None:
    inputs = stack_current_past(obs(1), obs(0))
    plain = vla.predict_action(**inputs)
    stop_token = [CONFIG.num_patches + PROMPT_LEN + CONFIG.num_action_tokens]  # after every action slot
    with apply_self_guidance(vla, w=3.0, layers="all", mode="batched", positions=stop_token):
        assert torch.equal(vla.predict_action(**inputs), plain)


def test_steered_output_reaches_output_hidden_states(vla: ReferenceVLA) -> None:
    """Hooks are prepended, so transformers' hidden-state recorders see the steered block output."""
    decoder = vla.language_model.model
    embeds = torch.randn(2, 5, CONFIG.hidden_size)
    with torch.no_grad():
        plain = decoder(inputs_embeds=embeds, output_hidden_states=True).hidden_states
        with apply_self_guidance(vla, w=1.0, layers=[0], mode="batched"):
            steered = decoder(inputs_embeds=embeds, output_hidden_states=True).hidden_states
    out_c, out_p = plain[1][:1], plain[1][1:]
    assert torch.allclose(steered[1][:1], out_c + (out_c - out_p), atol=1e-6)


# ----------------------------------------------------------------------------------------- cached mode
def test_cached_single_layer_equals_batched_with_previous_input(vla: ReferenceVLA) -> None:
    episode, w = [obs(s) for s in range(3)], 1.2
    with apply_self_guidance(vla, w=w, layers=[2], mode="cached") as handle:
        chunks = [vla.predict_action(**o) for o in episode]
    assert torch.equal(chunks[0], vla.predict_action(**episode[0]))
    assert handle.trace[0].guided is False and handle.trace[0].reason == "first call of the episode"
    assert [entry.guided for entry in handle.trace[1:]] == [True, True]
    with apply_self_guidance(vla, w=w, layers=[2], mode="batched"):
        for t in (1, 2):
            batched = current_half(vla.predict_action(**stack_current_past(episode[t], episode[t - 1])))
            assert torch.allclose(chunks[t], batched, atol=1e-5, rtol=0)


def test_cached_several_layers_follow_the_documented_recursion(vla: ReferenceVLA) -> None:
    episode, w, layers = [obs(s) for s in range(3)], 0.8, [0, 2]
    with apply_self_guidance(vla, w=w, layers=layers, mode="cached"):
        chunks = [vla.predict_action(**o) for o in episode]
    previous = None
    for t, o in enumerate(episode):
        expected, previous = manual_cached(vla, o, previous, w, set(layers))
        assert torch.allclose(chunks[t], expected, atol=1e-5, rtol=0)
    # ... which is not batched mode: its past rows are never steered
    with apply_self_guidance(vla, w=w, layers=layers, mode="batched"):
        batched = current_half(vla.predict_action(**stack_current_past(episode[2], episode[1])))
    assert (chunks[2] - batched).abs().max() > 1e-4


def test_cached_reset_and_shape_change_are_unsteered(vla: ReferenceVLA) -> None:
    short, long_prompt = obs(0), obs(1, prompt_len=PROMPT_LEN + 2)
    plain_long = vla.predict_action(**long_prompt)
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="cached") as handle:
        vla.predict_action(**short)
        changed = vla.predict_action(**long_prompt)
        assert torch.equal(changed, plain_long)
        assert handle.trace[1].guided is False and handle.trace[1].reason.startswith("shape changed")
        handle.reset()
        assert handle.trace == []
        after_reset = vla.predict_action(**short)
        assert handle.trace[0].reason == "first call of the episode"
        steered_again = vla.predict_action(**obs(2))
        assert handle.trace[1].guided is True
    assert torch.equal(after_reset, vla.predict_action(**short))
    assert not torch.allclose(steered_again, vla.predict_action(**obs(2)), atol=1e-4)


def test_cached_delta_t_two_uses_the_call_two_back(vla: ReferenceVLA) -> None:
    episode, w = [obs(s) for s in range(3)], 1.0
    with apply_self_guidance(vla, w=w, layers=[1], mode="cached", delta_t=2):
        chunks = [vla.predict_action(**o) for o in episode]
    with apply_self_guidance(vla, w=w, layers=[1], mode="batched"):
        warm = current_half(vla.predict_action(**stack_current_past(episode[1], episode[0])))
        lag2 = current_half(vla.predict_action(**stack_current_past(episode[2], episode[0])))
    assert torch.allclose(chunks[1], warm, atol=1e-5, rtol=0)  # warm-up: clamps to the oldest call
    assert torch.allclose(chunks[2], lag2, atol=1e-5, rtol=0)


def test_cached_positions_and_weight_change(vla: ReferenceVLA) -> None:
    episode = [obs(s) for s in range(2)]
    actions = vla.action_positions(PROMPT_LEN)
    plain = vla.predict_action(**episode[1])
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="cached", positions=actions) as handle:
        vla.predict_action(**episode[0])
        handle.w = 0.0
        assert torch.equal(vla.predict_action(**episode[1]), plain)
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="batched", positions=actions):
        batched = current_half(vla.predict_action(**stack_current_past(episode[1], episode[0])))
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="cached", positions=actions):
        vla.predict_action(**episode[0])
        cached = vla.predict_action(**episode[1])
    assert torch.allclose(cached, batched, atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------- dtype / grad
def test_autocast_keeps_dtype_and_w0_is_exact(vla: ReferenceVLA) -> None:
    inputs = stack_current_past(obs(1), obs(0))
    dtypes: dict[str, torch.dtype] = {}

    def probe_as(name: str):
        return vla.language_model.model.layers[1].register_forward_hook(
            lambda m, a, o: dtypes.__setitem__(name, o.dtype)
        )

    with torch.autocast("cpu", dtype=torch.bfloat16):
        probe = probe_as("plain")
        plain = vla.predict_action(**inputs)
        probe.remove()
        with apply_self_guidance(vla, w=0.0, layers=[1], mode="batched"):
            same = vla.predict_action(**inputs)
        with apply_self_guidance(vla, w=1.0, layers=[1], mode="batched"):
            probe = probe_as("steered")  # registered after ours: sees the steered output
            steered = vla.predict_action(**inputs)
            probe.remove()
    assert torch.equal(same, plain) and not torch.equal(steered, plain)
    assert dtypes["steered"] == dtypes["plain"]


def test_bfloat16_model_keeps_dtype(vla: ReferenceVLA) -> None:
    half = copy.deepcopy(vla).to(torch.bfloat16)
    episode = [
        {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in obs(s).items()} for s in (0, 1)
    ]
    plain = half.predict_action(**episode[1])
    with apply_self_guidance(half, w=0.0, layers=[0, 2], mode="cached"):
        half.predict_action(**episode[0])
        assert torch.equal(half.predict_action(**episode[1]), plain)
    with apply_self_guidance(half, w=1.0, layers=[0, 2], mode="cached") as handle:
        half.predict_action(**episode[0])
        steered = half.predict_action(**episode[1])
    assert steered.dtype == torch.bfloat16 and handle.trace[1].guided
    assert not torch.equal(steered, plain)


def test_works_with_gradients(vla: ReferenceVLA) -> None:
    inputs = stack_current_past(obs(1), obs(0))
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="batched"):
        loss = vla(**inputs).square().sum()
        loss.backward()
    grad = vla.action_head.model[1].weight.grad
    assert grad is not None and torch.isfinite(grad).all()
    vla.zero_grad(set_to_none=True)


def _rows(*seeds: int) -> dict[str, Tensor]:
    """A batch whose row i is the one-row observation ``obs(seeds[i])``."""
    parts = [obs(s) for s in seeds]
    return {k: torch.cat([p[k] for p in parts], dim=0) for k in parts[0]}


@pytest.mark.parametrize("delta_t", [1, 2])
def test_cached_reset_of_some_rows_restarts_only_those_rows(vla: ReferenceVLA, delta_t: int) -> None:
    """Two rows; row 1 starts a new episode before the third call. Row 0 is steered as if nothing happened; row 1
    is exactly unsteered on its restart call and then steered from its own new past only, as a handle reset alone
    would steer it (Δt = 2 clamps to the restart as an episode's first calls clamp to its first)."""
    w, layers = 1.0, [1, 2]
    row0, row1 = [10, 11, 12, 13, 14], [20, 21, 30, 31, 32]
    with apply_self_guidance(vla, w=w, layers=layers, mode="cached", delta_t=delta_t) as handle:
        out = []
        for t in range(5):
            if t == 2:
                handle.reset(rows=[1])
            out.append(vla.predict_action(**_rows(row0[t], row1[t])))
        assert [e.guided for e in handle.trace] == [False, True, True, True, True]
    alone: dict[int, list[Tensor]] = {0: [], 1: []}
    for row, seeds in ((0, row0), (1, row1)):
        with apply_self_guidance(vla, w=w, layers=layers, mode="cached", delta_t=delta_t) as handle:
            for t, seed in enumerate(seeds):
                if row == 1 and t == 2:
                    handle.reset()
                alone[row].append(vla.predict_action(**obs(seed)))
    for t in range(5):
        for row in (0, 1):
            assert torch.allclose(out[t][row], alone[row][t][0], atol=1e-5, rtol=0), (t, row)
    assert torch.allclose(out[2][1], vla.predict_action(**obs(row1[2]))[0], atol=1e-6, rtol=0)
    assert not torch.allclose(out[3][1], vla.predict_action(**obs(row1[3]))[0], atol=1e-4)


def test_row_resets_are_checked(vla: ReferenceVLA) -> None:
    with apply_self_guidance(vla, w=1.0, layers=[1], mode="cached") as handle:
        handle.reset(rows=[0, 3])  # nothing called yet: nothing to forget, the rows are still checked
        vla.predict_action(**_rows(1, 2))
        with pytest.raises(ValueError, match=r"out of range for batch size 2"):
            handle.reset(rows=[2])
        with pytest.raises(ValueError, match="must be integer row indices"):
            handle.reset(rows=[0.5])
        with pytest.raises(ValueError, match=r"row mask has shape \(3,\)"):
            handle.reset(rows=torch.tensor([True, False, True]))
        handle.reset(rows=torch.tensor([False, True]))
        vla.predict_action(**_rows(3, 4))
        assert handle.trace[-1].guided is True
        from eval_libero.run.loop import resets_rows

        assert resets_rows(handle), "the harness refills a freed row at once instead of waiting for the wave"
