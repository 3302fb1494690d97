"""AC's probe: a DiffusionPolicy's DDIM sampler stops after k steps when the clean-sample prediction agrees with the
plan, and otherwise returns exactly the unprobed sample (real LeRobot DiffusionPolicy, tiny random weights)."""

from __future__ import annotations

import pytest
import torch

from sgac_vla.diffusion.probe import probed_generate_actions
from sgac_vla.execution import AdaptiveChunkingRule, Probe, RowState


def _policy_and_inputs(rows: int = 3):
    from sgac_vla.testing.lerobot_policies import make_tiny_diffusion

    policy = make_tiny_diffusion("DDIM", num_inference_steps=5)
    gen = torch.Generator().manual_seed(1)
    inputs = {
        "observation.state": torch.randn(rows, 2, 4, generator=gen),
        "observation.environment_state": torch.randn(rows, 2, 6, generator=gen),
    }
    noise = torch.randn(rows, 8, 3, generator=gen)
    return policy, inputs, noise


def test_a_probe_that_never_agrees_returns_the_plain_sample_bit_for_bit_and_counts_every_step() -> None:
    policy, inputs, noise = _policy_and_inputs()
    with torch.no_grad():
        plain = policy.diffusion.generate_actions(dict(inputs), noise=noise.clone())
    asked: list[torch.Tensor] = []
    probe = Probe(2, lambda chunk: asked.append(chunk) is not None)  # records the question, answers "replace"
    probed, evals = probed_generate_actions(policy.diffusion, inputs, noise.clone(), probe)
    assert torch.equal(probed, plain), "a disagreeing probe must finish the very same sample"
    assert evals == 3 * 5 and len(asked) == 1 and asked[0].shape == plain.shape
    unprobed, evals = probed_generate_actions(policy.diffusion, inputs, noise.clone(), None)
    assert torch.equal(unprobed, plain) and evals == 15
    late, evals = probed_generate_actions(policy.diffusion, inputs, noise.clone(), Probe(5, lambda c: True))
    assert torch.equal(late, plain) and evals == 15, "a probe at k >= K never stops early"


def test_an_agreeing_probe_stops_after_k_steps_with_the_clean_sample_prediction() -> None:
    policy, inputs, noise = _policy_and_inputs(rows=1)
    seen = []
    shown = lambda x: 10 * x  # noqa: E731 - the units the question is asked in (a postprocessor)
    guess, evals = probed_generate_actions(
        policy.diffusion, inputs, noise, Probe(2, lambda c: seen.append(c) is None), shown
    )
    assert evals == 2 and torch.equal(seen[0], 10 * guess), "agrees() sees the postprocessed prediction"
    plain = policy.diffusion.generate_actions(dict(inputs), noise=noise.clone())
    assert guess.shape == plain.shape and not torch.equal(guess, plain)


def test_the_rule_asks_its_comparison_and_refuses_what_it_cannot_do() -> None:
    rule = AdaptiveChunkingRule.paper(tau=0.97, probe=2)
    assert rule.requests and not rule.sampled
    plan = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    row = RowState(plan=plan.clone(), fresh=False)
    probe = rule.request(row, 0)["probe"]
    assert probe.steps == 2
    assert probe.agrees(torch.tensor([[[1.0, 0.01], [0.0, 1.0]]]))  # the head agrees: keep
    assert not probe.agrees(torch.tensor([[[0.0, 1.0], [1.0, 0.0]]]))
    assert not rule.request(RowState(), 0)["probe"].agrees(plan[None]), "a row without a plan needs a full sample"
    assert not rule.request(None, 0)["probe"].agrees(plan[None])
    assert AdaptiveChunkingRule.paper(tau=0.97).request(row, 0) == {} and not AdaptiveChunkingRule.paper().requests
    with pytest.raises(ValueError, match="latency 0"):
        rule.request(row, 2)
    with pytest.raises(ValueError, match="cannot be combined with confirm"):
        AdaptiveChunkingRule.paper(probe=2, confirm=2)
    with pytest.raises(ValueError, match="probe"):
        AdaptiveChunkingRule.paper(probe=0)
    assert AdaptiveChunkingRule.paper(probe=2).describe()["probe"] == 2
    closed = AdaptiveChunkingRule.paper(tau=float("inf"), probe=2)  # tau = inf: never keeps, so never stops early
    assert not closed.request(row, 0)["probe"].agrees(plan[None])


def test_adaptive_chunking_with_a_probe_over_lerobot_chunks_spends_less_on_keeps() -> None:
    from sgac_vla.diffusion.source import LeRobotChunks
    from sgac_vla.executors import AdaptiveChunking

    policy, inputs, _ = _policy_and_inputs(rows=1)
    source = LeRobotChunks(policy)
    executor = AdaptiveChunking.paper(source, tau=-1.0, probe=1)  # tau = -1: every comparison keeps
    calls = []
    unet = policy.diffusion.unet
    hook = unet.register_forward_pre_hook(lambda module, args: calls.append(args[0].shape[0]))
    try:
        for _ in range(4):
            obs = {k: v[:, -1] for k, v in inputs.items()}
            source.observe(obs)
            action = executor.step(obs)
            assert action.shape == (1, 3)
    finally:
        hook.remove()
    assert len(calls) == 5 + 3 * 1, "the first call samples fully (no plan); each later one stops after 1 step"
    assert executor.trace[-1].replanned.tolist() == [False]
    with pytest.raises(ValueError, match="takes only probe"):
        source(obs, inpaint=1)
