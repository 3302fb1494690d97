"""sgac_vla.realtime: executors under a per-call latency (stale actions dropped, the plan advancing with time)."""

import math

import pytest
import torch

from sgac_vla import AdaptiveChunking, BidirectionalDecoding, ClosedLoop, OpenLoop, TemporalEnsemble
from sgac_vla.execution import Latency, delay_steps
from sgac_vla.executors import RealtimeExecutor

H, D = 8, 3


class RandomChunks:
    """Seeded random chunks (B, H, D) or (B, N, H, D), close to a per-row base when ``smooth`` is small."""

    def __init__(self, b: int, seed: int, n: int | None = None, smooth: float = 1.0) -> None:
        self.gen = torch.Generator().manual_seed(seed)
        self.shape = (b, H, D) if n is None else (b, n, H, D)
        self.base = torch.randn(self.shape, generator=self.gen)
        if smooth < 1.0:  # one action per row along the chunk, so plans made at different steps agree
            self.base = self.base[..., :1, :].expand(self.shape).clone()
        self.smooth = smooth

    def __call__(self, obs: object) -> torch.Tensor:
        return self.base + self.smooth * torch.randn(self.shape, generator=self.gen)


class Clock:
    """Chunks whose every action encodes the control step it is planned for: C[b, j] = (t + j) · 1 for a call at
    step t (``obs`` is the step index). ``sign`` flips alternate calls (AC then never keeps a plan)."""

    def __init__(self, b: int = 1, n: int | None = None, flip: bool = False) -> None:
        self.b, self.n, self.flip, self.calls = b, n, flip, []

    def __call__(self, obs: int) -> torch.Tensor:
        self.calls.append(obs)
        times = torch.arange(H, dtype=torch.float32) + obs
        chunk = times.view(1, H, 1).expand(self.b, H, D).clone()
        if self.flip and len(self.calls) % 2 == 0:
            chunk = -chunk
        if self.n is None:
            return chunk
        return chunk.unsqueeze(1).expand(self.b, self.n, H, D).clone()


def _executors(b: int, seed: int) -> dict[str, tuple]:
    """Two identically seeded copies of every executor (one runs alone, one under the real-time wrapper)."""

    def make(name: str):
        if name == "ol":
            return OpenLoop(RandomChunks(b, seed), h=3)
        if name == "cl":
            return ClosedLoop(RandomChunks(b, seed))
        if name == "ema":
            return TemporalEnsemble(RandomChunks(b, seed), lam=0.5)
        if name == "ac":
            return AdaptiveChunking.paper(RandomChunks(b, seed, smooth=0.1), tau=0.99)
        if name == "bid":
            return BidirectionalDecoding(RandomChunks(b, seed, n=5), h=3, num_samples=5, num_modes=2)
        weak = RandomChunks(b, seed + 1, n=4)
        return BidirectionalDecoding(RandomChunks(b, seed, n=5), h=3, num_samples=5, num_modes=2, weak=weak)

    return {name: (make(name), make(name)) for name in ("ol", "cl", "ema", "ac", "bid", "bid_weak")}


