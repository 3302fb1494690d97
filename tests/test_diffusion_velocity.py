"""Velocity self-guidance on real (tiny) LeRobot π0, π0.5 and SmolVLA policies."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import pytest
import torch
from lerobot_fixtures import FLOW_KINDS, tiny_policy
from torch import Tensor

from sgac_vla import apply_self_guidance
from sgac_vla.diffusion.observation_batches import snapshot
from sgac_vla.guidance import NoisedObservation
from sgac_vla.testing.lerobot_policies import make_batch, make_tiny_pi0

W = 1.5
PATCHED_NAMES = (
    "select_action",
    "predict_action_chunk",
    "_get_action_chunk",
    "reset",
    "_sgac_guidance_handle",
)
MODEL_PATCHED_NAMES = ("denoise_step", "sample_noise")


# ----------------------------------------------------------------------------------------- reference sampler
def denoise_context(policy: Any, batch: Mapping[str, Any]) -> dict[str, Any]:
    """What LeRobot's sampler passes to ``denoise_step`` besides x_t and t, from the policy's own parts."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

    model = policy.model
    tokens, masks = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    if type(policy).__name__ == "SmolVLAPolicy":
        images, image_masks = policy.prepare_images(dict(batch))
        state = policy.prepare_state(dict(batch))
        embs, pad, att = model.embed_prefix(images, image_masks, tokens, masks, state=state)
        _, cache = model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        return {"prefix_pad_masks": pad, "past_key_values": cache}
    images, image_masks = policy._preprocess_images(dict(batch))
    embs, pad, att = model.embed_prefix(images, image_masks, tokens, masks)
    _, cache = model.paligemma_with_expert.forward(
        attention_mask=prepare_attention_masks_4d(make_att_2d_masks(pad, att)),
        position_ids=torch.cumsum(pad, dim=1) - 1,
        past_key_values=None,
        inputs_embeds=[embs, None],
        use_cache=True,
    )
    context = {"prefix_pad_masks": pad, "past_key_values": cache}
    if type(policy).__name__ == "PI0Policy":
        context["state"] = policy.prepare_state(dict(batch))
    return context


def num_steps(policy: Any) -> int:
    config = policy.config
    return config.num_steps if hasattr(config, "num_steps") else config.num_inference_steps


def reference_chunk(
    policy: Any,
    batch: Mapping[str, Any],
    negative_velocity: Callable[[Tensor, Tensor], Tensor],
    w: float | Callable[[Tensor], float],
    noise: Tensor,
    **rtc: Any,
) -> Tensor:
    """A hand-written guided Euler loop: v = (1 + w)·v(x, s_t) − w·v_neg(x, t), then LeRobot's unpadding
    (``w`` callable: the weight at flow time t)."""
    from lerobot.policies.common.flow_matching import euler_integrate

    context = denoise_context(policy, batch)
    model = policy.model

    def velocity(x: Tensor, t: Tensor) -> Tensor:
        wt = w(t) if callable(w) else w
        return (1 + wt) * model.denoise_step(**context, x_t=x, timestep=t) - wt * negative_velocity(x, t)

    with torch.no_grad():
        x = euler_integrate(
            velocity,
            noise,
            num_steps(policy),
            rtc_processor=model.rtc_processor,
            rtc_enabled=bool(rtc),
            **rtc,
        )
    return x[:, :, : policy.config.output_features["action"].shape[0]]


def past_velocity(policy: Any, past: Mapping[str, Any]) -> Callable[[Tensor, Tensor], Tensor]:
    context = denoise_context(policy, past)
    return lambda x, t: policy.model.denoise_step(**context, x_t=x, timestep=t)


def prior_noise(policy: Any, rows: int, seed: int) -> Tensor:
    torch.manual_seed(seed)
    return torch.randn(rows, policy.config.chunk_size, policy.config.max_action_dim)


def seeded_chunk(policy: Any, batch: Mapping[str, Any], seed: int, **kwargs: Any) -> Tensor:
    torch.manual_seed(seed)
    return policy.predict_action_chunk(dict(batch), **kwargs)


