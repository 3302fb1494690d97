"""ε self-guidance on real (tiny) LeRobot DiffusionPolicy, DDIM and DDPM."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import pytest
import torch
from lerobot_fixtures import DP_KINDS, tiny_policy
from torch import Tensor

from sgac_vla import apply_self_guidance
from sgac_vla.testing.lerobot_policies import make_batch, make_tiny_diffusion

W = 2.0
PATCHED_NAMES = ("select_action", "predict_action_chunk", "reset", "_sgac_guidance_handle")


def assert_unpatched(policy: Any) -> None:
    for name in PATCHED_NAMES:
        assert name not in policy.__dict__, f"policy.{name} is still patched"
    diffusion = policy.diffusion
    for name in ("generate_actions", "_prepare_global_conditioning"):
        assert name not in diffusion.__dict__, f"policy.diffusion.{name} is still patched"
    assert "forward" not in diffusion.unet.__dict__, "the UNet forward is still patched"


@pytest.fixture(params=DP_KINDS)
def dp(request: pytest.FixtureRequest) -> Iterator[Any]:
    """Each DiffusionPolicy scheduler in turn, reset, checked unpatched afterwards."""
    policy = tiny_policy(request.param)
    policy.reset()
    yield policy
    policy.reset()
    assert_unpatched(policy)


def episode(policy: Any, length: int = 6, rows: int = 2, first_seed: int = 0) -> list[dict[str, Tensor]]:
    return [make_batch(policy, rows, seed=first_seed + i) for i in range(length)]


def run_episode(policy: Any, observations: list[dict[str, Tensor]], seed: int = 100) -> Tensor:
    """select_action over the episode (one seed per step): actions (T, B, A)."""
    policy.reset()
    actions = []
    for i, obs in enumerate(observations):
        torch.manual_seed(seed + i)
        actions.append(policy.select_action(dict(obs)))
    return torch.stack(actions)


def window(observations: list[dict[str, Tensor]], last: int, n_obs_steps: int = 2) -> dict[str, Tensor]:
    """Frames ``last − n + 1 … last`` stacked on dim 1 (clamped at 0, as LeRobot's queues warm up)."""
    picks = [max(0, last - n_obs_steps + 1 + j) for j in range(n_obs_steps)]
    return {k: torch.stack([observations[p][k] for p in picks], dim=1) for k in observations[0]}


def reference_sample(
    policy: Any,
    condition: Mapping[str, Tensor],
    negative_eps: Callable[[Tensor, Tensor], Tensor],
    w: float | list[float],
    seed: int,
) -> Tensor:
    """A hand-written guided sampler: ε = (1 + w)·ε(x, t, s_t) − w·ε_neg(x, t), LeRobot's scheduler steps
    (``w`` a list: step k's own weight)."""
    diffusion = policy.diffusion
    scheduler = diffusion.noise_scheduler
    with torch.no_grad():
        cond = diffusion._prepare_global_conditioning(dict(condition))
        torch.manual_seed(seed)
        x = torch.randn(cond.shape[0], policy.config.horizon, policy.config.action_feature.shape[0])
        scheduler.set_timesteps(diffusion.num_inference_steps)
        for k, t in enumerate(scheduler.timesteps):
            steps = torch.full((x.shape[0],), t, dtype=torch.long)
            wk = w[k] if isinstance(w, list) else w
            eps = (1 + wk) * diffusion.unet(x, steps, global_cond=cond) - wk * negative_eps(x, steps)
            x = scheduler.step(eps, t, x).prev_sample
    start = policy.config.n_obs_steps - 1
    return x[:, start : start + policy.config.n_action_steps]


def condition_eps(policy: Any, condition: Mapping[str, Tensor]) -> Callable[[Tensor, Tensor], Tensor]:
    cond = policy.diffusion._prepare_global_conditioning(dict(condition))
    return lambda x, t: policy.diffusion.unet(x, t, global_cond=cond)


# ----------------------------------------------------------------------------------------- correctness
def test_guided_chunk_matches_hand_written_guided_sampler(dp: Any) -> None:
    observations = episode(dp)  # n_action_steps 4: the model runs at steps 0 and 4
    with apply_self_guidance(dp, w=W) as handle:
        actions = run_episode(dp, observations)
        assert [(e.call, e.path) for e in handle.trace] == [(1, "unguided"), (5, "batched")]
    # step 4: current window (o3, o4); the window one step older is (o2, o3)
    expected = reference_sample(
        dp, window(observations, 4), condition_eps(dp, window(observations, 3)), W, 104
    )
    torch.testing.assert_close(actions[4:6].transpose(0, 1), expected[:, :2], rtol=0, atol=1e-5)


@pytest.mark.parametrize("schedule", ["early", "late", "decay"])
def test_a_weight_schedule_guides_each_denoising_step_with_its_own_weight(dp: Any, schedule: str) -> None:
    from sgac_vla.guidance import schedule_factor

    observations = episode(dp)
    with apply_self_guidance(dp, w=W, schedule=schedule):
        actions = run_episode(dp, observations)
    steps = dp.diffusion.num_inference_steps
    weights = [W * schedule_factor(schedule, k / steps) for k in range(steps)]
    assert len(set(weights)) > 1, "the schedule changes the weight across the steps"
    expected = reference_sample(dp, window(observations, 4), condition_eps(dp, window(observations, 3)), weights, 104)
    torch.testing.assert_close(actions[4:6].transpose(0, 1), expected[:, :2], rtol=0, atol=1e-5)
    with apply_self_guidance(dp, w=W, schedule="constant"):
        constant = run_episode(dp, observations)
    with apply_self_guidance(dp, w=W):
        plain = run_episode(dp, observations)
    assert torch.equal(constant, plain), "constant is the unscheduled guidance, bit for bit"
    with pytest.raises(ValueError, match="schedule must be one of constant, early, late, decay"):
        apply_self_guidance(dp, w=W, schedule="cosine")


def test_w0_is_bit_identical_to_the_unwrapped_policy(dp: Any) -> None:
    observations = episode(dp, length=9)
    plain = run_episode(dp, observations)
    with apply_self_guidance(dp, w=0.0):
        assert torch.equal(run_episode(dp, observations), plain)


def test_remove_restores_bit_identical_outputs(dp: Any) -> None:
    observations = episode(dp)
    plain = run_episode(dp, observations)
    handle = apply_self_guidance(dp, w=W)
    guided = run_episode(dp, observations)
    assert torch.equal(guided[:4], plain[:4])  # the first chunk has no past: unguided
    assert not torch.allclose(guided[4:], plain[4:])
    handle.remove()
    handle.remove()
    assert_unpatched(dp)
    assert torch.equal(run_episode(dp, observations), plain)


def test_reset_isolates_episodes(dp: Any) -> None:
    first_episode, second_episode = episode(dp, first_seed=0), episode(dp, first_seed=50)
    with apply_self_guidance(dp, w=W) as handle:
        alone = run_episode(dp, second_episode)
        run_episode(dp, first_episode)
        assert torch.equal(run_episode(dp, second_episode), alone)  # run_episode calls policy.reset()
        dp.reset()
        for obs in first_episode[:3]:
            dp.select_action(dict(obs))
        handle.reset()  # the guidance history restarts; LeRobot's own queues are the policy's business
        dp.reset()
        assert torch.equal(run_episode(dp, second_episode), alone)


def test_one_ddim_step_is_the_weighted_difference_of_two_unguided_chunks() -> None:
    policy = make_tiny_diffusion("DDIM", num_inference_steps=1, clip_sample=False)
    frames = episode(policy, length=3)
    previous, current = window(frames, 1), window(frames, 2)  # windowed (offline) batches
    noise = torch.randn(2, policy.config.horizon, 3, generator=torch.Generator().manual_seed(1))
    unguided_current = policy.predict_action_chunk(current, noise=noise)
    unguided_previous = policy.predict_action_chunk(previous, noise=noise)
    with apply_self_guidance(policy, w=W) as handle:
        policy.predict_action_chunk(previous, noise=noise)
        guided = policy.predict_action_chunk(current, noise=noise)
        assert handle.trace[-1].path == "batched"
    expected = (1 + W) * unguided_current - W * unguided_previous
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)