def _same_trace(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.step == y.step
        assert torch.equal(x.queried, y.queried) and torch.equal(x.replanned, y.replanned)
        assert torch.equal(torch.isnan(x.similarity), torch.isnan(y.similarity))
        assert torch.equal(torch.nan_to_num(x.similarity), torch.nan_to_num(y.similarity))


@pytest.mark.parametrize("batch", [1, 3])
def test_zero_latency_is_bit_identical_to_each_synchronous_executor(batch: int) -> None:
    for name, (plain, wrapped) in _executors(batch, seed=11).items():
        rt = RealtimeExecutor(wrapped, Latency(0.0))
        for step in range(23):
            if step == 9:  # a new episode in some rows
                plain.reset(rows=[0])
                rt.reset(rows=[0])
            assert torch.equal(plain.step(step), rt.step(step)), (name, step)
        _same_trace(plain.trace, rt.trace)
        assert rt.num_queries == plain.num_queries, name
        assert all(call.delay_steps == 0 for call in rt.calls)
        if name == "ac":
            replans = sum(int(t.replanned.sum()) for t in rt.trace)
            assert 0 < replans < 23 * batch  # both branches of AC's rule ran


def test_delay_steps_is_the_ceiling_of_latency_over_the_control_period() -> None:
    assert [delay_steps(ms) for ms in (0, 1, 50, 50.0001, 100, 100.0, 149.9, 300)] == [0, 1, 1, 2, 2, 2, 3, 6]
    assert delay_steps(0.1 * 1000) == 2 and Latency(300).describe()["delay_steps"] == 6
    for bad in (-1, math.nan, math.inf):
        with pytest.raises(ValueError, match="latency"):
            Latency(bad)
    with pytest.raises(ValueError, match="'fixed' or 'measured'"):
        Latency(10, model="gpu")  # type: ignore[arg-type]


def _run(executor, latency_ms: float, steps: int, **kw) -> tuple[list[float], RealtimeExecutor]:
    rt = RealtimeExecutor(executor, Latency(latency_ms), **kw)
    return [float(rt.step(t)[0, 0]) for t in range(steps)], rt


def test_closed_loop_under_latency_drops_stale_actions_and_holds_the_last_one() -> None:
    policy = Clock()
    actions, rt = _run(ClosedLoop(policy), 100, 9)
    # k = 2: a call at t arrives at t+2 and its action for t+2 runs; CL executes one action, then holds it
    assert policy.calls == [0, 2, 4, 6, 8]
    assert actions == [0.0, 0.0, 2.0, 2.0, 4.0, 4.0, 6.0, 6.0, 8.0]
    assert [c.delay_steps for c in rt.calls] == [2] * 5 and [c.latency_ms for c in rt.calls] == [100.0] * 5
    assert [bool(t.queried[0]) for t in rt.trace] == [False, False, True, False, True, False, True, False, True]
    assert rt.idle_steps == [5]


def test_open_loop_under_latency_executes_h_fresh_actions_then_waits_for_the_next_chunk() -> None:
    policy = Clock()
    actions, rt = _run(OpenLoop(policy, h=4), 100, 14)
    # call at 0 → arrives at 2: actions planned for 2..5; the queue is empty at 6: call at 6, hold 6-7, arrive at 8
    assert policy.calls == [0, 6, 12]
    assert actions == [0, 0, 2, 3, 4, 5, 5, 5, 8, 9, 10, 11, 11, 11]
    assert rt.num_queries == 3 and rt.idle_steps == [6]


def test_open_loop_executes_fewer_than_h_actions_when_the_delay_eats_the_chunk() -> None:
    actions, _ = _run(OpenLoop(Clock(), h=8), 300, 16)  # k = 6, H = 8: only 2 fresh actions per chunk
    assert actions[:10] == [0, 0, 0, 0, 0, 0, 6, 7, 7, 7]


def test_the_default_idle_repeats_the_last_action_and_a_custom_idle_gets_it() -> None:
    seen = []

    def still(last):
        seen.append(None if last is None else float(last[0]))
        return torch.full((D,), -1.0)

    actions, rt = _run(ClosedLoop(Clock()), 100, 5, idle=still)
    assert actions == [-1.0, -1.0, 2.0, -1.0, 4.0]
    assert seen == [None, -1.0, 2.0]


def test_ema_under_latency_blends_the_aged_plan_with_the_aligned_chunk() -> None:
    gen = torch.Generator().manual_seed(0)
    chunks = [torch.randn(1, H, D, generator=gen) for _ in range(6)]
    it = iter(chunks)
    rt = RealtimeExecutor(TemporalEnsemble(lambda obs: next(it), lam=0.25), Latency(100))
    actions = [rt.step(t)[0] for t in range(5)]
    c0, c1 = chunks[0][0], chunks[1][0]
    assert torch.equal(actions[2], c0[2]) and torch.equal(actions[3], c0[3])  # first chunk, stale 0-1 dropped
    # at step 4 the plan holds c0[4:] (planned for 4..7) and the call from step 2 brings c1[2:] (planned 4..9)
    assert torch.allclose(actions[4], 0.25 * c0[4] + 0.75 * c1[2])
    assert torch.allclose(rt.plan()[0], 0.25 * c0[5] + 0.75 * c1[3])
    assert torch.equal(rt.plan()[-1], c1[-1]) and rt.plan().shape[0] == H - 3


def test_ac_under_latency_keeps_an_agreeing_plan_and_extends_it_in_time() -> None:
    policy = Clock()
    actions, rt = _run(AdaptiveChunking.paper(policy, tau=0.99), 100, 11)
    # every chunk points the same way (cos = 1): the plan is kept, so each executed action is the one planned for
    # its step, from the first chunk and then from the later chunks' parts beyond the plan
    assert actions[2:] == [float(t) for t in range(2, 11)]
    replanned = [bool(t.replanned[0]) for t in rt.trace]
    assert replanned == [False, False, True] + [False] * 8
    sims = [float(t.similarity[0]) for t in rt.trace if bool(t.queried[0])]
    assert math.isnan(sims[0]) and all(s == pytest.approx(1.0) for s in sims[1:])
    assert rt.plan().shape[0] == H - 2 - 1  # after the arrival at step 10: as far as the newest chunk reaches


def test_ac_under_latency_replaces_a_disagreeing_plan_with_the_aligned_chunk() -> None:
    actions, rt = _run(AdaptiveChunking.paper(Clock(flip=True), tau=0.99), 100, 8)
    # calls at 0, 2, 4, 6; even calls point the other way (cos = -1): every arrival replaces the plan
    assert actions == [0, 0, 2, 3, -4, -5, 6, 7]
    assert [bool(t.replanned[0]) for t in rt.trace] == [False, False, True, False, True, False, True, False]


def test_bid_under_latency_scores_candidates_against_the_prior_aligned_in_time() -> None:
    ex = BidirectionalDecoding(Clock(n=3), h=2, num_samples=3, num_modes=1)
    seen = []
    select = ex.rule.select

    def spy(candidates, prior, weak=None):
        seen.append((candidates.clone(), None if prior is None else prior.clone()))
        return select(candidates, prior, weak)

    object.__setattr__(ex.rule, "select", spy)  # the rule is frozen; the spy wraps its own select
    actions, rt = _run(ex, 100, 10)
    # call at 0 → arrives 2 (actions 2, 3); call at 4 → arrives 6 (actions 6, 7); holds at 4, 5, 8, 9
    assert actions == [0, 0, 2, 3, 3, 3, 6, 7, 7, 7]
    assert seen[0][1] is None
    candidates, prior = seen[1]
    assert candidates[0, 0, 0, 0] == 6.0  # aligned candidates start at the arrival step
    assert prior[0, 0, 0] == 6.0  # and so does the prior: the earlier selection advanced by the elapsed steps
    assert prior.shape[1] == H - 2 - 4


def test_rows_keep_their_own_schedules_and_a_reset_drops_a_row_in_flight_call() -> None:
    policy = Clock(b=2)
    rt = RealtimeExecutor(OpenLoop(policy, h=3), Latency(100))
    first = [rt.step(t) for t in range(4)]
    rt.reset(rows=[1])  # row 1 starts a new episode at step 4 (with no last action: the default idle is zeros)
    rest = [rt.step(t) for t in range(4, 10)]
    row0 = [float(a[0, 0]) for a in first + rest]
    row1 = [float(a[1, 0]) for a in first + rest]
    assert row0 == [0, 0, 2, 3, 4, 4, 4, 7, 8, 9]
    assert row1[:4] == [0, 0, 2, 3] and row1[4:] == [0, 0, 6, 7, 8, 8]
    assert [(c.step, c.rows) for c in rt.calls] == [(0, (0, 1)), (4, (1,)), (5, (0,)), (9, (1,))]


def test_a_latency_that_makes_the_whole_chunk_stale_is_refused() -> None:
    rt = RealtimeExecutor(ClosedLoop(Clock()), Latency(400))  # k = 8 = H
    with pytest.raises(ValueError, match="k=8 control steps.*all H=8 actions"):
        rt.step(0)


def test_measured_latency_uses_each_calls_wall_time() -> None:
    import time

    def slow(obs):
        time.sleep(0.06)
        return Clock()(obs)

    rt = RealtimeExecutor(ClosedLoop(slow), Latency(model="measured"))
    rt.step(0)
    call = rt.calls[0]
    assert call.latency_ms == call.measured_ms >= 60.0 and call.delay_steps >= 2


class RecordingClock(Clock):
    """:class:`Clock` that also takes RTC's keyword arguments and logs them."""

    def __init__(self, b: int = 1) -> None:
        super().__init__(b)
        self.requests: list[tuple[int, torch.Tensor | None]] = []

    def __call__(self, obs: int, inference_delay: int = 0, prev_chunk_left_over=None) -> torch.Tensor:
        self.requests.append((inference_delay, prev_chunk_left_over))
        return super().__call__(obs)


def test_rtc_keeps_running_the_chunk_while_the_next_call_inpaints_onto_it() -> None:
    policy = RecordingClock()
    actions, rt = _run(OpenLoop(policy, h=3), 100, 12, rtc=True)
    # call at 0 → arrives at 2; after 3 actions (2, 3, 4) the next call starts at 5 while 5, 6 still run; no idling
    assert policy.calls == [0, 5, 10]
    assert actions == [0, 0, *range(2, 12)]
    assert rt.idle_steps == [2] and rt.describe()["executor"] == "rtc"
    delays = [d for d, _ in policy.requests]
    assert delays == [2, 2, 2]
    assert policy.requests[0][1] is None
    left = policy.requests[1][1]
    assert left is not None and left.shape == (1, H - 2 - 3, D) and left[0, :, 0].tolist() == [5.0, 6.0, 7.0]


def test_rtc_needs_an_open_loop_executor_and_one_row() -> None:
    with pytest.raises(TypeError, match="OpenLoop"):
        RealtimeExecutor(ClosedLoop(RecordingClock()), Latency(100), rtc=True)
    rt = RealtimeExecutor(OpenLoop(RecordingClock(b=2), h=2), Latency(100), rtc=True)
    with pytest.raises(ValueError, match="one row per executor, got a batch of 2"):
        rt.step(0)


@pytest.mark.slow
def test_rtc_with_lerobot_pi0_inpaints_the_delayed_prefix_onto_the_running_plan() -> None:
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    from sgac_vla.testing.lerobot_policies import make_batch, make_tiny_pi0

    pi0 = make_tiny_pi0(rtc_config=RTCConfig(execution_horizon=6))
    pi0.init_rtc_processor()
    batch = make_batch(pi0, 1)
    returned = []

    def chunks(obs, inference_delay=0, prev_chunk_left_over=None):
        kwargs = {} if prev_chunk_left_over is None else {
            "inference_delay": inference_delay, "prev_chunk_left_over": prev_chunk_left_over,
        }
        chunk = pi0.predict_action_chunk(batch, **kwargs)
        returned.append((chunk, prev_chunk_left_over))
        return chunk

    torch.manual_seed(0)
    rt = RealtimeExecutor(OpenLoop(chunks, h=4), Latency(100), rtc=True)  # chunk 10, k = 2
    for t in range(20):
        rt.step(t)
    assert len(rt.calls) >= 3
    for chunk, left in returned[1:]:
        # the first k = 2 actions of a new chunk are frozen onto what the robot executes meanwhile
        assert (chunk[0, :2] - left[0, :2]).abs().max() < 0.1
    torch.manual_seed(0)
    free = pi0.predict_action_chunk(batch)
    assert (free[0, :2] - returned[1][1][0, :2]).abs().max() > 0.3  # without RTC the chunk ignores the plan


class NotYet(Exception):
    pass


def test_a_step_repeated_after_the_policy_raised_resumes_it() -> None:
    """A batched runner's probe: the chunk policy raises until the batched call has computed the chunk."""
    plain_policy, probed_policy = Clock(), Clock()
    ready = {"chunk": False}

    def probed(obs):
        if not ready["chunk"]:
            ready["chunk"] = True
            raise NotYet
        ready["chunk"] = False
        return probed_policy(obs)

    plain = RealtimeExecutor(AdaptiveChunking.paper(plain_policy, tau=0.99), Latency(100))
    probed_rt = RealtimeExecutor(AdaptiveChunking.paper(probed, tau=0.99), Latency(100), measure=lambda: 12.5)
    for t in range(9):
        expected = plain.step(t)
        try:
            got = probed_rt.step(t)
        except NotYet:
            got = probed_rt.step(t)
        assert torch.equal(expected, got)
    _same_trace(plain.trace, probed_rt.trace)
    assert [c.step for c in probed_rt.calls] == [c.step for c in plain.calls] == [0, 2, 4, 6, 8]
    assert all(c.measured_ms == 12.5 for c in probed_rt.calls)


def test_prefetching_open_loop_asks_when_k_actions_are_left_and_never_idles_after_its_first_chunk() -> None:
    policy = Clock()
    actions, rt = _run(OpenLoop(policy, h=4), 100, 14, prefetch=True)
    # k = 2: call at 0 → arrives at 2 (actions for 2..5); 2 actions are left at 4: call at 4 (sees obs 4), arrives
    # at 6 with actions for 6..9, and so on; only the first chunk's k steps idle
    assert policy.calls == [0, 4, 8, 12]
    assert actions == [0, 0, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
    assert rt.idle_steps == [2] and rt.describe()["realtime"]["prefetch"] is True
    # every executed action is the one planned for its step (the clock), from a call k steps before its chunk
    plain, _ = _run(OpenLoop(Clock(), h=4), 100, 14)
    assert plain != actions


def test_prefetching_bid_selects_on_time_and_prefetch_is_refused_where_it_means_nothing() -> None:
    policy = Clock(n=3)
    actions, rt = _run(BidirectionalDecoding(policy, h=4, num_samples=3, num_modes=1), 150, 20, prefetch=True)
    # k = 3: each chunk's actions k … k+3 run; the next call starts when 3 are left, so it arrives as they run out
    assert policy.calls == [0, 4, 8, 12, 16]
    assert actions == [0, 0, 0, *range(3, 20)] and rt.idle_steps == [3]
    k_big, _ = _run(BidirectionalDecoding(Clock(n=3), h=4, num_samples=3, num_modes=1), 300, 14, prefetch=True)
    assert k_big[6:8] == [6, 7] and k_big[8:12] == [7, 7, 7, 7]  # k = 6, H = 8: 2 fresh actions, then a wait
    for executor in (ClosedLoop(Clock()), TemporalEnsemble(Clock(), lam=0.5), AdaptiveChunking.paper(Clock())):
        with pytest.raises(TypeError, match="prefetch=True asks early"):
            RealtimeExecutor(executor, Latency(100), prefetch=True)
    with pytest.raises(TypeError, match="prefetch=True asks early"):
        RealtimeExecutor(OpenLoop(Clock(), h=4), Latency(100), prefetch=True, rtc=True)