def assert_unpatched(policy: Any) -> None:
    for name in PATCHED_NAMES:
        assert name not in policy.__dict__, f"policy.{name} is still patched"
    for name in MODEL_PATCHED_NAMES:
        assert name not in policy.model.__dict__, f"policy.model.{name} is still patched"


@pytest.fixture(params=FLOW_KINDS)
def flow_policy(request: pytest.FixtureRequest) -> Iterator[Any]:
    """Each flow policy in turn, reset, checked unpatched afterwards."""
    policy = tiny_policy(request.param)
    policy.reset()
    yield policy
    assert_unpatched(policy)


@pytest.fixture
def pi0() -> Iterator[Any]:
    policy = tiny_policy("pi0")
    policy.reset()
    yield policy
    policy.reset()
    assert_unpatched(policy)


@pytest.fixture
def pi05() -> Iterator[Any]:
    policy = tiny_policy("pi05")
    policy.reset()
    yield policy
    policy.reset()
    assert_unpatched(policy)


# ----------------------------------------------------------------------------------------- correctness
@pytest.mark.parametrize("mode", ["batched", "cached"])
def test_guided_chunk_matches_hand_written_guided_loop(flow_policy: Any, mode: str) -> None:
    first, second = make_batch(flow_policy, 2, seed=1), make_batch(flow_policy, 2, seed=2)
    with apply_self_guidance(flow_policy, w=W, mode=mode) as handle:
        seeded_chunk(flow_policy, first, seed=10)
        guided = seeded_chunk(flow_policy, second, seed=11)
        assert [entry.path for entry in handle.trace] == ["unguided", mode]
    expected = reference_chunk(
        flow_policy, second, past_velocity(flow_policy, first), W, prior_noise(flow_policy, 2, seed=11)
    )
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("schedule", ["early", "decay"])
def test_a_weight_schedule_guides_each_euler_step_with_its_own_weight(flow_policy: Any, schedule: str) -> None:
    from sgac_vla.guidance import schedule_factor

    first, second = make_batch(flow_policy, 2, seed=1), make_batch(flow_policy, 2, seed=2)
    with apply_self_guidance(flow_policy, w=W, schedule=schedule):
        seeded_chunk(flow_policy, first, seed=10)
        guided = seeded_chunk(flow_policy, second, seed=11)
    steps = num_steps(flow_policy)

    def weight(t: Tensor) -> float:  # progress k / N from flow time t = 1 − k / N
        return W * schedule_factor(schedule, round(1.0 - float(t.reshape(-1)[0]), 6))

    assert {weight(torch.tensor(1.0 - k / steps)) for k in range(steps)} != {W}, "the weight changes over the steps"
    expected = reference_chunk(
        flow_policy, second, past_velocity(flow_policy, first), weight, prior_noise(flow_policy, 2, seed=11)
    )
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)
    with apply_self_guidance(flow_policy, w=W, schedule="constant"):
        seeded_chunk(flow_policy, first, seed=10)
        constant = seeded_chunk(flow_policy, second, seed=11)
    with apply_self_guidance(flow_policy, w=W):
        seeded_chunk(flow_policy, first, seed=10)
        plain = seeded_chunk(flow_policy, second, seed=11)
    assert torch.equal(constant, plain)


def test_w0_is_bit_identical_to_the_unwrapped_policy(flow_policy: Any) -> None:
    batches = [make_batch(flow_policy, 2, seed=s) for s in range(3)]
    plain = [seeded_chunk(flow_policy, b, seed=20 + i) for i, b in enumerate(batches)]
    with apply_self_guidance(flow_policy, w=0.0):
        guided = [seeded_chunk(flow_policy, b, seed=20 + i) for i, b in enumerate(batches)]
    for a, b in zip(plain, guided, strict=True):
        assert torch.equal(a, b)


