"""NaN observations on the guided LeRobot paths (found by a hostile-input probe), written as the user's calls."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from lerobot_fixtures import tiny_policy

from sgac_vla import apply_self_guidance
from sgac_vla.diffusion.sgac_policy import SGACPolicy
from sgac_vla.testing.lerobot_policies import make_batch


def _poisoned(batch: dict[str, Any]) -> dict[str, Any]:
    bad = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    bad["observation.state"][0, 0] = float("nan")
    return bad


@pytest.mark.parametrize("kind", ["pi0", "dp_ddim"])
def test_a_nan_observation_is_refused_and_does_not_poison_the_next_guided_call(kind: str) -> None:
    policy = tiny_policy(kind)
    first, second = make_batch(policy, 1, seed=1), make_batch(policy, 1, seed=2)
    sgac = SGACPolicy(policy, w=1.5, executor="cl")  # one guided chunk per control step
    try:
        sgac.reset()
        torch.manual_seed(3)
        sgac.select_action(dict(first))
        expected = sgac.select_action(dict(second))  # guided against `first`
        assert sgac.guidance.trace[-1].path == "batched"

        sgac.reset()
        torch.manual_seed(3)
        sgac.select_action(dict(first))
        with pytest.raises(ValueError, match="'observation.state' has NaN or inf values"):
            sgac.select_action(_poisoned(second))
        got = sgac.select_action(dict(second))
    finally:
        sgac.remove()
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_the_policys_own_entry_points_refuse_a_nan_observation() -> None:
    policy = tiny_policy("pi0")
    with apply_self_guidance(policy, w=1.0) as handle:
        policy.reset()
        policy.predict_action_chunk(make_batch(policy, 1, seed=1))
        with pytest.raises(ValueError, match="NaN or inf"):
            policy.predict_action_chunk(_poisoned(make_batch(policy, 1, seed=2)))
        assert handle.recorder.calls == 1  # not recorded: the next call's past is still the clean one
