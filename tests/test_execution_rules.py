"""sgac_vla.execution: the driver fed from outside, executed actions' ages, and AC's options from their definitions.

Every option of :class:`~sgac_vla.execution.rules.AdaptiveChunkingRule` is checked against its stated definition and
against the settings that reduce it to the paper's AC, to closed loop and to open loop.
"""

from __future__ import annotations

import math

import pytest
import torch

from sgac_vla import AdaptiveChunking, ClosedLoop, OpenLoop
from sgac_vla.execution import AdaptiveChunkingRule, ChunkDriver, Latency, OpenLoopRule, RowState
from sgac_vla.executors import ActionStats, make_executor

H, D = 8, 4


class Chunks:
    """Seeded chunks (B, H, D) near a per-row base (``noise`` small: plans agree, AC keeps), or (B, N, H, D)."""

    def __init__(self, b: int = 1, seed: int = 0, noise: float = 0.05, n: int | None = None) -> None:
        self.gen = torch.Generator().manual_seed(seed)
        self.shape = (b, H, D) if n is None else (b, n, H, D)
        self.base = torch.randn((b, 1, D), generator=self.gen)
        if n is not None:
            self.base = self.base.unsqueeze(1)
        self.noise = noise
        self.calls: list[torch.Tensor] = []

    def __call__(self, obs: object) -> torch.Tensor:
        chunk = self.base + self.noise * torch.randn(self.shape, generator=self.gen)
        self.calls.append(chunk)
        return chunk


def _actions(executor, steps: int = 30) -> list[torch.Tensor]:
    return [executor.step(t) for t in range(steps)]


def test_the_driver_is_fed_from_outside_and_never_calls_a_policy() -> None:
    driver = ChunkDriver(OpenLoopRule(h=3))
    assert driver.wants() is None  # before the first chunk: every row, batch size unknown
    with pytest.raises(RuntimeError, match="before any chunk"):
        driver.act()
    chunk = torch.arange(2 * H * D, dtype=torch.float32).view(2, H, D)
    driver.deliver(None, chunk)
    assert torch.equal(driver.act(), chunk[:, 0])
    assert driver.wants().tolist() == [False, False]
    driver.reset(rows=[1])
    assert driver.wants().tolist() == [False, True]  # the reset row asks; the other runs its plan
    driver.deliver([1], chunk[:1] + 100)
    assert torch.equal(driver.act(), torch.stack([chunk[0, 1], chunk[0, 0] + 100]))
    with pytest.raises(ValueError, match="2 chunks delivered for 1 rows"):
        driver.deliver([0], chunk)


def test_ages_count_steps_since_the_observation_an_action_came_from() -> None:
    ol = OpenLoop(Chunks(), h=4)
    _actions(ol, 12)
    assert [float(t.age[0]) for t in ol.trace] == [0, 1, 2, 3] * 3
    cl = ClosedLoop(Chunks())
    _actions(cl, 5)
    assert all(float(t.age[0]) == 0 for t in cl.trace)
    ac = AdaptiveChunking.paper(Chunks(noise=0.0), tau=0.9)  # identical chunks: AC keeps its first plan
    _actions(ac, 10)
    # the queue holds H actions; each keep appends the new chunk's far end, which runs H − 1 steps later
    assert [float(t.age[0]) for t in ac.trace] == [*range(H), H - 1, H - 1]
    # under latency a chunk's first action runs k steps after its observation; the idle action has no age
    late = OpenLoop(Chunks(), h=4, latency=Latency(100))
    _actions(late, 8)
    ages = [float(t.age[0]) for t in late.trace]
    assert math.isnan(ages[0]) and math.isnan(ages[1]) and ages[2:6] == [2, 3, 4, 5]


def test_keep_m_bounds_the_executed_actions_age_and_keep_0_is_closed_loop() -> None:
    paper = AdaptiveChunking.paper(Chunks(noise=0.01), tau=0.5)
    _actions(paper)
    assert max(float(t.age[0]) for t in paper.trace) > 3  # the paper's keep runs actions predicted long ago
    for m in (1, 3):
        bounded = AdaptiveChunking.paper(Chunks(noise=0.01), tau=0.5, keep=m)
        _actions(bounded)
        ages = [float(t.age[0]) for t in bounded.trace]
        assert max(ages) == m and not any(bool(t.replanned[0]) for t in bounded.trace[1:])
    cl, zero = ClosedLoop(Chunks(b=2, seed=3)), AdaptiveChunking.paper(Chunks(b=2, seed=3), tau=0.5, keep=0)
    assert all(torch.equal(a, b) for a, b in zip(_actions(cl), _actions(zero), strict=True))