def test_remove_restores_bit_identical_outputs(flow_policy: Any) -> None:
    batch, other = make_batch(flow_policy, 2, seed=3), make_batch(flow_policy, 2, seed=4)
    before = seeded_chunk(flow_policy, batch, seed=5)
    handle = apply_self_guidance(flow_policy, w=W)
    seeded_chunk(flow_policy, other, seed=6)
    assert not torch.equal(seeded_chunk(flow_policy, batch, seed=5), before)  # guided by `other`
    handle.remove()
    handle.remove()  # idempotent
    assert_unpatched(flow_policy)
    assert torch.equal(seeded_chunk(flow_policy, batch, seed=5), before)


def test_reset_isolates_episodes(flow_policy: Any) -> None:
    episode = [make_batch(flow_policy, 2, seed=s) for s in (7, 8, 9)]
    with apply_self_guidance(flow_policy, w=W) as handle:
        first = [seeded_chunk(flow_policy, b, seed=30 + i) for i, b in enumerate(episode)]
        for restart in (flow_policy.reset, handle.reset):
            restart()
            again = [seeded_chunk(flow_policy, b, seed=30 + i) for i, b in enumerate(episode)]
            for a, b in zip(first, again, strict=True):
                assert torch.equal(a, b)
        handle.reset()
        opening = seeded_chunk(flow_policy, episode[2], seed=40)
    assert torch.equal(opening, seeded_chunk(flow_policy, episode[2], seed=40))  # no past: exactly unguided


def test_guided_call_draws_the_same_random_numbers(flow_policy: Any) -> None:
    first, second = make_batch(flow_policy, 2, seed=1), make_batch(flow_policy, 2, seed=2)
    seeded_chunk(flow_policy, second, seed=50)
    after_plain = torch.randn(4)
    with apply_self_guidance(flow_policy, w=W):
        seeded_chunk(flow_policy, first, seed=49)
        seeded_chunk(flow_policy, second, seed=50)
        after_guided = torch.randn(4)
    assert torch.equal(after_plain, after_guided)


@pytest.mark.parametrize("kind", FLOW_KINDS)
def test_one_euler_step_is_the_weighted_difference_of_two_unguided_chunks(kind: str) -> None:
    steps = {"num_steps": 1} if kind == "smolvla" else {"num_inference_steps": 1}
    policy = tiny_policy(kind, **steps)
    policy.reset()
    past, current = make_batch(policy, 2, seed=1), make_batch(policy, 2, seed=2)
    unguided_current = seeded_chunk(policy, current, seed=60)
    unguided_past = seeded_chunk(policy, past, seed=60)  # the same noise
    with apply_self_guidance(policy, w=W):
        seeded_chunk(policy, past, seed=0)
        guided = seeded_chunk(policy, current, seed=60)
    torch.testing.assert_close(guided, (1 + W) * unguided_current - W * unguided_past, rtol=0, atol=1e-5)


def test_explicit_noise_is_shared_by_both_halves(flow_policy: Any) -> None:
    first, second = make_batch(flow_policy, 2, seed=1), make_batch(flow_policy, 2, seed=2)
    noise = prior_noise(flow_policy, 2, seed=12)
    with apply_self_guidance(flow_policy, w=W):
        flow_policy.predict_action_chunk(dict(first), noise=noise)
        guided = flow_policy.predict_action_chunk(dict(second), noise=noise)
    expected = reference_chunk(flow_policy, second, past_velocity(flow_policy, first), W, noise)
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------------------- history contract
def test_select_action_records_every_observation_and_uses_the_one_dt_calls_back(pi0: Any) -> None:
    policy = pi0  # n_action_steps 5: the model runs at calls 1 and 6
    policy.reset()
    observations = [make_batch(policy, 1, seed=100 + i) for i in range(6)]
    with apply_self_guidance(policy, w=W, delta_t=2) as handle:
        for i, obs in enumerate(observations):
            torch.manual_seed(200 + i)
            policy.select_action(dict(obs))
        assert handle.recorder.calls == 6
        assert [(e.call, e.path) for e in handle.trace] == [(1, "unguided"), (6, "batched")]
        queued = torch.stack(
            list(policy._action_queue), dim=1
        )  # (1, 4, D): the chunk of call 6 minus its head
    expected = reference_chunk(
        policy, observations[5], past_velocity(policy, observations[3]), W, prior_noise(policy, 1, seed=205)
    )
    torch.testing.assert_close(queued, expected[:, 1:5], rtol=0, atol=1e-5)
    policy.reset()