def test_guided_call_draws_the_same_random_numbers(dp: Any) -> None:
    observations = episode(dp, length=5)
    run_episode(dp, observations)
    after_plain = torch.randn(4)
    with apply_self_guidance(dp, w=W):
        run_episode(dp, observations)
        after_guided = torch.randn(4)
    assert torch.equal(after_plain, after_guided)


# ----------------------------------------------------------------------------------------- other negatives
def test_timestep_negative_matches_the_reference(dp: Any) -> None:
    frames = episode(dp, length=2)
    batch = window(frames, 1)
    with apply_self_guidance(dp, w=W, negative="timestep", scale=0.5) as handle:
        torch.manual_seed(7)
        guided = dp.predict_action_chunk(batch)
        assert handle.trace[-1].path == "timestep"
    eps = condition_eps(dp, batch)
    last = dp.diffusion.noise_scheduler.config.num_train_timesteps - 1

    def shifted(x: Tensor, t: Tensor) -> Tensor:
        return eps(x, torch.clamp(torch.floor(t.double() * 1.5), max=last).long())

    torch.testing.assert_close(guided, reference_sample(dp, batch, shifted, W, seed=7), rtol=0, atol=1e-5)


def test_weak_negative_matches_the_reference(dp: Any) -> None:
    weak = tiny_policy("dp_ddim", seed=3)
    batch = window(episode(dp, length=2), 1)
    with apply_self_guidance(dp, w=W, negative="weak", weak_model=weak) as handle:
        torch.manual_seed(8)
        guided = dp.predict_action_chunk(batch)
        assert handle.trace[-1].path == "weak"
    expected = reference_sample(dp, batch, condition_eps(weak, batch), W, seed=8)
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)
    assert_unpatched(weak)


