"""AC's parts alone — :class:`Comparison`, :class:`KeepPolicy`, :class:`Schedule` — and the rule composed of them.

Each part is checked against its docstring's definition on hand-written tensors, and each refuses a bad value
naming the field and the value. The composition: the flat options set the parts' fields, the two named
compositions are the paper's rule and the shipped one, and the executor façade takes a composed rule or options.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from sgac_vla.execution import (
    DEFAULT_AC,
    DEFAULT_AC_RULE,
    PAPER_AC,
    PAPER_AC_RULE,
    ACRule,
    ActionStats,
    AdaptiveChunkingRule,
    Comparison,
    KeepPolicy,
    Probe,
    RowState,
    Schedule,
)
from sgac_vla.executors import AdaptiveChunking, executor_defaults, make_rule, nullable_parameters


# ---------------------------------------------------------------- Comparison
def test_a_comparison_averages_the_window_and_leaves_the_gripper_out() -> None:
    plan = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    new = torch.tensor([[1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 1.0, -1.0], [5.0, 5.0, 5.0]])
    heads = Comparison(gripper=2).chunk_similarity(plan, new)
    assert heads.shape == (1,) and heads.dtype == torch.float32 and float(heads[0]) == pytest.approx(1.0)
    window = Comparison(window=2, gripper=2).chunk_similarity(plan, new)
    assert float(window[0]) == pytest.approx(0.5)  # cos 1 and cos 0 over the arm
    longer = Comparison(window=10, gripper=2).chunk_similarity(plan, new)  # cut to the plan's 3 actions
    assert float(longer[0]) == pytest.approx((1.0 + 0.0 + 1.0) / 3)
    every = Comparison().chunk_similarity(plan, new)  # the gripper compared too: cos((1,0,1), (1,0,-1)) = 0
    assert float(every[0]) == pytest.approx(0.0, abs=1e-7)
    l1 = Comparison(tau=0.5, metric="l1").chunk_similarity(plan, new)
    assert float(l1[0]) == pytest.approx(2.0 / 3)


def test_a_comparison_normalises_every_dimension_before_dropping_the_gripper() -> None:
    stats = ActionStats(mean=torch.tensor([0.0, 10.0, 0.0]), std=torch.tensor([1.0, 10.0, 100.0]))
    compare = Comparison(tau=0.1, metric="l2", stats=stats, gripper=0)
    a, b = torch.tensor([[3.0, 10.0, 0.0]]), torch.tensor([[-3.0, 20.0, 100.0]])
    assert float(compare.chunk_similarity(a, b)[0]) == pytest.approx(math.sqrt(1.0 + 1.0))
    scaled = dataclasses.replace(compare, center=False)  # no offset: the same differences here
    assert float(scaled.chunk_similarity(a, b)[0]) == pytest.approx(math.sqrt(2.0))
    assert isinstance(compare, ACRule) and compare.similarity(a, b).shape == (1,)  # the action comparison too


def test_a_comparison_agrees_picks_the_nearest_and_hands_the_gripper_to_the_newest_chunk() -> None:
    sims = torch.tensor([0.2, 0.9, 0.95])
    assert Comparison(tau=0.9).keep(sims).tolist() == [False, True, True]
    assert Comparison(tau=0.9).nearest(sims) == 2
    assert Comparison(tau=0.3, metric="l2").keep(sims).tolist() == [True, False, False]
    assert Comparison(tau=0.3, metric="l2").nearest(sims) == 0
    assert Comparison(tau=math.inf).keep(torch.tensor([1.0])).tolist() == [False]  # never: closed loop
    merged, new = torch.zeros(3, 2), torch.tensor([[1.0, 7.0], [2.0, 8.0]])
    assert torch.equal(Comparison(gripper=1).newest_gripper(merged, new), torch.tensor([[0, 7], [0, 8], [0, 0.0]]))
    assert torch.equal(merged, torch.zeros(3, 2)), "the merged plan is not changed in place"
    assert Comparison().newest_gripper(merged, new) is merged


def test_a_calibrated_comparison_sets_tau_at_the_quantile_of_two_samples() -> None:
    gen = torch.Generator().manual_seed(3)
    base = torch.randn(200, 1, 3, generator=gen)
    first, second = (base + 0.3 * torch.randn(200, 4, 3, generator=gen) for _ in range(2))
    tuned = Comparison(window=2).calibrated(first, second, quantile=0.2)
    sims = torch.cat([tuned.chunk_similarity(a, b) for a, b in zip(first, second, strict=True)])
    assert isinstance(tuned, Comparison) and tuned.window == 2
    assert float((sims < tuned.tau).float().mean()) == pytest.approx(0.2, abs=0.01)
    distance = Comparison(tau=0.0, metric="l1").calibrated(first, second, quantile=0.2)
    dists = torch.cat([distance.chunk_similarity(a, b) for a, b in zip(first, second, strict=True)])
    assert float((dists > distance.tau).float().mean()) == pytest.approx(0.2, abs=0.01)
    with pytest.raises(ValueError, match=r"quantile must lie in \(0, 1\), got 0"):
        Comparison().calibrated(first, second, quantile=0)
    with pytest.raises(ValueError, match=r"\(200, 4, 3\) and \(200, 3, 3\)"):
        Comparison().calibrated(first, second[:, :3])


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"window": 0}, r"window \(actions AC compares\) must be an int >= 1, got 0"),
        ({"window": 2.0}, r"window .* got 2\.0"),
        ({"gripper": -1}, r"gripper \(index of the gripper dimension\) must be an int >= 0, got -1"),
        ({"gripper": True}, r"gripper .* got True"),
        ({"tau": 1.5}, r"tau for cosine similarity must lie in \[-1, 1\] .* got 1\.5"),
        ({"tau": -0.1, "metric": "l2"}, r"tau for the l2 distance must be >= 0, got -0\.1"),
        ({"tau": math.nan}, r"tau must be a number, got nan"),
        ({"metric": "cosine"}, r"metric must be 'cos', 'l1' or 'l2', got 'cosine'"),
        ({"center": "yes"}, r"center must be true or false, got 'yes'"),
    ],
)
def test_a_comparison_refuses_bad_values_naming_them(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Comparison(**options)


# ---------------------------------------------------------------- KeepPolicy
PLAN = torch.tensor([[1.0], [2.0], [3.0]])
NEW = torch.tensor([[10.0], [20.0], [30.0], [40.0]])


@pytest.mark.parametrize(
    ("policy", "want", "kept"),
    [
        (KeepPolicy(), [1, 2, 3, 40], 3),  # append: Q ⧺ C'[|Q|:]
        (KeepPolicy(keep=1), [1, 20, 30, 40], 1),  # Q[:m] ⧺ C'[m:]
        (KeepPolicy(keep=0), [10, 20, 30, 40], 0),  # a keep is a replacement
        (KeepPolicy(keep=9), [1, 2, 3, 40], 3),  # m beyond the plan: all of it
        (KeepPolicy(blend=0.25), [7.75, 15.5, 23.25, 40], 0),  # λ·Q + (1 − λ)·C' on the overlap, C' beyond
        (KeepPolicy(blend=1.0), [1, 2, 3, 40], 0),  # the paper's keep, with every action dated anew
        (KeepPolicy(append=False), [1, 2, 3], 3),  # Q as it is
    ],
)
def test_a_keep_policy_merges_as_its_definition_says(policy: KeepPolicy, want: list, kept: int) -> None:
    merged, count = policy.kept(PLAN, NEW)
    assert torch.equal(merged, torch.tensor(want, dtype=torch.float32)[:, None]) and count == kept


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"keep": -1}, r"keep \(planned actions a keep retains\) must be an int >= 0, got -1"),
        ({"keep": 1.5}, r"keep .* got 1\.5"),
        ({"blend": 1.5}, r"blend \(weight of the old plan in a keep\) must lie in \[0, 1\], got 1\.5"),
        ({"blend": "half"}, r"blend .* got 'half'"),
        ({"blend": 0.5, "keep": 2}, r"blend=0\.5 merges the whole overlap; it cannot be combined with keep=2"),
        ({"blend": 0.5, "append": False}, r"blend=0\.5 .* cannot be combined with append=False"),
        ({"append": "no"}, r"append .* must be true or false, got 'no'"),
        ({"append": False, "keep": 2}, r"append=False keeps the whole plan; it cannot be combined with keep=2"),
    ],
)
def test_a_keep_policy_refuses_bad_values_naming_them(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        KeepPolicy(**options)


# ---------------------------------------------------------------- Schedule
def test_a_schedule_asks_every_period_steps_and_whenever_the_plan_ran_out() -> None:
    every, third = Schedule(), Schedule(period=3)
    running = RowState(plan=torch.zeros(4, 2), fresh=False, executed=2)
    assert every.wants(running) and not third.wants(running)
    assert third.wants(dataclasses.replace(running, executed=3))
    assert third.wants(RowState(plan=torch.zeros(0, 2), fresh=False, executed=1)), "an empty plan always asks"
    assert third.wants(RowState()), "a fresh row always asks"
    assert not Schedule().sampled and Schedule(confirm=3).sampled


def test_a_schedule_with_a_probe_asks_the_rows_question_at_latency_0_only() -> None:
    assert Schedule().request(0, lambda chunk: True) == {}
    probe = Schedule(probe=2).request(0, lambda chunk: bool(chunk.sum() > 0))["probe"]
    assert isinstance(probe, Probe) and probe.steps == 2
    assert probe.agrees(torch.ones(1, 2, 2)) and not probe.agrees(-torch.ones(1, 2, 2))
    assert not Schedule(probe=1).request(0, None)["probe"].agrees(torch.ones(1, 2, 2)), "no plan: never agrees"
    with pytest.raises(ValueError, match="probe=2 needs latency 0; the next call is expected to take 3"):
        Schedule(probe=2).request(3, lambda chunk: True)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"period": 0}, r"period \(control steps between AC's queries\) must be an int >= 1, got 0"),
        ({"period": True}, r"period .* got True"),
        ({"confirm": 0}, r"confirm \(samples per step\) must be an int >= 1, got 0"),
        ({"probe": 0}, r"probe \(denoising steps before the keep/replace question\) must be an int >= 1, got 0"),
        ({"probe": 2, "confirm": 2}, r"probe=2 takes one sample per step; it cannot be combined with confirm=2"),
    ],
)
def test_a_schedule_refuses_bad_values_naming_them(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Schedule(**options)


# ---------------------------------------------------------------- the composition
def test_the_named_compositions_are_the_paper_rule_and_the_shipped_one() -> None:
    assert AdaptiveChunkingRule(Comparison(), KeepPolicy(), Schedule()) == PAPER_AC_RULE
    assert PAPER_AC_RULE == AdaptiveChunkingRule.paper() == AdaptiveChunkingRule(**PAPER_AC)
    assert DEFAULT_AC_RULE == AdaptiveChunkingRule() == AdaptiveChunkingRule.paper(**DEFAULT_AC)
    assert (PAPER_AC_RULE.tau, PAPER_AC_RULE.blend, PAPER_AC_RULE.period) == (0.97, None, 1)
    assert DEFAULT_AC_RULE.parts() == {"comparison": Comparison(tau=-1.0), "keeping": KeepPolicy(blend=0.5),
                                       "schedule": Schedule(period=2), "chunk": None}


def test_flat_options_set_the_parts_fields_over_the_given_or_shipped_parts() -> None:
    rule = AdaptiveChunkingRule(tau=0.9, window=3, keep=2, blend=None, confirm=2, chunk=5)
    assert rule.comparison == Comparison(tau=0.9, window=3)
    assert rule.keeping == KeepPolicy(keep=2) and rule.schedule == Schedule(period=2, confirm=2)
    assert (rule.tau, rule.window, rule.keep, rule.confirm, rule.chunk, rule.num_samples) == (0.9, 3, 2, 2, 5, 2)
    assert rule.sampled and not rule.requests and AdaptiveChunkingRule(probe=1).requests
    assert AdaptiveChunkingRule(**rule.params()) == rule
    assert dataclasses.replace(rule, tau=0.5).comparison == Comparison(tau=0.5, window=3)
    composed = AdaptiveChunkingRule(Comparison(tau=0.8), schedule=Schedule(period=1), gripper=6)
    assert composed.comparison == Comparison(tau=0.8, gripper=6) and composed.keeping == DEFAULT_AC_RULE.keeping
    scaled = AdaptiveChunkingRule(stats={"min": [0.0], "max": [2.0]}).stats  # a stats mapping, as configs give it
    assert isinstance(scaled, ActionStats) and torch.equal(scaled.max, torch.tensor([2.0]))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"takes no option \['lam'\]"):
        AdaptiveChunkingRule(lam=0.5)
    with pytest.raises(TypeError, match="keeping must be a KeepPolicy, got Schedule"):
        AdaptiveChunkingRule(keeping=Schedule())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"chunk \(actions of each chunk AC uses\) must be an int >= 1 or None, got 0"):
        AdaptiveChunkingRule(chunk=0)
    with pytest.raises(ValueError, match="pass blend=None"):  # the shipped keep policy blends
        AdaptiveChunkingRule(keep=4)


def test_the_executor_takes_a_composed_rule_or_options_and_the_registry_reads_the_parts() -> None:
    def policy(obs: object) -> torch.Tensor:
        return torch.ones(1, 4, 2)

    composed = AdaptiveChunkingRule(Comparison(tau=0.5), KeepPolicy(keep=1), Schedule())
    executor = AdaptiveChunking(policy, composed, period=3)
    assert executor.rule == dataclasses.replace(composed, period=3)
    assert (executor.tau, executor.keep, executor.period, executor.blend) == (0.5, 1, 3, None)
    assert AdaptiveChunking(policy).rule == DEFAULT_AC_RULE and AdaptiveChunking.paper(policy).rule == PAPER_AC_RULE
    assert AdaptiveChunking(policy, schedule=Schedule(period=4)).rule.period == 4
    assert AdaptiveChunking(policy, chunk=2, horizon=4).horizon == 2
    with pytest.raises(TypeError, match="must be an AdaptiveChunkingRule .* got float"):
        AdaptiveChunking(policy, 0.9)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="unexpected keyword argument 'lam'"):
        AdaptiveChunking(policy, lam=0.5)
    assert executor_defaults("ac") == DEFAULT_AC_RULE.params()
    assert nullable_parameters("ac") == {"stats", "chunk", "gripper", "keep", "probe", "blend"}
    assert make_rule("ac", **PAPER_AC) == PAPER_AC_RULE
    with pytest.raises(ValueError, match=r"executor 'ac' has no parameter \['comparison'\]"):
        make_rule("ac", comparison=Comparison())