def test_append_false_keeps_the_plan_as_it_is_and_replans_when_it_runs_out_or_disagrees() -> None:
    same = AdaptiveChunking.paper(Chunks(noise=0.0), tau=0.9, append=False)  # identical chunks: every chunk agrees
    _actions(same, 2 * H + 3)
    # the first plan runs down whole (ages 0 … H−1), then the empty queue takes a fresh chunk: open loop with h = H
    assert [float(t.age[0]) for t in same.trace] == [*range(H), *range(H), 0, 1, 2]
    assert [bool(t.replanned[0]) for t in same.trace] == ([True] + [False] * (H - 1)) * 2 + [True, False, False]
    steps = torch.arange(H, dtype=torch.float32).view(1, H, 1)

    def by_obs(obs: object) -> torch.Tensor:  # a deterministic chunk of the observation (OL asks less often)
        return (steps + 10.0 * float(obs)).expand(2, H, D).clone()

    assert all(torch.equal(a, b) for a, b in zip(_actions(OpenLoop(by_obs, h=H), 20),
                                                 _actions(AdaptiveChunking.paper(by_obs, tau=-1.0, append=False), 20),
                                                 strict=True)), "a threshold every chunk passes: open loop, h = H"
    noisy = AdaptiveChunking.paper(Chunks(b=2, seed=6, noise=2.0), tau=0.999, append=False)
    _actions(noisy, 12)
    assert all(bool(t.replanned.all()) for t in noisy.trace), "a disagreeing chunk replaces the plan every step"
    assert AdaptiveChunkingRule.paper(append=False).describe()["append"] is False
    with pytest.raises(ValueError, match="append=False keeps the whole plan; it cannot be combined with keep=2"):
        AdaptiveChunkingRule.paper(append=False, keep=2)
    with pytest.raises(ValueError, match="append .* must be true or false"):
        AdaptiveChunkingRule.paper(append="no")  # type: ignore[arg-type]


def test_blend_keeps_like_ema_and_reduces_to_ema_the_paper_rule_and_closed_loop() -> None:
    from sgac_vla import TemporalEnsemble

    def pair(**options: object) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        return (_actions(AdaptiveChunking.paper(Chunks(b=2, seed=8, noise=0.3), **options)),
                _actions(TemporalEnsemble(Chunks(b=2, seed=8, noise=0.3), lam=0.5)))

    blended, ema = pair(tau=-1.0, blend=0.5)  # every chunk passes: EMA
    assert all(torch.equal(a, b) for a, b in zip(blended, ema, strict=True))
    paper = _actions(AdaptiveChunking.paper(Chunks(b=2, seed=8, noise=0.3), tau=0.97))
    one = _actions(AdaptiveChunking.paper(Chunks(b=2, seed=8, noise=0.3), tau=0.97, blend=1.0))
    assert all(torch.equal(a, b) for a, b in zip(paper, one, strict=True)), "blend=1 is the paper's keep"
    policy = Chunks(b=2, seed=8, noise=0.3)
    cl = _actions(AdaptiveChunking.paper(policy, tau=math.inf, blend=0.5), 10)
    assert all(torch.equal(a, c[:, 0]) for a, c in zip(cl, policy.calls, strict=True)), "tau=inf: closed loop"
    # a keep blends the whole overlap; a disagreement replaces the plan by the new chunk
    rule = AdaptiveChunkingRule.paper(tau=0.9, blend=0.25)
    plan, agree = torch.ones(3, D), torch.full((H, D), 2.0)
    row = RowState(plan=plan.clone(), fresh=False)
    merge = rule.merge(row, agree)
    assert not merge.replanned and merge.kept == 0
    assert torch.equal(row.plan[:3], torch.full((3, D), 1.75)) and torch.equal(row.plan[3:], agree[3:])
    row = RowState(plan=plan.clone(), fresh=False)
    assert rule.merge(row, -agree).replanned and torch.equal(row.plan, -agree)
    assert AdaptiveChunkingRule.paper(blend=0.5).describe()["blend"] == 0.5
    assert "blend" not in AdaptiveChunkingRule.paper().describe()
    with pytest.raises(ValueError, match=r"blend \(weight of the old plan in a keep\) must lie in \[0, 1\]"):
        AdaptiveChunkingRule.paper(blend=1.5)
    with pytest.raises(ValueError, match="blend=0.5 merges the whole overlap; it cannot be combined with keep=2"):
        AdaptiveChunkingRule.paper(blend=0.5, keep=2)
    with pytest.raises(ValueError, match="cannot be combined with append=False"):
        AdaptiveChunkingRule.paper(blend=0.5, append=False)