def test_cached_mode_reuses_the_previous_prefix_and_falls_back_when_it_cannot(pi0: Any) -> None:
    policy = pi0
    policy.reset()
    steps = [make_batch(policy, 2, seed=300 + i) for i in range(3)]
    with apply_self_guidance(policy, w=W, mode="batched"):
        batched = [seeded_chunk(policy, b, seed=400 + i) for i, b in enumerate(steps)]
    with apply_self_guidance(policy, w=W, mode="cached") as handle:
        cached = [seeded_chunk(policy, b, seed=400 + i) for i, b in enumerate(steps)]
        assert [e.path for e in handle.trace] == ["unguided", "cached", "cached"]
        handle.reset()
        seeded_chunk(policy, steps[0], seed=1)
        policy.select_action(dict(steps[1]))  # the model runs: prefix of this call kept
        policy.select_action(dict(steps[2]))  # queue not empty: recorded, no model call
        seeded_chunk(policy, steps[0], seed=2)  # no model call happened at t-1: falls back
        assert [e.path for e in handle.trace] == ["unguided", "cached", "batched"]
    for a, b in zip(batched, cached, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    policy.reset()


# ----------------------------------------------------------------------------------------- other negatives
def test_noised_negative_matches_the_reference(pi0: Any) -> None:
    policy, batch = pi0, make_batch(pi0, 2, seed=5)
    policy.reset()
    with apply_self_guidance(policy, w=W, negative="noised", scale=0.3, seed=7) as handle:
        guided = seeded_chunk(policy, batch, seed=70)
        assert handle.trace[-1].path == "noised"
    noised = NoisedObservation(scale=0.3, seed=7).perturb(batch)
    assert isinstance(noised, Mapping)
    expected = reference_chunk(
        policy, batch, past_velocity(policy, noised), W, prior_noise(policy, 2, seed=70)
    )
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)


def test_timestep_negative_matches_the_reference(pi05: Any) -> None:
    policy, batch = pi05, make_batch(pi05, 2, seed=5)
    policy.reset()
    with apply_self_guidance(policy, w=W, negative="timestep", scale=0.5) as handle:
        guided = seeded_chunk(policy, batch, seed=71)
        assert handle.trace[-1].path == "timestep"
    context = denoise_context(policy, batch)

    def shifted(x: Tensor, t: Tensor) -> Tensor:
        return policy.model.denoise_step(**context, x_t=x, timestep=torch.clamp(t + 0.5 * t, max=1.0))

    expected = reference_chunk(policy, batch, shifted, W, prior_noise(policy, 2, seed=71))
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)


def test_weak_negative_matches_the_reference(pi0: Any) -> None:
    policy, batch = pi0, make_batch(pi0, 2, seed=5)
    weak = tiny_policy("pi0", seed=1)
    policy.reset()
    with apply_self_guidance(policy, w=W, negative="weak", weak_model=weak) as handle:
        guided = seeded_chunk(policy, batch, seed=72)
        assert handle.trace[-1].path == "weak"
    expected = reference_chunk(policy, batch, past_velocity(weak, batch), W, prior_noise(policy, 2, seed=72))
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)
    assert_unpatched(weak)


