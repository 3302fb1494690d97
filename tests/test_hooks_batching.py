"""Stacking current and past inputs into one 2B batch, and taking outputs apart again."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from transformers.modeling_outputs import BaseModelOutputWithPast

from sgac_vla.hooks import current_half, split_halves, stack_current_past


def test_stacks_tensors_dicts_masks_and_metadata() -> None:
    current = {
        "input_ids": torch.tensor([[1, 5, 6]]),
        "attention_mask": torch.tensor([[1, 1, 0]]),
        "pixel_values": torch.zeros(1, 3, 4, 4),
        "task": ["pick the bowl"],
        "use_cache": False,
    }
    past = {**current, "input_ids": torch.tensor([[1, 7, 8]]), "pixel_values": torch.ones(1, 3, 4, 4)}
    stacked = stack_current_past(current, past)
    assert stacked["input_ids"].tolist() == [[1, 5, 6], [1, 7, 8]]
    assert stacked["attention_mask"].tolist() == [[1, 1, 0], [1, 1, 0]]
    assert stacked["pixel_values"].shape == (2, 3, 4, 4) and stacked["pixel_values"][1].eq(1).all()
    assert stacked["task"] == ["pick the bowl", "pick the bowl"] and stacked["use_cache"] is False
    assert torch.equal(stack_current_past(torch.zeros(2, 3), torch.ones(2, 3))[2:], torch.ones(2, 3))
    assert stack_current_past(np.zeros((1, 2)), np.ones((1, 2))).shape == (2, 2)


@pytest.mark.parametrize(
    ("current", "past", "error", "message"),
    [
        (
            torch.zeros(1, 4),
            torch.zeros(1, 5),
            ValueError,
            r"input: current shape \(1, 4\) != past shape \(1, 5\)",
        ),
        (
            {"a": torch.zeros(1)},
            {"b": torch.zeros(1)},
            ValueError,
            r"current keys \['a'\] != past keys \['b'\]",
        ),
        ({"m": torch.zeros(1, 2)}, {"m": torch.zeros(1, 3)}, ValueError, r"input\['m'\]: current shape"),
        (torch.zeros(1), [0.0], TypeError, "current is a Tensor but past is list"),
        (
            torch.zeros(1, dtype=torch.long),
            torch.zeros(1),
            ValueError,
            "torch.int64 on cpu, past is torch.float32",
        ),
        ("a", "b", TypeError, "cannot stack values of type str that differ"),
    ],
)
def test_stack_rejects_mismatches(current: object, past: object, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        stack_current_past(current, past)


def test_current_half_of_outputs() -> None:
    hidden = torch.arange(8.0).reshape(4, 2)
    output = BaseModelOutputWithPast(last_hidden_state=hidden, hidden_states=(hidden, hidden + 1))
    half = current_half(output)
    assert isinstance(half, BaseModelOutputWithPast)
    assert torch.equal(half.last_hidden_state, hidden[:2]) and torch.equal(
        half.hidden_states[1], hidden[:2] + 1
    )
    current, past = split_halves({"actions": np.arange(4), "extra": None, "pair": [hidden, 3]})
    assert current["actions"].tolist() == [0, 1] and past["actions"].tolist() == [2, 3]
    assert current["extra"] is None and torch.equal(past["pair"][0], hidden[2:]) and past["pair"][1] == 3
    with pytest.raises(ValueError, match=r"output\['x'\]: batch of 3 rows is odd"):
        current_half({"x": torch.zeros(3, 2)})
