"""Library edges found by a hostile-input probe of the public API, each written as the user's call."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn

from sgac_vla import ClosedLoop, ObservationHistory, OpenLoop, TemporalEnsemble, apply_self_guidance
from sgac_vla.hooks.reference_vla import ReferenceVLA, ReferenceVLAConfig, reference_inputs


def chunks_of(*shapes: tuple[int, int, int]):
    """A chunk policy returning chunks of the given (B, H, D) shapes in turn."""
    queue = [torch.randn(shape) for shape in shapes]
    return lambda obs: queue.pop(0)


def test_a_chunk_too_short_for_h_does_not_poison_the_episode() -> None:
    executor = OpenLoop(chunks_of((1, 4, 7), (1, 16, 7)), h=8)
    with pytest.raises(ValueError, match=r"h=8 must lie in \[1, H=4\]"):
        executor.step(None)
    assert executor.horizon is None  # the rejected chunk's H was not kept
    assert executor.step(None).shape == (1, 7)  # the next, valid chunk runs


@pytest.mark.parametrize("make", [lambda p: OpenLoop(p, h=1), lambda p: TemporalEnsemble(p, lam=0.5)])
def test_an_action_dimension_change_between_chunks_is_refused(make) -> None:
    executor = make(chunks_of((1, 4, 7), (1, 4, 1)))
    executor.step(None)
    with pytest.raises(ValueError, match="action dimension D=1 differs from the D=7"):
        executor.step(None)


def test_a_full_reset_forgets_the_action_dimension() -> None:
    executor = ClosedLoop(chunks_of((1, 4, 7), (1, 4, 3)))
    executor.step(None)
    executor.reset()
    assert executor.step(None).shape == (1, 3)


def test_reset_with_fractional_rows_is_refused_not_rounded() -> None:
    executor = ClosedLoop(chunks_of((2, 4, 7), (2, 4, 7)))
    executor.step(None)
    with pytest.raises(ValueError, match=r"rows must be integer row indices or a \(2,\) bool mask, got \[0.5\]"):
        executor.reset(rows=[0.5])
    history = ObservationHistory()
    history.push(torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"rows must be integer row indices or a \(2,\) bool mask, got \[0.5\]"):
        history.reset(rows=[0.5])


@pytest.fixture(scope="module")
def vla() -> ReferenceVLA:
    torch.manual_seed(0)
    return ReferenceVLA(ReferenceVLAConfig(num_layers=4)).eval()


def test_steering_a_model_twice_is_refused(vla: ReferenceVLA) -> None:
    with (
        apply_self_guidance(vla, w=1.0, layers=[1]),
        pytest.raises(ValueError, match="already guided by ActivationSteeringHandle"),
    ):
        apply_self_guidance(vla, w=1.0, layers=[1])
    with apply_self_guidance(vla, w=1.0, layers=[1]):  # the first handle's removal frees the model
        pass


def test_a_forward_that_raises_mid_stack_keeps_the_per_layer_past_in_step(vla: ReferenceVLA) -> None:
    inputs = [reference_inputs(vla.vla_config, seed=s) for s in range(3)]
    with apply_self_guidance(vla, w=1.5, layers=[0, 2], mode="cached"):
        vla.predict_action(**inputs[0])
        expected = vla.predict_action(**inputs[2])  # the call after call 0, without a failed call between

    armed = [True]

    def explode(module: nn.Module, args: tuple, output: Tensor) -> None:
        if armed[0]:
            raise RuntimeError("boom between the steered blocks")

    with apply_self_guidance(vla, w=1.5, layers=[0, 2], mode="cached") as handle:
        vla.predict_action(**inputs[0])
        bomb = vla.language_model.model.layers[1].register_forward_hook(explode)
        try:
            with pytest.raises(RuntimeError, match="boom"):
                vla.predict_action(**inputs[1])
        finally:
            bomb.remove()
        got = vla.predict_action(**inputs[2])
        assert "raised before block(s) [2]" in str(handle.trace[1].reason)
        assert handle.trace[-1].guided and handle.trace[-1].layers == [0, 2]
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


def test_a_registered_negative_gets_a_clear_error_from_activation_steering(vla: ReferenceVLA) -> None:
    from sgac_vla import ObservationNegative, register_negative
    from sgac_vla.guidance import NEGATIVES

    class Blank(ObservationNegative):
        name = "blank"

        def condition(self, current, past):  # type: ignore[no-untyped-def]
            return {k: v * 0 for k, v in current.items()}

    register_negative("blank", Blank)
    try:
        with pytest.raises(ValueError, match=r"negative 'blank' \(kind 'observation'\) cannot apply"):
            apply_self_guidance(vla, w=1.0, layers=[1], negative="blank")
        with pytest.raises(ValueError, match=r"negative 'blank' \(kind 'observation'\) cannot apply"):
            apply_self_guidance(vla, w=1.0, layers=[1], negative=Blank())
        apply_self_guidance(vla, w=1.0, layers=[1]).remove()  # nothing was left installed
    finally:
        NEGATIVES.pop("blank")