def test_noised_negative_perturbs_only_the_negative_half(dp: Any) -> None:
    from sgac_vla.guidance import NoisedObservation

    batch = window(episode(dp, length=2), 1)
    with apply_self_guidance(dp, w=W, negative="noised", scale=0.2, seed=4) as handle:
        torch.manual_seed(9)
        guided = dp.predict_action_chunk(batch)
        assert handle.trace[-1].path == "noised"
    noised = NoisedObservation(scale=0.2, seed=4).perturb(batch)
    assert isinstance(noised, Mapping)
    expected = reference_sample(dp, batch, condition_eps(dp, noised), W, seed=9)
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("w", [-1.0, math.nan])
def test_bad_weight_is_rejected_and_nothing_is_patched(dp: Any, w: float) -> None:
    with pytest.raises(ValueError, match="guidance weight"):
        apply_self_guidance(dp, w=w)
    assert_unpatched(dp)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"mode": "cached"}, "only mode='batched'"),
        ({"layers": [0]}, "method='activation'"),
        ({"negative": "weak"}, "weak_model"),
    ],
)
def test_bad_options_are_rejected(dp: Any, options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        apply_self_guidance(dp, w=1.0, **options)
    assert_unpatched(dp)


def test_weak_model_with_another_horizon_is_rejected(dp: Any) -> None:
    other = make_tiny_diffusion("DDIM", horizon=16)
    with pytest.raises(ValueError, match="horizon"):
        apply_self_guidance(dp, w=1.0, negative="weak", weak_model=other)
    assert_unpatched(dp)


def test_unsupported_policy_type_is_rejected() -> None:
    from sgac_vla.diffusion.epsilon import apply_epsilon_guidance

    with pytest.raises(TypeError, match="DiffusionPolicy"):
        apply_epsilon_guidance(torch.nn.Linear(2, 2), w=1.0)


def test_batch_that_differs_from_the_recorded_past_is_rejected(dp: Any) -> None:
    observations = episode(dp, length=2)
    with apply_self_guidance(dp, w=W) as handle:
        dp.select_action(dict(observations[0]))
        with pytest.raises(ValueError, match="observation.environment_state"):
            dp.select_action(
                {k: v for k, v in observations[1].items() if k != "observation.environment_state"}
            )
        with pytest.raises(ValueError, match="observation.state"):
            dp.select_action({**observations[1], "observation.state": torch.zeros(2, 5)})
        assert handle.recorder.calls == 1


def test_guided_chunk_with_a_camera_matches_the_reference() -> None:
    policy = tiny_policy("dp_ddim", image_size=64)  # ResNet-18 encoder, random weights
    observations = episode(policy)

    def condition(last: int) -> dict[str, Tensor]:
        frames = window(observations, last)
        frames["observation.images"] = frames.pop("observation.images.front").unsqueeze(2)  # one camera
        return frames

    with apply_self_guidance(policy, w=W) as handle:
        actions = run_episode(policy, observations)
        assert [e.path for e in handle.trace] == ["unguided", "batched"]
    expected = reference_sample(policy, condition(4), condition_eps(policy, condition(3)), W, 104)
    torch.testing.assert_close(actions[4:6].transpose(0, 1), expected[:, :2], rtol=0, atol=1e-5)
    policy.reset()


def test_guiding_an_already_guided_policy_is_rejected(dp: Any) -> None:
    with apply_self_guidance(dp, w=W), pytest.raises(ValueError, match="already guided"):
        apply_self_guidance(dp, w=0.5, negative="timestep")
    assert_unpatched(dp)


# ------------------------------------------------------------------------------------ registered negatives
def test_registered_negatives_of_each_kind_run_through_epsilon_guidance(dp: Any) -> None:
    from sgac_vla import ObservationNegative, TimestepNegative, register_negative
    from sgac_vla.diffusion.observation_batches import snapshot
    from sgac_vla.guidance import NEGATIVES

    class HalvedState(ObservationNegative):
        name = "halved_state"

        def condition(self, current: Mapping[str, Any], past: Mapping[str, Any] | None) -> Mapping[str, Any]:
            return {k: v * 0.5 if k == "observation.state" else v for k, v in snapshot(current).items()}

    class FixedStep(TimestepNegative):
        name = "fixed_step"

        def shift(self, t: Tensor, t_max: float) -> Tensor:
            return torch.full_like(t, int(t_max))

    register_negative("halved_state", HalvedState)
    register_negative("fixed_step", FixedStep)
    try:
        batch = window(episode(dp, length=2), 1)
        with apply_self_guidance(dp, w=W, negative="halved_state") as handle:
            torch.manual_seed(9)
            guided = dp.predict_action_chunk(batch)
            assert handle.trace[-1].path == "halved_state"
        expected = reference_sample(dp, batch, condition_eps(dp, HalvedState().condition(batch, None)), W, seed=9)
        torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)

        last = dp.diffusion.noise_scheduler.config.num_train_timesteps - 1
        with apply_self_guidance(dp, w=W, negative="fixed_step") as handle:
            torch.manual_seed(9)
            guided = dp.predict_action_chunk(batch)
            assert handle.trace[-1].path == "fixed_step"
        plain = condition_eps(dp, batch)
        expected = reference_sample(dp, batch, lambda x, t: plain(x, torch.full_like(t, last)), W, seed=9)
        torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)
    finally:
        NEGATIVES.pop("halved_state")
        NEGATIVES.pop("fixed_step")


