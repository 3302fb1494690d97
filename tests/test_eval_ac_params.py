"""AC's ``stats`` (raw | checkpoint) and ``chunk`` (null | N) method parameters of ``ac`` / ``sg+ac``.

A tiny random DiffusionPolicy checkpoint (real LeRobot classes, H = 16, n_action_steps = 8, so it returns its
full predicted future of 15 actions) saved with distinct per-dimension action statistics.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from eval_libero.cli import main
from eval_libero.methods import PAPER_AC_PARAMS, method_spec
from eval_libero.policies import LeRobotSource, ScriptedSource, action_stats_of
from eval_libero.run.arms import build_method
from eval_libero.run.planning import EnvSettings, plan_episodes
from eval_libero.run.records import RESULTS_FILE, read_results
from eval_libero.run.runner import run_episodes
from eval_libero.sim.tasks import ACTION_DIM, ENV_STATE_DIM, STATE_DIM

ACTION_MIN = -torch.arange(1.0, ACTION_DIM + 1)  # -1 ... -7
ACTION_MAX = torch.arange(2.0, ACTION_DIM + 2)  # 2 ... 8
_VOLATILE = ("wall_s", "latency_p50_ms", "latency_p95_ms", "traceback", "setup", "platform", "attempt")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lerobot.policies.factory import make_pre_post_processors

    from sgac_vla.testing.lerobot_policies import make_tiny_diffusion

    policy = make_tiny_diffusion(state_dim=STATE_DIM, env_state_dim=ENV_STATE_DIM, action_dim=ACTION_DIM,
                                 horizon=16, n_action_steps=8, num_inference_steps=3)
    stats: dict[str, dict[str, torch.Tensor]] = {
        key: {"mean": torch.zeros(dim), "std": torch.ones(dim), "min": -torch.ones(dim), "max": torch.ones(dim)}
        for key, dim in (("observation.state", STATE_DIM), ("observation.environment_state", ENV_STATE_DIM))
    }
    stats["action"] = {"mean": torch.zeros(ACTION_DIM), "std": torch.ones(ACTION_DIM),
                       "min": ACTION_MIN, "max": ACTION_MAX}  # the DiffusionPolicy normalises actions MIN_MAX
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    folder = tmp_path_factory.mktemp("ckpt")
    for part in (policy, pre, post):
        part.save_pretrained(folder)
    return folder


def _obs() -> dict[str, Any]:
    return {"observation.state": np.zeros(STATE_DIM, np.float32),
            "observation.environment_state": np.zeros(ENV_STATE_DIM, np.float32), "task": "t"}


def _comparable(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {r["key"]: {k: v for k, v in r.items() if k not in _VOLATILE} for r in records}


def test_at_their_defaults_the_params_leave_specs_labels_and_keys_as_before() -> None:
    for name, before in (
        ("ac", 'ac{"blend": 0.5, "metric": "cos", "period": 2, "tau": -1.0}'),  # the shipped rule
        ("sg+ac", 'sg+ac{"blend": 0.5, "delta_t": 1, "metric": "cos", "negative": "past", "period": 2, "tau": -1.0, '
                  '"w": 1.0}'),
    ):
        plain, explicit = method_spec(name), method_spec(name, {"stats": "raw", "chunk": None})
        assert plain == explicit and plain.label == before
        assert "stats" not in plain.params and "chunk" not in plain.params  # records carry what they did
        [a], [b] = plan_episodes([plain], [1.0], [0], 1, [0]), plan_episodes([explicit], [1.0], [0], 1, [0])
        assert a.key == b.key
    normalized = method_spec("ac", {"stats": "checkpoint", "chunk": 8, "tau": 0.97, "blend": None, "period": 1})
    assert normalized.params == {"tau": 0.97, "metric": "cos", "stats": "checkpoint", "chunk": 8}
    assert normalized.label == 'ac{"chunk": 8, "metric": "cos", "stats": "checkpoint", "tau": 0.97}'
    # the paper's AC (configs/paper_ac.yaml) is the paper-era record key: its quiet values stay out of the label
    assert method_spec("ac", PAPER_AC_PARAMS).label == 'ac{"metric": "cos", "tau": 0.97}'
    assert method_spec("sg+ac", PAPER_AC_PARAMS).label == (
        'sg+ac{"delta_t": 1, "metric": "cos", "negative": "past", "tau": 0.97, "w": 1.0}')
    rule = method_spec("ac", PAPER_AC_PARAMS).config().executor.rule()  # left out of params is not the default
    assert (rule.tau, rule.blend, rule.period) == (0.97, None, 1)


def test_sg_w_schedule_reaches_the_guidance_and_stays_out_of_the_label_at_constant() -> None:
    assert method_spec("sg", {"w_schedule": "constant"}) == method_spec("sg")
    assert "w_schedule" not in method_spec("sg+ac").params, "records before the schedule keep their keys"
    early = method_spec("sg", {"w": 0.5, "w_schedule": "early"})
    assert early.label == 'sg{"delta_t": 1, "executor": "cl", "negative": "past", "w": 0.5, "w_schedule": "early"}'
    assert early.config().guidance.options == {"schedule": "early"}
    world = method_spec("sg+ac", {"w_schedule": "decay", "keys": ["observation.environment_state"]})
    assert world.config().guidance.options == {"keys": ("observation.environment_state",), "schedule": "decay"}
    assert "w_schedule" not in method_spec("ag").params
    assert method_spec("ag", {"w_schedule": "late"}).config().guidance.options == {"schedule": "late"}
    with pytest.raises(ValueError, match="methods.sg.w_schedule: schedule must be one of constant, early"):
        method_spec("sg", {"w_schedule": "cosine"})
    with pytest.raises(ValueError, match="activation steering .* has none"):
        method_spec("sg", {"w_schedule": "late", "kind": "activation", "layers": [-1]})


def test_default_params_give_the_same_record_as_before(tmp_path: Path) -> None:
    source, settings = ScriptedSource(), EnvSettings(max_steps=4)
    specs = [method_spec("ac"), method_spec("ac", {"stats": "raw", "chunk": None})]
    first = run_episodes(plan_episodes(specs[:1], [0.0], [0], 1, [3]), source, tmp_path / "a", settings=settings,
                         progress=False)
    second = run_episodes(plan_episodes(specs[1:], [0.0], [0], 1, [3]), source, tmp_path / "b", settings=settings,
                          progress=False)
    assert first[0]["error"] is None and first[0]["params"] == {"tau": -1.0, "metric": "cos", "blend": 0.5, "period": 2}
    assert _comparable(first) == _comparable(second)


def test_action_stats_follow_the_postprocessors_normalisation_mode() -> None:
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.processor import UnnormalizerProcessorStep

    features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}
    values = {"mean": [1.0, 2.0], "std": [3.0, 4.0], "min": [-1.0, -2.0], "max": [5.0, 6.0],
              "q01": [-0.5, -1.5], "q99": [4.5, 5.5]}

    def stats(mode: NormalizationMode) -> Any:
        step = UnnormalizerProcessorStep(features=features, norm_map={FeatureType.ACTION: mode},
                                         stats={"action": values})
        return action_stats_of(type("Pipeline", (), {"steps": [step]})())

    zscore, minmax, quantiles = (stats(m) for m in (NormalizationMode.MEAN_STD, NormalizationMode.MIN_MAX,
                                                     NormalizationMode.QUANTILES))
    assert zscore.mean.tolist() == [1.0, 2.0] and zscore.std.tolist() == [3.0, 4.0] and zscore.min is None
    assert minmax.min.tolist() == [-1.0, -2.0] and minmax.max.tolist() == [5.0, 6.0] and minmax.mean is None
    assert quantiles.min.tolist() == [-0.5, -1.5] and quantiles.max.tolist() == [4.5, 5.5]
    assert stats(NormalizationMode.IDENTITY) is None
    assert action_stats_of(None) is None


@pytest.mark.slow
def test_stats_checkpoint_gives_ac_the_checkpoints_action_stats(checkpoint: Path) -> None:
    source = LeRobotSource(str(checkpoint), device="cpu")
    before = source.action_stats()  # read before any episode, from the saved postprocessor alone
    assert before is not None and before.mean is None
    assert torch.equal(before.min, ACTION_MIN) and torch.equal(before.max, ACTION_MAX)
    policy = source.bind(None)  # type: ignore[arg-type]
    for name in ("ac", "sg+ac"):
        run = build_method(method_spec(name, {"stats": "checkpoint"}), policy)
        try:
            stats = run.executor.stats
            assert stats is not None and torch.equal(stats.min, ACTION_MIN) and torch.equal(stats.max, ACTION_MAX)
        finally:
            run.remove()
    assert build_method(method_spec("ac"), policy).executor.stats is None  # raw: env units, as before


@pytest.mark.slow
def test_chunk_8_makes_ac_see_the_first_8_actions_of_each_chunk(checkpoint: Path) -> None:
    policy = LeRobotSource(str(checkpoint), device="cpu").bind(None)  # type: ignore[arg-type]
    policy.reset()
    policy.observe(_obs())
    torch.manual_seed(0)
    full = policy(_obs())
    assert tuple(full.shape) == (1, 15, ACTION_DIM)  # the full predicted future: H − n_obs_steps + 1
    for name in ("ac", "sg+ac"):
        run = build_method(method_spec(name, {"chunk": 8}), policy)
        try:
            seen: list[torch.Tensor] = []
            inner = run.executor.policy
            trim = run.executor.rule.trim  # what AC uses of each chunk

            def spy(obs, inner=inner, seen=seen, trim=trim):
                seen.append(trim(inner(obs)))
                return seen[-1]

            run.executor.policy = spy
            torch.manual_seed(0)
            run.step(_obs())
            assert [tuple(c.shape) for c in seen] == [(1, 8, ACTION_DIM)] and run.executor.horizon == 8
            if name == "ac":  # unguided: the same draw, cut to its first 8 actions
                assert torch.equal(seen[0], full[:, :8])
        finally:
            run.remove()


@pytest.mark.slow
def test_serial_and_batched_runs_honour_stats_and_chunk(checkpoint: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import eval_libero.run.loop as loop
    from eval_libero.run.loop import run_loop

    built: list[Any] = []
    original = loop.arm_driver
    monkeypatch.setattr(loop, "arm_driver", lambda *a, **kw: built.append(original(*a, **kw)) or built[-1])
    source, settings = LeRobotSource(str(checkpoint), device="cpu"), EnvSettings(max_steps=5)
    specs = [method_spec("ac", {"stats": "checkpoint"}), method_spec("ac", {"chunk": 8}),
             method_spec("sg+ac", {"stats": "checkpoint", "chunk": 8})]
    episodes = plan_episodes(specs, [0.0], [0], 1, [7])
    serial = run_episodes(episodes, source, tmp_path / "serial", settings=settings, progress=False)
    batched = list(run_loop(episodes, source, settings, n=1))
    assert all(r["error"] is None for r in serial + batched), [r.get("traceback") for r in serial + batched]
    assert _comparable(batched) == _comparable(serial)
    by_params = {(e.rule.stats is not None, e.rule.chunk) for e in built}
    assert by_params == {(True, None), (False, 8), (True, 8)}
    assert all(e.horizon == (e.rule.chunk or 15) for e in built)


def test_a_sweep_over_stats_groups_the_default_records_apart_and_plots_them(tmp_path: Path) -> None:
    from eval_libero.reporting.summary import plot_sweeps, sweep_points

    records = [
        {"key": str(i), "method": "ac", "params": params, "P": 1.0, "success": ok, "error": None}
        for i, (params, ok) in enumerate([
            ({"tau": 0.97}, True), ({"tau": 0.97}, False), ({"tau": 0.97, "stats": "checkpoint"}, True),
        ])
    ]
    assert sweep_points(records, "ac", "stats") == {1.0: [(None, 1, 2), ("checkpoint", 1, 1)]}  # None: raw
    assert plot_sweeps(records, [("ac", "stats")], tmp_path / "sweeps.png").stat().st_size > 1000


def test_bad_values_and_a_policy_without_stats_are_refused_naming_the_key(tmp_path: Path, capsys) -> None:
    argv = ["--policy", "scripted", "--methods", "ac", "--P", "0", "--tasks", "0", "--episodes", "1",
            "--out", str(tmp_path / "run"), "--no-progress"]
    config = tmp_path / "bad.yaml"
    for text, sweep, message in (
        ("methods: {ac: {stats: normalised}}\n", [], "methods.ac.stats must be one of raw, checkpoint"),
        ("{}\n", ["--sweep", "sg+ac.chunk=0"], "methods.sg+ac.chunk must be an int >= 1 or null, got 0"),
        ("{}\n", ["--sweep", "ac.chunk=8.5"], "methods.ac.chunk must be an int >= 1 or null, got 8.5"),
        ("{}\n", ["--sweep", "ac.stats=raw,checkpoint"], "methods.ac.stats: checkpoint needs the action "
                                                          "normalisation statistics of a LeRobot checkpoint"),
        ("{}\n", ["--sweep", "ac.chunk=17"], "methods.ac: chunk=17 must lie in [1, H=16]"),  # the scripted H
    ):
        config.write_text(text)
        with pytest.raises(SystemExit) as info:
            main([*argv, "--config", str(config), *sweep])
        assert info.value.code == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / RESULTS_FILE).exists()  # nothing ran


@pytest.mark.slow
def test_sweeps_over_stats_and_chunk_run_through_sgac_eval(checkpoint: Path, tmp_path: Path, capsys) -> None:
    config = tmp_path / "short.yaml"
    config.write_text("env: {max_steps: 4}\n")
    argv = ["--policy", str(checkpoint), "--device", "cpu", "--methods", "ac", "--P", "0", "--tasks", "0",
            "--episodes", "1", "--config", str(config), "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "stats"), "--sweep", "ac.stats=raw,checkpoint"]) == 0
    params = sorted((r["params"] for r in read_results(tmp_path / "stats" / RESULTS_FILE)), key=len)
    shipped = {"tau": -1.0, "metric": "cos", "blend": 0.5, "period": 2}
    assert params == [shipped, {**shipped, "stats": "checkpoint"}]
    assert (tmp_path / "stats" / "sweeps.png").stat().st_size > 1000  # raw / checkpoint on a categorical axis
    assert main([*argv, "--out", str(tmp_path / "chunk"), "--sweep", "sg+ac.chunk=8", "--sweep", "ac.chunk=8"]) == 0
    records = read_results(tmp_path / "chunk" / RESULTS_FILE)
    assert sorted(r["method"] for r in records) == ["ac", "sg+ac"]  # ac swept in place, sg+ac added
    assert all(r["error"] is None and r["params"]["chunk"] == 8 for r in records)
    assert (tmp_path / "chunk" / "sweeps.png").stat().st_size > 1000
    with pytest.raises(SystemExit) as info:
        main([*argv, "--out", str(tmp_path / "long"), "--sweep", "ac.chunk=16"])
    assert info.value.code == 2 and "methods.ac: chunk=16 must lie in [1, H=15]" in capsys.readouterr().err
