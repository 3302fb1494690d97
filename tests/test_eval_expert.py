"""The scripted expert solves LIBERO-Spatial (static and moving plate), and its demos make a LeRobotDataset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.expert import ScriptedExpert
from eval_libero.sim.moving_target import MovingTarget


def _solve(task: int, init: int, target: MovingTarget | None) -> tuple[bool, int]:
    with LiberoSpatialEnv(task) as env:
        expert = ScriptedExpert(env)
        env.reset(init, seed=init, target=target)
        expert.reset()
        while True:
            result = env.step(expert.act())
            if result.done:
                return result.success, env.steps


@pytest.mark.slow
def test_expert_follows_a_moving_plate() -> None:
    target = MovingTarget(3.0, heading=np.pi / 2)
    success, _ = _solve(1, 0, target)
    assert success
    assert np.linalg.norm(target.displacement) > 0.01  # the plate really moved before the bowl met it


def test_expert_actions_are_bounded_and_phases_start_at_approach() -> None:
    with LiberoSpatialEnv(2) as env:
        expert = ScriptedExpert(env, plan_grasps=False)
        env.reset(0, seed=0)
        expert.reset()
        assert expert.phase == "approach" and expert.attempts == 1
        assert expert.grasp_candidates(), "some rim point must be reachable"
        for _ in range(3):
            action = expert.act()
            assert action.shape == (7,) and np.all(np.abs(action) <= 1.0)
            env.step(action)


@pytest.mark.slow
def test_expert_solves_a_static_episode_and_the_recorder_writes_a_lerobot_dataset(tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eval_libero.training.recorder import record_demos

    summary = record_demos(tmp_path / "demos", tasks=[0], episodes=1)
    assert summary.kept == 1, "the recorder keeps successful episodes only: the expert must solve this one"
    assert 50 < summary.frames < 220
    dataset = LeRobotDataset("local/libero_spatial_expert", root=tmp_path / "demos")
    assert dataset.num_episodes == 1 and dataset.num_frames == summary.frames
    item = dataset[0]
    assert tuple(item["observation.state"].shape) == (9,)
    assert tuple(item["observation.environment_state"].shape) == (45,)
    assert tuple(item["action"].shape) == (7,)
    assert item["task"].startswith("pick up the black bowl")

    # the training command runs on it: EMA weights saved, a snapshot kept, and the checkpoint loads and acts
    from eval_libero.policies import LeRobotSource
    from eval_libero.training.train_default_policy import TrainSettings, train_default_policy

    settings = TrainSettings(
        steps=4, batch_size=4, warmup_steps=0, threads=1, device="cpu", log_every=2, save_every=4, snapshot_every=2
    )
    result = train_default_policy([tmp_path / "demos"], tmp_path / "ckpt", settings)
    assert result.steps_done == 4 and not result.stopped_early and len(result.loss_curve) == 2
    assert sorted(p.name for p in (tmp_path / "ckpt" / "snapshots").iterdir()) == ["step_000002", "step_000004"]
    policy, _, _ = LeRobotSource(str(tmp_path / "ckpt"), device="cpu").load()
    assert policy.config.n_action_steps == 15  # the harness reads the full predicted future (16 − 2 + 1)
    assert LeRobotSource(str(tmp_path / "ckpt"), full_chunk=False).load()[0].config.n_action_steps == 8

    # a run stopped by its time limit and resumed with --resume ends with the unbroken run's weights, bit for bit
    from dataclasses import replace

    from safetensors.torch import load_file

    stopped = train_default_policy(
        [tmp_path / "demos"], tmp_path / "ckpt2", replace(settings, save_every=2, time_limit_min=1e-9)
    )
    assert stopped.stopped_early and stopped.steps_done == 2
    resumed = train_default_policy(
        [tmp_path / "demos"], tmp_path / "ckpt2", replace(settings, save_every=2), resume=True
    )
    assert resumed.steps_done == 4 and not resumed.stopped_early
    unbroken, continued = (load_file(tmp_path / d / "model.safetensors") for d in ("ckpt", "ckpt2"))
    assert unbroken.keys() == continued.keys()
    assert all(torch.equal(unbroken[k], continued[k]) for k in unbroken)
    with pytest.raises(ValueError, match="other settings"):
        train_default_policy([tmp_path / "demos"], tmp_path / "ckpt2", replace(settings, lr=1e-3), resume=True)


@pytest.mark.slow
def test_sampled_placements_are_seeded_and_differ_from_the_fixed_init_states(tmp_path: Path) -> None:
    from eval_libero.sim.env import LiberoSpatialEnv
    from eval_libero.training.recorder import record_demos

    env = LiberoSpatialEnv(0)
    try:
        first = env.reset(None, seed=5)["observation.environment_state"]
        again = env.reset(None, seed=5)["observation.environment_state"]
        other = env.reset(None, seed=6)["observation.environment_state"]
        fixed = [env.reset(k, seed=5)["observation.environment_state"] for k in range(50)]
    finally:
        env.close()
    assert np.array_equal(first, again), "the same seed must give the same placements"
    assert not np.allclose(first, other)
    assert min(float(np.abs(first - f).max()) for f in fixed) > 1e-3, "a sampled scene must not be a fixed init state"
    summary = record_demos(tmp_path / "sampled", tasks=[1], episodes=1, sampled=True, first_init=60)
    assert summary.attempted == 1 and summary.kept == 1
    with pytest.raises(ValueError, match="episodes must be an int >= 1"):
        record_demos(tmp_path / "bad", tasks=[1], episodes=0, sampled=True)


def test_sampled_plate_speeds_are_seeded_cover_the_range_and_bad_ranges_are_refused(tmp_path: Path) -> None:
    from eval_libero.training.generate_demos import main as generate_main
    from eval_libero.training.recorder import check_speed_range, record_demos, sampled_speed

    speeds = [sampled_speed(seed, (0.0, 2.0)) for seed in range(400)]
    assert speeds == [sampled_speed(seed, (0.0, 2.0)) for seed in range(400)], "the same seed gives the same speed"
    assert min(speeds) >= 0.0 and max(speeds) <= 2.0 and min(speeds) < 0.1 and max(speeds) > 1.9
    assert sampled_speed(3, (1.0, 1.0)) == 1.0
    for bad in ((2.0, 1.0), (-1.0, 1.0), (0.0, float("nan")), (0.0,), (True, 2.0)):
        with pytest.raises(ValueError, match="speed_range must be"):
            check_speed_range(bad)
    with pytest.raises(ValueError, match="speed_range must be"):  # refused before a dataset folder is created
        record_demos(tmp_path / "d", tasks=[0], episodes=1, sampled=True, speed_range=(2.0, 1.0))
    assert not (tmp_path / "d").exists()
    with pytest.raises(SystemExit):
        generate_main(["--out", str(tmp_path / "g"), "--per-task", "1", "--sampled", "--speed-range", "3", "1"])
    assert not (tmp_path / "g").exists()
