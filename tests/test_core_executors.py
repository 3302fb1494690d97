"""Property tests of the chunk executors (hypothesis) and their input checks."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sgac_vla import (
    AdaptiveChunking,
    BidirectionalDecoding,
    ClosedLoop,
    OpenLoop,
    TemporalEnsemble,
    make_executor,
)

SETTINGS = settings(max_examples=40, deadline=None)


class RandomChunks:
    """Chunk policy returning seeded random chunks (B, H, D) or (B, N, H, D); logs what it returned."""

    def __init__(self, b: int, h: int, d: int, seed: int, n: int | None = None, smooth: float = 0.0):
        self.gen = torch.Generator().manual_seed(seed)
        self.shape = (b, h, d) if n is None else (b, n, h, d)
        self.smooth = smooth
        self.base = torch.randn(self.shape, generator=self.gen)
        self.chunks: list[torch.Tensor] = []

    def __call__(self, obs):
        noise = torch.randn(self.shape, generator=self.gen)
        chunk = self.base + noise if self.smooth == 0 else self.base + self.smooth * noise
        self.chunks.append(chunk)
        return chunk


dims = st.tuples(st.integers(1, 3), st.integers(2, 8), st.integers(1, 4), st.integers(0, 10_000))


@SETTINGS
@given(dims, st.integers(1, 12))
def test_ac_with_tau_above_one_is_closed_loop(d, steps):
    b, h, dd, seed = d
    p1, p2 = RandomChunks(b, h, dd, seed), RandomChunks(b, h, dd, seed)
    ac, cl = AdaptiveChunking.paper(p1, tau=math.inf), ClosedLoop(p2)
    for _ in range(steps):
        assert torch.equal(ac.step(None), cl.step(None))
    assert all(bool(t.replanned.all()) for t in ac.trace)


@SETTINGS
@given(dims, st.integers(1, 15), st.floats(-1.0, 1.0), st.sampled_from([0.0, 0.05, 0.3]))
def test_ac_queue_length_and_never_executes_rejected_plan(d, steps, tau, smooth):
    b, h, dd, seed = d
    pol = RandomChunks(b, h, dd, seed, smooth=smooth)
    ac = AdaptiveChunking.paper(pol, tau=tau)
    for _ in range(steps):
        before = None if ac.queue is None else ac.queue.clone()
        action = ac.step(None)
        new = pol.chunks[-1]
        tr = ac.trace[-1]
        assert ac.queue.shape == (b, h - 1, dd)  # H before the pop
        for r in range(b):
            if before is None or bool(tr.replanned[r]):
                assert torch.equal(action[r], new[r, 0])
                if before is not None:
                    assert tr.similarity[r] < tau
            else:
                assert tr.similarity[r] >= tau
                assert torch.equal(action[r], before[r, 0])
                assert torch.equal(ac.queue[r, -1], new[r, -1])


@SETTINGS
@given(dims, st.integers(1, 8), st.integers(1, 20))
def test_open_loop_queries_exactly_every_h(d, hh, steps):
    b, h, dd, seed = d
    hh = min(hh, h)
    pol = RandomChunks(b, h, dd, seed)
    ol = OpenLoop(pol, h=hh)
    for t in range(steps):
        a = ol.step(None)
        assert bool(ol.trace[-1].queried.all()) == (t % hh == 0)
        assert torch.equal(a, pol.chunks[-1][:, t % hh])
    assert ol.num_queries == math.ceil(steps / hh)


@SETTINGS
@given(dims, st.floats(0.0, 1.0), st.integers(1, 10))
def test_ema_matches_formula(d, lam, steps):
    b, h, dd, seed = d
    pol = RandomChunks(b, h, dd, seed)
    ema = TemporalEnsemble(pol, lam=lam)
    prev = None
    for _ in range(steps):
        a = ema.step(None)
        new = pol.chunks[-1]
        expect = new.clone()
        if prev is not None:
            expect[:, :-1] = lam * prev[:, 1:] + (1 - lam) * new[:, :-1]
        torch.testing.assert_close(a, expect[:, 0])
        prev = expect


def test_bid_picks_argmin_on_hand_built_candidates():
    # 1 row, N = 6 candidates, H = 4, D = 1; h = 2 so the prior is the last selection's actions 2..3.
    cands = torch.tensor([[0.0], [5.0], [0.2], [0.1], [9.0], [-7.0]]).view(1, 6, 1, 1).expand(1, 6, 4, 1).clone()
    bid = BidirectionalDecoding(lambda obs: cands, h=2, num_samples=6, num_modes=2, beta=0.99)
    prior = torch.full((1, 2, 1), 0.15)
    idx = bid.select(cands, prior)
    # Coherence keeps the 3 closest to 0.15 (0.1, 0.2, 0.0); forward contrast favours the most central.
    coh = (cands[0, :, :2, 0] - 0.15).abs().mean(dim=1)
    kept = torch.topk(coh, 3, largest=False).indices.tolist()
    pos = (cands[0, :, 0, 0].view(-1, 1) - cands[0, :, 0, 0].view(1, -1)).abs()
    pos.fill_diagonal_(math.inf)
    score = {k: coh[k] + torch.topk(pos[k], 3, largest=False).values.mean() for k in kept}
    assert idx.item() == min(score, key=score.get)
    # a weak policy sample next to a candidate pushes the choice away from it
    weak = torch.full((1, 2, 4, 1), float(cands[0, idx.item(), 0, 0]))
    assert bid.select(cands, prior, weak).item() != idx.item()


def test_bid_executes_like_open_loop_and_uses_prior():
    pol = RandomChunks(2, 6, 2, seed=1, n=5)
    bid = BidirectionalDecoding(pol, h=3, num_samples=5, num_modes=1)
    for t in range(7):
        bid.step(None)
        assert bool(bid.trace[-1].queried.all()) == (t % 3 == 0)
    assert bid.num_queries == 3


@SETTINGS
@given(st.integers(2, 3), st.integers(0, 1000), st.sampled_from(["ac", "ema", "ol", "bid"]))
def test_batch_rows_are_independent(b, seed, name):
    n = 4 if name == "bid" else None
    params = {"ac": {"tau": 0.5}, "ema": {"lam": 0.5}, "ol": {"h": 2}, "bid": {"h": 2, "num_samples": 4}}[name]
    pol = RandomChunks(b, 4, 2, seed, n=n, smooth=0.3)
    ex = make_executor(name, pol, **params)
    singles = []
    for r in range(b):
        sub = RandomChunks(b, 4, 2, seed, n=n, smooth=0.3)
        singles.append(make_executor(name, lambda obs, sub=sub, r=r: sub(obs)[r : r + 1], **params))
    for _ in range(6):
        a = ex.step(None)
        for r in range(b):
            assert torch.equal(a[r : r + 1], singles[r].step(None))


def test_row_reset_restarts_only_that_row():
    pol = RandomChunks(2, 4, 2, seed=0, smooth=0.0)
    ol = OpenLoop(pol, h=4)
    ol.step(None)
    ol.step(None)
    ol.reset(rows=[1])
    ol.step(None)
    tr = ol.trace[-1]
    assert tr.queried.tolist() == [False, True]


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: AdaptiveChunking.paper(p, tau=1.5), "tau"),
        (lambda p: AdaptiveChunking.paper(p, tau=-2.0), "tau"),
        (lambda p: AdaptiveChunking.paper(p, tau=-0.1, metric="l2"), "tau"),
        (lambda p: AdaptiveChunking.paper(p, metric="cosine"), "metric"),
        (lambda p: OpenLoop(p, h=0), "h"),
        (lambda p: OpenLoop(p, h=5, horizon=4), r"h=5 must lie in \[1, H=4\]"),
        (lambda p: TemporalEnsemble(p, lam=1.5), "lam"),
        (lambda p: BidirectionalDecoding(p, num_samples=3, num_modes=4), "num_modes"),
    ],
)
def test_bad_parameters(make, match):
    with pytest.raises(ValueError, match=match):
        make(lambda obs: torch.zeros(1, 4, 2))


def test_h_larger_than_chunk_found_at_first_query():
    with pytest.raises(ValueError, match=r"h=6 must lie in \[1, H=4\]"):
        OpenLoop(lambda obs: torch.zeros(1, 4, 2), h=6).step(None)


@pytest.mark.parametrize(
    "chunk, match",
    [
        (torch.zeros(4, 2), r"shape \(4, 2\); expected \(B, H, D\)"),
        (torch.tensor([[[0.0, math.nan]]]), "NaN"),
        ([[0.0]], "must return a Tensor"),
    ],
)
def test_bad_chunks(chunk, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveChunking.paper(lambda obs: chunk).step(None)


def test_bid_needs_sample_dim():
    with pytest.raises(ValueError, match=r"\(B, N, H, D\)"):
        BidirectionalDecoding(lambda obs: torch.zeros(1, 4, 2), h=2).step(None)


def test_normalized_comparison():
    stats = {"mean": torch.tensor([0.0, 100.0]), "std": torch.tensor([1.0, 100.0])}
    ac = AdaptiveChunking.paper(lambda obs: torch.zeros(1, 2, 2), tau=0.5, metric="l2", stats=stats)
    a, b = torch.tensor([[0.0, 100.0]]), torch.tensor([[0.0, 150.0]])
    assert ac.similarity(a, b).item() == pytest.approx(0.5)


def test_a_lerobot_policy_or_a_wrong_shape_is_refused_naming_the_right_entry_point() -> None:
    from sgac_vla.testing.lerobot_policies import make_tiny_diffusion

    policy = make_tiny_diffusion()
    with pytest.raises(TypeError, match=r"is a LeRobot policy, not a chunk policy.*sgac_vla\.diffusion\.SGACPolicy"):
        AdaptiveChunking(policy)
    one_action = AdaptiveChunking(lambda obs: torch.zeros(1, 4))  # select_action's (B, D), not a chunk
    with pytest.raises(ValueError, match=r"shape \(1, 4\); expected \(B, H, D\).*SGACPolicy"):
        one_action.step({})
