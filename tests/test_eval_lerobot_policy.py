"""A LeRobot checkpoint directory as ``--policy``: a tiny DiffusionPolicy, unguided and self-guided."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from eval_libero.cli import main
from eval_libero.run.records import RESULTS_FILE, read_results
from eval_libero.sim.tasks import ACTION_DIM, ENV_STATE_DIM, STATE_DIM


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A randomly initialised low-dim DiffusionPolicy saved with its processors, like a trained one."""
    from lerobot.policies.factory import make_pre_post_processors

    from sgac_vla.testing.lerobot_policies import make_tiny_diffusion

    policy = make_tiny_diffusion(
        state_dim=STATE_DIM, env_state_dim=ENV_STATE_DIM, action_dim=ACTION_DIM, horizon=16, n_action_steps=8,
        num_inference_steps=3,
    )
    stats = {
        key: {"mean": torch.zeros(dim), "std": torch.ones(dim), "min": -torch.ones(dim), "max": torch.ones(dim)}
        for key, dim in (
            ("observation.state", STATE_DIM), ("observation.environment_state", ENV_STATE_DIM),
            ("action", ACTION_DIM),
        )
    }
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    folder = tmp_path_factory.mktemp("ckpt")
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


@pytest.mark.slow
def test_checkpoint_policy_runs_plain_and_self_guided(checkpoint: Path, tmp_path: Path) -> None:
    config = tmp_path / "short.yaml"
    config.write_text("env: {max_steps: 6}\n")
    out = tmp_path / "run"
    argv = ["--policy", str(checkpoint), "--methods", "cl", "sg", "sg+ac", "ol", "--P", "0", "--tasks", "0"]
    assert main([*argv, "--episodes", "1", "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    records = {r["method"]: r for r in read_results(out / RESULTS_FILE)}
    assert set(records) == {"cl", "sg", "sg+ac", "ol"}  # two guided methods in a row
    for record in records.values():
        assert record["error"] is None, record.get("traceback")
        assert record["steps"] == 6
    assert records["cl"]["model_calls"] == 6 and records["ol"]["model_calls"] == 1


@pytest.mark.slow
def test_bid_and_autoguidance_use_a_weak_checkpoint(checkpoint: Path, tmp_path: Path) -> None:
    import numpy as np

    from eval_libero.methods import method_spec
    from eval_libero.policies import LeRobotSource
    from eval_libero.run.arms import build_method

    policy = LeRobotSource(str(checkpoint), device="cpu").bind(None)  # type: ignore[arg-type]
    obs = {
        "observation.state": np.zeros(STATE_DIM, np.float32),
        "observation.environment_state": np.zeros(ENV_STATE_DIM, np.float32),
        "task": "t",
    }
    policy.reset()
    policy.observe(obs)
    run = build_method(method_spec("bid", {"num_samples": 4, "num_modes": 2, "weak_checkpoint": str(checkpoint)}),
                       policy)
    assert run.executor.weak is not None
    # the full predicted future: horizon − n_obs_steps + 1 actions
    chunk = 16 - policy.model.config.n_obs_steps + 1
    assert tuple(run.executor.weak(obs).shape) == (1, 4, chunk, ACTION_DIM)
    assert tuple(policy.sample(obs, 3).shape) == (1, 3, chunk, ACTION_DIM)
    assert tuple(run.executor.step(obs).shape) == (1, ACTION_DIM)
    assert build_method(method_spec("bid", {"num_samples": 4, "num_modes": 2}), policy).executor.weak is None

    config = tmp_path / "weak.yaml"
    config.write_text(
        f"env: {{max_steps: 4}}\nmethods: {{bid: {{num_samples: 4, num_modes: 2, weak_checkpoint: '{checkpoint}'}}, "
        f"ag: {{weak_checkpoint: '{checkpoint}'}}}}\n"
    )
    out = tmp_path / "run"
    argv = ["--policy", str(checkpoint), "--methods", "bid", "ag", "--P", "0", "--tasks", "0", "--episodes", "1"]
    assert main([*argv, "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    records = {r["method"]: r for r in read_results(out / RESULTS_FILE)}
    assert set(records) == {"bid", "ag"}
    assert all(r["error"] is None and r["steps"] == 4 for r in records.values()), records


def test_a_weak_checkpoint_that_is_not_a_checkpoint_is_named(tmp_path: Path) -> None:
    from eval_libero.methods import method_spec

    with pytest.raises(ValueError, match="methods.bid.weak_checkpoint '/no/such/dir' is not a LeRobot checkpoint"):
        method_spec("bid", {"weak_checkpoint": "/no/such/dir"})


def test_a_checkpoint_shipping_its_weak_model_runs_bid_and_ag_with_no_flag(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from eval_libero.policies import LeRobotSource

    # without a weak checkpoint, ag is refused before any episode (exit 2, naming the key)
    argv = ["--methods", "bid", "ag", "--P", "0", "--tasks", "0", "--episodes", "1", "--no-progress"]
    config = tmp_path / "short.yaml"
    config.write_text("env: {max_steps: 3}\nmethods: {bid: {num_samples: 3, num_modes: 2}}\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["--policy", str(checkpoint), *argv, "--config", str(config), "--out", str(tmp_path / "no_weak")])
    assert exit_info.value.code == 2
    assert "methods.ag.weak_checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "no_weak" / RESULTS_FILE).exists()

    shipped = tmp_path / "shipped"
    shutil.copytree(checkpoint, shipped)
    shutil.copytree(checkpoint, shipped / "weak")
    source = LeRobotSource(str(shipped), device="cpu")
    assert source.weak_checkpoint() == str(shipped / "weak")
    assert "weak_sha256" in source.identity() and "weak_sha256" not in LeRobotSource(str(checkpoint)).identity()
    out = tmp_path / "run"
    assert main(["--policy", str(shipped), *argv, "--config", str(config), "--out", str(out)]) == 0
    records = {r["method"]: r for r in read_results(out / RESULTS_FILE)}
    assert set(records) == {"bid", "ag"}
    assert all(r["error"] is None and r["steps"] == 3 and r["params"]["weak_checkpoint"] is None
               for r in records.values()), records


def test_batched_workers_use_the_shipped_weak_model_for_bid_and_ag(
    checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--envs-per-worker N > 1 resolves the weak checkpoint as the serial runner does (param, else ``weak/``)."""
    import shutil

    from eval_libero.run import loop as batched

    shipped = tmp_path / "shipped"
    shutil.copytree(checkpoint, shipped)
    shutil.copytree(checkpoint, shipped / "weak")
    loaded: list[str] = []
    real = batched.load_weak_model
    monkeypatch.setattr(batched, "load_weak_model", lambda path: loaded.append(path) or real(path))
    config = tmp_path / "short.yaml"
    config.write_text("env: {max_steps: 3}\nmethods: {bid: {num_samples: 3, num_modes: 2}}\n")
    out = tmp_path / "run"
    argv = ["--policy", str(shipped), "--methods", "bid", "ag", "--P", "0", "--tasks", "0", "--episodes", "2",
            "--envs-per-worker", "2", "--no-progress", "--config", str(config), "--out", str(out)]
    assert main(argv) == 0
    records = read_results(out / RESULTS_FILE)
    assert sorted(r["method"] for r in records) == ["ag", "ag", "bid", "bid"]
    assert all(r["error"] is None and r["steps"] == 3 for r in records), records
    assert set(loaded) == {str(shipped / "weak")}  # one load per path, used by bid's rows and by ag's wave