def test_period_m_queries_every_m_steps_and_reduces_to_open_loop_and_to_the_paper_rule() -> None:
    steps = torch.arange(H, dtype=torch.float32).view(1, H, 1)

    def by_obs(obs: object) -> torch.Tensor:  # a deterministic chunk of the observation
        return (steps + 10.0 * float(obs)).expand(2, H, D).clone()

    for m in (2, 3):
        ol, ac = OpenLoop(by_obs, h=m), AdaptiveChunking.paper(by_obs, tau=math.inf, period=m)
        assert all(torch.equal(a, b) for a, b in zip(_actions(ol, 20), _actions(ac, 20), strict=True)), m
        assert [bool(t.queried[0]) for t in ac.trace] == [t % m == 0 for t in range(20)]
    paper = AdaptiveChunking.paper(Chunks(b=2, seed=4, noise=0.3), tau=0.97)
    one = AdaptiveChunking.paper(Chunks(b=2, seed=4, noise=0.3), tau=0.97, period=1)
    assert all(torch.equal(a, b) for a, b in zip(_actions(paper), _actions(one), strict=True))
    # every chunk agrees: a keep every m steps appends the new chunk's far end, the plan never runs out
    same = AdaptiveChunking.paper(Chunks(noise=0.0), tau=0.9, period=2)
    _actions(same, 3 * H)
    assert [bool(t.queried[0]) for t in same.trace] == [t % 2 == 0 for t in range(3 * H)]
    assert not any(bool(t.replanned[0]) for t in same.trace[1:])
    # a plan that runs out is replaced at once, whatever the period (append=False, m > H)
    long = AdaptiveChunking.paper(Chunks(noise=0.0), tau=0.9, period=H + 3, append=False)
    _actions(long, 2 * H)
    assert [bool(t.queried[0]) for t in long.trace] == [t % H == 0 for t in range(2 * H)]
    assert AdaptiveChunkingRule.paper(period=2).describe()["period"] == 2
    assert "period" not in AdaptiveChunkingRule.paper().describe()
    with pytest.raises(ValueError, match=r"period \(control steps between AC's queries\) must be an int >= 1"):
        AdaptiveChunkingRule.paper(period=0)


@pytest.mark.parametrize("options", [{}, {"window": 3}, {"gripper": D - 1}, {"keep": 2}, {"confirm": 2},
                                     {"append": False}])
def test_tau_inf_is_closed_loop_whatever_the_options(options: dict) -> None:
    n = options.get("confirm")
    policy = Chunks(b=2, seed=5, n=n) if n else Chunks(b=2, seed=5)
    ac = AdaptiveChunking.paper(policy, tau=math.inf, **options)
    actions = _actions(ac, 12)
    for t, (action, chunk) in enumerate(zip(actions, policy.calls, strict=True)):
        if n:  # replaced every step by the sample nearest the plan: one of this step's samples
            assert any(torch.equal(action[r], chunk[r, i, 0]) for r in range(2) for i in range(n))
        else:
            assert torch.equal(action, chunk[:, 0]), t