# ----------------------------------------------------------------------------------------- RTC
@pytest.mark.parametrize("mode", ["batched", "cached"])
def test_self_guidance_runs_inside_lerobots_rtc_path(mode: str) -> None:
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    policy = make_tiny_pi0(rtc_config=RTCConfig(enabled=True, execution_horizon=4))
    policy.reset()
    past, current = make_batch(policy, 2, seed=1), make_batch(policy, 2, seed=2)
    leftover = torch.randn(2, 6, policy.config.max_action_dim, generator=torch.Generator().manual_seed(3))
    rtc = {"inference_delay": 2, "prev_chunk_left_over": leftover, "execution_horizon": 4}
    plain = seeded_chunk(policy, current, seed=80, **rtc)
    calls: list[int] = []
    processor = policy.model.rtc_processor
    original = processor.denoise_step

    def spy(**kwargs: Any) -> Tensor:
        calls.append(kwargs["x_t"].shape[0])
        return original(**kwargs)

    processor.denoise_step = spy
    try:
        with apply_self_guidance(policy, w=0.0, mode=mode) as handle:
            seeded_chunk(policy, past, seed=79, **rtc)
            assert torch.equal(seeded_chunk(policy, current, seed=80, **rtc), plain)
            handle.w = W
            seeded_chunk(policy, past, seed=78, **rtc)
            guided = seeded_chunk(policy, current, seed=81, **rtc)
            assert handle.trace[-1].path == mode
    finally:
        del processor.denoise_step
    assert calls and calls[-1] == (4 if mode == "batched" else 2)  # RTC guides the rows the sampler runs
    rtc_kwargs = {"inference_delay": 2, "prev_chunk_left_over": leftover, "execution_horizon": 4}
    expected = reference_chunk(
        policy, current, past_velocity(policy, past), W, prior_noise(policy, 2, seed=81), **rtc_kwargs
    )
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("w", [-0.5, math.nan, math.inf])
def test_bad_weight_is_rejected_and_nothing_is_patched(pi0: Any, w: float) -> None:
    with pytest.raises(ValueError, match="guidance weight"):
        apply_self_guidance(pi0, w=w)
    assert_unpatched(pi0)