def test_a_registered_negative_that_is_not_a_branch_kind_is_refused(dp: Any) -> None:
    from sgac_vla import register_negative
    from sgac_vla.guidance import NEGATIVES

    register_negative("not_a_branch", lambda **params: object())
    try:
        with pytest.raises(TypeError, match="ObservationNegative, TimestepNegative or ModelNegative, got object"):
            apply_self_guidance(dp, w=W, negative="not_a_branch")
        assert_unpatched(dp)
    finally:
        NEGATIVES.pop("not_a_branch")


def test_reset_of_one_row_makes_only_its_next_call_unguided(dp: Any) -> None:
    """reset(rows=[1]) in a batch of 3: row 1's next guided output is its row of the unguided call (bit for
    bit), rows 0 and 2 keep their past (equal to a run without the reset), and the random draws are unchanged."""
    frames, restart = episode(dp, length=3, rows=3), episode(dp, length=1, rows=3, first_seed=50)
    first, current = window(frames, 1), window(frames, 2)  # windowed (offline) batches
    restarted = {k: torch.cat([v[:1], window(restart, 0)[k][1:2], v[2:]]) for k, v in current.items()}

    def call(batch: Mapping[str, Tensor], seed: int) -> Tensor:
        torch.manual_seed(seed)
        return dp.predict_action_chunk(dict(batch))

    plain = call(restarted, 2)
    after_plain = torch.randn(3)
    with apply_self_guidance(dp, w=W) as handle:
        call(first, 1)
        kept = call(current, 2)
        handle.reset()
        call(first, 1)
        handle.reset(rows=[1])
        guided = call(restarted, 2)
        after_guided = torch.randn(3)
        assert handle.trace[-1].path == "batched" and "rows [1]" in str(handle.trace[-1].reason)
        with pytest.raises(ValueError, match="out of range"):
            handle.reset(rows=[3])
        with pytest.raises(ValueError, match="integer row indices"):
            handle.reset(rows=[0.5])
        handle.reset()
        call(first, 1)
        handle.reset(rows=torch.tensor([False, True, False]))  # a mask works as the indices do
        assert torch.equal(call(restarted, 2), guided)
    assert torch.equal(guided[1], plain[1])
    assert torch.equal(guided[[0, 2]], kept[[0, 2]])
    assert not torch.allclose(guided[[0, 2]], plain[[0, 2]])  # rows 0 and 2 are guided
    assert torch.equal(after_guided, after_plain)