def test_the_paper_rule_and_its_options_at_their_defaults_are_bit_identical() -> None:
    plain = AdaptiveChunking.paper(Chunks(b=3, seed=9, noise=0.3), tau=0.97)
    explicit = make_executor("ac", Chunks(b=3, seed=9, noise=0.3), tau=0.97, window=1, gripper=None, keep=None,
                             confirm=1, center=True, blend=None, period=1)
    assert all(torch.equal(a, b) for a, b in zip(_actions(plain), _actions(explicit), strict=True))


def test_window_compares_the_mean_similarity_of_the_next_k_actions() -> None:
    rule = AdaptiveChunkingRule.paper(tau=0.5, window=3)
    plan = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [5.0, 5.0]])
    new = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 1.0], [-5.0, 5.0]])
    cos = torch.nn.functional.cosine_similarity(plan[:3], new[:3], dim=-1)
    assert float(rule.similarity(plan, new)[0]) == pytest.approx(float(cos.mean()))
    assert float(rule.similarity(plan[:2], new)[0]) == pytest.approx(float(cos[:2].mean()))  # cut to the shorter


def test_gripper_is_decided_by_the_newest_chunk_and_never_replans_the_arm() -> None:
    g = D - 1
    base = torch.tensor([1.0, 0.5, -0.2, 1.0])
    calls = []

    def policy(obs: int) -> torch.Tensor:
        chunk = base.expand(1, H, D).clone()
        chunk[..., g] = 1.0 if obs % 2 == 0 else -1.0  # the gripper command flips every step
        calls.append(chunk)
        return chunk

    ac = AdaptiveChunking.paper(policy, tau=0.99, gripper=g)
    actions = _actions(ac, 6)
    assert [float(a[0, g]) for a in actions] == [1.0, -1.0, 1.0, -1.0, 1.0, -1.0]  # always the newest command
    assert [bool(t.replanned[0]) for t in ac.trace] == [True] + [False] * 5  # the arm never replans for it
    paper = AdaptiveChunking.paper(policy, tau=0.99)
    _actions(paper, 6)
    assert all(bool(t.replanned[0]) for t in paper.trace)  # the raw cosine replans on every gripper flip


def test_center_false_compares_actions_divided_by_the_scale_without_the_offset() -> None:
    stats = ActionStats(min=torch.tensor([-1.0, 0.0]), max=torch.tensor([1.0, 4.0]))
    a, b = torch.tensor([[0.5, 1.0]]), torch.tensor([[0.4, 2.0]])
    scaled = AdaptiveChunkingRule.paper(stats=stats, center=False).similarity(a, b)
    scale = torch.tensor([1.0, 2.0])  # half the range
    assert float(scaled[0]) == pytest.approx(float(torch.nn.functional.cosine_similarity(a / scale, b / scale)))
    centred = AdaptiveChunkingRule.paper(stats=stats).similarity(a, b)
    lo = torch.tensor([-1.0, 0.0])
    expect = torch.nn.functional.cosine_similarity(2 * (a - lo) / (2 * scale) - 1, 2 * (b - lo) / (2 * scale) - 1)
    assert float(centred[0]) == pytest.approx(float(expect))


def test_confirm_keeps_when_any_sample_agrees_and_else_takes_the_sample_nearest_the_plan() -> None:
    rule = AdaptiveChunkingRule.paper(tau=0.9, confirm=2)
    plan = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    agree, outlier = torch.tensor([[1.0, 0.1]] * 4), torch.tensor([[-1.0, 0.0]] * 4)
    row = RowState(plan=plan.clone(), fresh=False)
    merge = rule.merge(row, torch.stack([outlier, agree]))
    assert not merge.replanned and torch.equal(row.plan, torch.cat([plan, agree[3:]]))  # appended from the agreeing one
    near, far = torch.tensor([[0.0, 1.0]] * 4), torch.tensor([[-1.0, 0.0]] * 4)
    row = RowState(plan=plan.clone(), fresh=False)
    merge = rule.merge(row, torch.stack([far, near]))
    assert merge.replanned and torch.equal(row.plan, near)  # none agrees: the sample nearest the plan
    one = AdaptiveChunkingRule.paper(tau=0.9)
    assert one.sampled is False and rule.sampled is True and rule.num_samples == 2