def test_layers_without_activation_method_is_rejected(pi0: Any) -> None:
    with pytest.raises(ValueError, match="method='activation'"):
        apply_self_guidance(pi0, w=1.0, layers=[-1])
    assert_unpatched(pi0)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"mode": "fast"}, "mode must be"),
        ({"mode": "cached", "negative": "noised"}, "needs negative='past'"),
        ({"negative": "bogus"}, "unknown negative branch"),
        ({"delta_t": 0}, "delta_t"),
        ({"negative": "noised", "delta_t": 2}, "only applies to negative='past'"),
        ({"negative": "weak"}, "weak_model"),
    ],
)
def test_bad_options_are_rejected(pi0: Any, options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        apply_self_guidance(pi0, w=1.0, **options)
    assert_unpatched(pi0)


def test_weak_model_of_another_type_is_rejected(pi0: Any, pi05: Any) -> None:
    with pytest.raises(ValueError, match="same type"):
        apply_self_guidance(pi0, w=1.0, negative="weak", weak_model=pi05)
    assert_unpatched(pi0)


def test_unsupported_policy_type_is_rejected() -> None:
    from sgac_vla.diffusion.velocity import apply_velocity_guidance

    with pytest.raises(TypeError, match="PI0Policy"):
        apply_velocity_guidance(torch.nn.Linear(2, 2), w=1.0)


def test_batch_that_differs_from_the_recorded_past_is_rejected(pi0: Any) -> None:
    policy = pi0
    policy.reset()
    batch = make_batch(policy, 2, seed=1)
    with apply_self_guidance(policy, w=W) as handle:
        policy.predict_action_chunk(dict(batch))
        missing = {k: v for k, v in batch.items() if k != "observation.state"}
        with pytest.raises(ValueError, match=r"missing \['observation.state'\]"):
            policy.predict_action_chunk(missing)
        wider = {**batch, "observation.images.front": torch.rand(2, 3, 16, 16)}
        with pytest.raises(ValueError, match="observation.images.front"):
            policy.predict_action_chunk(wider)
        fewer_rows = make_batch(policy, 1, seed=2)
        with pytest.raises(ValueError, match="shape"):
            policy.predict_action_chunk(fewer_rows)
        assert handle.recorder.calls == 1  # rejected batches are not recorded
        assert len(policy.predict_action_chunk(dict(batch))) == 2


def test_an_error_inside_a_guided_call_leaves_no_call_patches(pi0: Any) -> None:
    policy = pi0
    policy.reset()
    batch = make_batch(policy, 2, seed=1)

    def broken(*args: Any, **kwargs: Any) -> Tensor:
        raise RuntimeError("expert failed")

    with apply_self_guidance(policy, w=W):
        policy.predict_action_chunk(dict(batch))
        projection = policy.model.action_out_proj
        projection.forward = broken
        try:
            with pytest.raises(RuntimeError, match="expert failed"):
                policy.predict_action_chunk(dict(batch))
        finally:
            del projection.forward
        for name in MODEL_PATCHED_NAMES:
            assert name not in policy.model.__dict__
        assert policy.predict_action_chunk(dict(batch)).shape == (2, 10, 6)


def test_guiding_an_already_guided_policy_is_rejected(pi0: Any) -> None:
    with apply_self_guidance(pi0, w=W) as handle:
        with pytest.raises(ValueError, match="already guided"):
            apply_self_guidance(pi0, w=W, mode="cached")
        assert pi0.predict_action_chunk(make_batch(pi0, 2, seed=1)).shape == (2, 10, 6)
        assert handle.recorder.calls == 1
    with apply_self_guidance(pi0, w=W):  # after remove() the policy can be guided again
        pass


# ------------------------------------------------------------------------------------ registered negatives
def test_a_registered_observation_negative_runs_through_velocity_guidance(pi0: Any) -> None:
    from sgac_vla import ObservationNegative, register_negative
    from sgac_vla.guidance import NEGATIVES

    class ZeroedState(ObservationNegative):
        name = "zeroed_state"

        def condition(self, current: Mapping[str, Any], past: Mapping[str, Any] | None) -> Mapping[str, Any]:
            return {k: v.zero_() if k == "observation.state" else v for k, v in snapshot(current).items()}

    register_negative("zeroed_state", ZeroedState)
    try:
        policy, batch = pi0, make_batch(pi0, 2, seed=5)
        with apply_self_guidance(policy, w=W, negative="zeroed_state") as handle:
            guided = seeded_chunk(policy, batch, seed=70)
            assert handle.trace[-1].path == "zeroed_state" and handle.trace[-1].guided
        zeroed = ZeroedState().condition(batch, None)
        expected = reference_chunk(
            policy, batch, past_velocity(policy, zeroed), W, prior_noise(policy, 2, seed=70)
        )
        torch.testing.assert_close(guided, expected, rtol=0, atol=1e-5)
    finally:
        NEGATIVES.pop("zeroed_state")


@pytest.mark.parametrize("mode", ["batched", "cached"])
def test_reset_of_one_row_makes_only_its_next_call_unguided(flow_policy: Any, mode: str) -> None:
    """reset(rows=[1]) in a batch of 3: row 1's next guided chunk is its row of the unguided call (bit for
    bit), rows 0 and 2 keep their past (equal to a run without the reset), and the random draws are unchanged."""
    first, current = make_batch(flow_policy, 3, seed=1), make_batch(flow_policy, 3, seed=2)
    restart = make_batch(flow_policy, 3, seed=3)
    restarted = {
        k: torch.cat([v[:1], restart[k][1:2], v[2:]]) if isinstance(v, Tensor) else [v[0], restart[k][1], v[2]]
        for k, v in current.items()
    }
    plain = seeded_chunk(flow_policy, restarted, seed=11)
    after_plain = torch.randn(3)
    with apply_self_guidance(flow_policy, w=W, mode=mode) as handle:
        seeded_chunk(flow_policy, first, seed=10)
        kept = seeded_chunk(flow_policy, current, seed=11)
        handle.reset()
        seeded_chunk(flow_policy, first, seed=10)
        handle.reset(rows=[1])
        guided = seeded_chunk(flow_policy, restarted, seed=11)
        after_guided = torch.randn(3)
        assert handle.trace[-1].path == mode and "rows [1]" in str(handle.trace[-1].reason)
    assert torch.equal(guided[1], plain[1])
    assert torch.equal(guided[[0, 2]], kept[[0, 2]])
    assert not torch.allclose(guided[[0, 2]], plain[[0, 2]])  # rows 0 and 2 are guided
    assert torch.equal(after_guided, after_plain)
