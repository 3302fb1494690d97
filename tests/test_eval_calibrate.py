"""AC's τ from the policy's own sampling noise, on development-set episodes only."""

from __future__ import annotations

import pytest

from eval_libero.policies import resolve_policy
from eval_libero.run.calibrate import calibrate, main
from sgac_vla.execution import AdaptiveChunkingRule


def test_a_deterministic_policy_calibrates_to_perfect_agreement_and_the_reporting_set_is_refused() -> None:
    source = resolve_policy("scripted", quiet=True)  # its two "samples" are the same chunk
    result = calibrate(source, AdaptiveChunkingRule(gripper=6), [0], [0], h=4, max_steps=12)
    assert result.pairs == 3 and result.tau == pytest.approx(1.0, abs=1e-5)
    assert set(result.quantiles) == {"1%", "5%", "10%", "25%", "50%"}
    with pytest.raises(ValueError, match="development set"):
        calibrate(source, AdaptiveChunkingRule(), [0], [10])
    with pytest.raises(SystemExit):
        main(["--policy", "scripted", "--inits", "12"])
    with pytest.raises(SystemExit):
        main(["--policy", "scripted", "--ac", "[1]"])