def test_a_calibrated_tau_replans_two_samples_of_one_observation_at_the_given_rate() -> None:
    gen = torch.Generator().manual_seed(0)
    base = torch.randn(400, 1, D, generator=gen)
    first = base + 0.3 * torch.randn(400, H, D, generator=gen)
    second = base + 0.3 * torch.randn(400, H, D, generator=gen)
    rule = AdaptiveChunkingRule.paper().calibrated(first, second, quantile=0.1)
    sims = torch.nn.functional.cosine_similarity(first[:, 0], second[:, 0], dim=-1)
    assert float((sims < rule.tau).float().mean()) == pytest.approx(0.1, abs=0.01)
    with pytest.raises(ValueError, match="quantile"):
        AdaptiveChunkingRule.paper().calibrated(first, second, quantile=1.0)


@pytest.mark.parametrize(
    ("options", "match"),
    [({"window": 0}, "window"), ({"keep": -1}, "keep"), ({"confirm": 0}, "confirm"), ({"gripper": 1.5}, "gripper"),
     ({"center": "yes"}, "center")],
)
def test_bad_ac_options_are_refused_naming_them(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AdaptiveChunkingRule.paper(**options)


def test_a_world_only_past_takes_the_given_keys_from_the_past_and_the_rest_from_now() -> None:
    from sgac_vla.guidance import PastObservation, resolve_negative

    now = {"observation.state": torch.ones(2, 3), "observation.environment_state": torch.ones(2, 5)}
    past = {"observation.state": torch.zeros(2, 3), "observation.environment_state": torch.zeros(2, 5)}
    world = resolve_negative("past", keys=("observation.environment_state",))
    mixed = world.condition(now, past)
    assert torch.equal(mixed["observation.state"], now["observation.state"])  # the robot's state is current
    assert torch.equal(mixed["observation.environment_state"], past["observation.environment_state"])
    assert PastObservation().condition(now, past) is past  # the paper's SG: the whole window back
    with pytest.raises(ValueError, match="not in the observation"):
        PastObservation(keys=("observation.missing",)).condition(now, past)
    with pytest.raises(ValueError, match="keys"):
        PastObservation(keys="observation.state")  # type: ignore[arg-type]


def test_harness_arms_take_acs_options_and_a_world_only_negative() -> None:
    from eval_libero.methods import method_spec
    from eval_libero.run.arms import arm_driver

    plain = method_spec("sg+ac")
    assert "window" not in plain.params and "keys" not in plain.params  # at their defaults: today's keys
    spec = method_spec("sg+ac", {"window": 3, "keep": 4, "gripper": 6, "keys": ["observation.environment_state"],
                                 "blend": None, "period": 1})
    assert spec.label != plain.label and spec.typed.guidance.options == {"keys": ("observation.environment_state",)}

    class Bound:
        action_stats = None

    rule = arm_driver(spec, Bound()).rule  # type: ignore[arg-type]
    assert (rule.window, rule.keep, rule.gripper, rule.confirm) == (3, 4, 6, 1)
    assert arm_driver(method_spec("ac", {"confirm": 2}), Bound()).rule.sampled  # type: ignore[arg-type]
    assert arm_driver(method_spec("ac", {"period": 3}), Bound()).rule.period == 3  # type: ignore[arg-type]
    assert method_spec("ac").params["period"] == 2  # the shipped rule's: a record says so
    assert "period" not in method_spec("ac", {"period": 1}).label  # the paper's: left out, as in older records
    paper = arm_driver(method_spec("ac", {"tau": 0.97, "blend": None, "period": 1}), Bound()).rule  # type: ignore[arg-type]
    assert (paper.tau, paper.blend, paper.period) == (0.97, None, 1)
    with pytest.raises(ValueError, match="methods.sg.keys"):
        method_spec("sg", {"keys": "observation.state"})


def test_world_only_self_guidance_on_a_lerobot_diffusion_policy() -> None:
    """keys = every observation entry is the paper's SG bit for bit; keys = one entry is a guidance of its own."""
    from lerobot_fixtures import DP_KINDS, tiny_policy

    from sgac_vla import apply_self_guidance
    from sgac_vla.testing.lerobot_policies import make_batch

    policy = tiny_policy(DP_KINDS[0])
    observations = [make_batch(policy, 2, seed=0) for _ in range(9)]  # n_action_steps = 4: guided queries at 4, 8
    keys = sorted(k for k, v in observations[0].items() if isinstance(v, torch.Tensor))
    for i, obs in enumerate(observations):  # every entry moves from step to step
        for key in keys:
            obs[key] = obs[key] + 0.5 * i

    def actions(**options) -> torch.Tensor:
        policy.reset()
        out = []
        with apply_self_guidance(policy, w=2.0, **options):
            for i, obs in enumerate(observations):
                torch.manual_seed(100 + i)
                out.append(policy.select_action(dict(obs)))
        return torch.stack(out)

    full, every = actions(), actions(keys=keys)
    assert torch.equal(full, every)
    world = actions(keys=["observation.environment_state"])
    assert not torch.equal(world, full)  # the robot's own state is not shifted: another guided difference


def test_gripper_separate_with_checkpoint_scaling_normalises_all_dimensions_then_compares_the_arm() -> None:
    stats = ActionStats(min=torch.tensor([-2.0, -1.0, -1.0]), max=torch.tensor([2.0, 1.0, 1.0]))
    rule = AdaptiveChunkingRule.paper(tau=0.9, gripper=2, stats=stats, center=False)
    plan = torch.tensor([[2.0, 0.0, 1.0]])
    new = torch.tensor([[2.0, 0.0, -1.0]])  # the same arm command, the opposite gripper
    assert float(rule.similarity(plan, new)[0]) == pytest.approx(1.0)
    scaled = torch.tensor([[0.0, 1.0, 1.0]])  # (0, 1) against (1, 0) after scaling the first dimension by 2
    assert float(rule.similarity(torch.tensor([[2.0, 0.0, 1.0]]), scaled)[0]) == pytest.approx(0.0, abs=1e-6)


def test_the_shipped_default_is_half_rate_blending_and_the_paper_rule_is_its_own_name() -> None:
    """``AdaptiveChunking()`` is :data:`DEFAULT_AC` (a chunk every 2nd step, every chunk blended with λ = 0.5), checked
    against a loop written from that definition; ``.paper()`` is the paper's AC, keyword for keyword."""
    from sgac_vla.execution import DEFAULT_AC, PAPER_AC, PAPER_TAU

    assert dict(DEFAULT_AC) == {"tau": -1.0, "blend": 0.5, "period": 2}
    assert dict(PAPER_AC) == {"tau": PAPER_TAU, "blend": None, "period": 1} and PAPER_TAU == 0.97
    rule = AdaptiveChunkingRule()
    assert (rule.tau, rule.blend, rule.period) == (-1.0, 0.5, 2)
    assert AdaptiveChunkingRule.paper() == AdaptiveChunkingRule(tau=0.97, blend=None, period=1)
    assert AdaptiveChunkingRule.paper(tau=0.99, window=3).window == 3

    shipped = AdaptiveChunking(Chunks(b=2, seed=11, noise=0.3))
    got = _actions(shipped, 15)
    policy = Chunks(b=2, seed=11, noise=0.3)  # the same chunks, by hand
    plan, want = None, []
    for t in range(15):
        if t % 2 == 0:  # a query every 2nd step
            new = policy(None)
            if plan is None:
                plan = new
            else:  # keep always (τ = −1) and blend the overlap: λ·plan + (1 − λ)·new, the new chunk beyond it
                n = plan.shape[1]
                plan = torch.cat([0.5 * plan + 0.5 * new[:, :n], new[:, n:]], dim=1)
        want.append(plan[:, 0])
        plan = plan[:, 1:]
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(got, want, strict=True))
    assert len(policy.calls) == 8 and not any(bool(t.replanned.any()) for t in shipped.trace[1:])
    paper = _actions(AdaptiveChunking.paper(Chunks(b=2, seed=11, noise=0.3)), 15)
    explicit = _actions(AdaptiveChunking(Chunks(b=2, seed=11, noise=0.3), tau=0.97, blend=None, period=1), 15)
    assert all(torch.equal(a, b) for a, b in zip(paper, explicit, strict=True))
    with pytest.raises(ValueError, match="pass blend=None"):  # options that exclude a blend say how to get none
        AdaptiveChunkingRule(keep=4)
