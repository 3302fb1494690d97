"""Camera demonstrations by replay (:mod:`eval_libero.training.camera_demos`): a low-dim expert episode replayed
with cameras reproduces its recording bit for bit, lands in LeRobot's LIBERO layout with exactly what LeRobot's
LIBERO eval hands a policy, resumes shard by shard, and refuses a replay that diverges."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from eval_libero.training.recorder import record_demos

    root = tmp_path_factory.mktemp("camera_demos") / "lowdim"
    summary = record_demos(root, tasks=[1], episodes=1, sampled=True, speed_range=(0.5, 1.5))
    assert summary.kept == 1
    return root


def test_replay_renders_the_recorded_episode_in_lerobots_libero_layout_and_resumes(source: Path,
                                                                                   tmp_path: Path) -> None:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eval_libero.sim.render import FAST, LOWPOLY
    from eval_libero.training.camera_demos import REPO_ID, VIDEO_ENCODER, render_demos, source_episodes
    from eval_libero.training.train_camera_policy import CameraFrames

    (episode,) = source_episodes(source)
    assert episode.task == 1 and episode.state.shape == (len(episode.action), 9)
    out = tmp_path / "camera"
    assert render_demos(source, out, size=32, speed_range=(0.5, 1.5), max_shards=0) is None, "nothing rendered yet"
    assert render_demos(source, out, size=32, speed_range=(0.5, 1.5), tasks=[0]) is None, "task 1 is another's"
    assert json.loads((out / "manifest.json").read_text())["shards"] == {}
    summary = render_demos(source, out, size=32, speed_range=(0.5, 1.5))
    assert summary is not None and summary.episodes == 1 and summary.rendered_shards == 1
    assert summary.frames == len(episode.action)
    again = render_demos(source, out, size=32, speed_range=(0.5, 1.5))
    assert again is not None and again.rendered_shards == 0, "a rerun renders nothing"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["settings"]["render"] == LOWPOLY.to_dict()
    assert list(manifest["shards"]) == ["task1_part00"] and manifest["shards"]["task1_part00"]["placements"] == {"0": 0}
    with pytest.raises(ValueError, match="manifest.json was written with"):
        render_demos(source, out, size=32, render=FAST, speed_range=(0.5, 1.5))

    assert manifest["settings"]["storage"] == {"video": VIDEO_ENCODER}

    data = LeRobotDataset(REPO_ID, root=summary.dataset, video_backend="pyav")
    assert data.num_episodes == 1 and data.num_frames == len(episode.action)
    assert set(data.meta.camera_keys) == {"observation.images.image", "observation.images.image2"}
    assert set(data.meta.video_keys) == set(data.meta.camera_keys), "the cameras are stored as video by default"
    first = data[0]
    assert first["observation.images.image"].shape == (3, 32, 32) and first["observation.state"].shape == (8,)
    assert np.allclose(first["action"].numpy(), episode.action[0])
    assert np.array_equal(first["observation.environment_state"].numpy(), episode.environment_state[0])
    assert first["task"].startswith("pick up the black bowl")
    assert np.allclose(first["observation.state"][:3].numpy(), episode.state[0, :3]), "eef position is shared"
    assert float(first["observation.images.image"].std()) > 0.02, "the scene is drawn"

    # the lossless PNG storage renders the same frames; the video decodes to them within the codec's error, in order
    png = render_demos(source, tmp_path / "png", size=32, speed_range=(0.5, 1.5), storage="png")
    assert png is not None and not LeRobotDataset(REPO_ID, root=png.dataset, video_backend="pyav").meta.video_keys
    exact, coded = (CameraFrames.load([folder], chunk=4) for folder in (png.dataset, summary.dataset))
    assert torch.equal(exact.state, coded.state) and torch.equal(exact.tasks, coded.tasks)
    for key, image in exact.images.items():
        assert coded.images[key].shape == image.shape == (len(episode.action), 3, 32, 32)
        mse = (coded.images[key].double() - image.double()).pow(2).mean(dim=(1, 2, 3))
        assert float((10 * torch.log10(255.0**2 / mse.clamp_min(1e-9))).min()) > 28.0, key
    with pytest.raises(ValueError, match="--storage must be one of"):
        render_demos(source, tmp_path / "bad", size=32, storage="jpeg")


def test_several_sources_are_one_recording_numbered_on(source: Path, tmp_path: Path) -> None:
    """Datasets recorded separately (one per task) replay as one: episodes numbered on from folder to folder."""
    from eval_libero.training.camera_demos import render_demos
    from eval_libero.training.recorder import record_demos

    other = tmp_path / "task0"
    assert record_demos(other, tasks=[0], episodes=1, sampled=True, speed_range=(0.5, 1.5)).kept == 1
    out = tmp_path / "camera"
    summary = render_demos([source, other], out, size=32, speed_range=(0.5, 1.5), tasks=[0])
    assert summary is None, "task 1's shard is left"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["settings"]["source"] == [str(source.resolve()), str(other.resolve())]
    assert manifest["shards"] == {"task0_part00": {**manifest["shards"]["task0_part00"], "placements": {"1": 0}}}


def test_a_replay_that_diverges_from_its_recording_is_refused_with_the_frame(source: Path, tmp_path: Path) -> None:
    from eval_libero.sim.render import LOWPOLY
    from eval_libero.training.camera_demos import _replay_shard, render_demos, source_episodes

    (episode,) = source_episodes(source)
    action = episode.action.copy()
    action[2, 0] = -action[2, 0] + 0.5
    tampered = dataclasses.replace(episode, action=action)
    with pytest.raises(RuntimeError, match="diverged from its recording at frame 3"):
        _replay_shard(tmp_path / "t", [tampered], {1: 0}, 32, LOWPOLY, 0, (0.5, 1.5))
    with pytest.raises(RuntimeError, match="at frame 1: was --speed-range"):  # a standing plate: the scene differs
        _replay_shard(tmp_path / "u", [episode], {1: 0}, 32, LOWPOLY, 0, None)
    with pytest.raises(RuntimeError, match=r"matches none of placements 0\.\.1: were --seed"):  # other placements
        _replay_shard(tmp_path / "x", [episode], {1: 0}, 32, LOWPOLY, 7, (0.5, 1.5), gap=2)
    with pytest.raises(ValueError, match="--size must be an int >= 16"):
        render_demos(source, tmp_path / "v", size=8)
    with pytest.raises(ValueError, match="is not a LeRobotDataset"):
        render_demos(tmp_path, tmp_path / "w")


def test_a_task_whose_placements_carry_over_between_resets_replays_from_a_fresh_process(tmp_path: Path) -> None:
    """Task 4's sampled scene depends on the resets before it (placement 1 from a fresh env is another scene), so
    a shard that starts past the recording's first placement is matched after resetting the earlier placements."""
    from eval_libero.sim.env import LiberoSpatialEnv
    from eval_libero.sim.render import LOWPOLY
    from eval_libero.training.camera_demos import _lowdim, _replay_shard, _reset_to, render_demos, source_episodes
    from eval_libero.training.recorder import record_demos

    root = tmp_path / "lowdim"
    assert record_demos(root, tasks=[4], episodes=2, sampled=True, speed_range=(0.5, 1.5)).kept == 2
    episodes = source_episodes(root)
    env = LiberoSpatialEnv(4, "lowdim", max_steps=10)
    try:
        _reset_to(env, 0, (0.5, 1.5), 1)
        fresh = _lowdim(env)["observation.environment_state"]
    finally:
        env.close()
    assert not np.array_equal(fresh, episodes[1].environment_state[0]), "placement 1 differs from a fresh env"
    summary = render_demos(root, tmp_path / "camera", size=32, speed_range=(0.5, 1.5), shard_size=1)
    assert summary is not None and summary.episodes == 2 and summary.rendered_shards == 2
    manifest = json.loads((tmp_path / "camera" / "manifest.json").read_text())
    assert manifest["shards"]["task4_part01"]["placements"] == {str(episodes[1].index): 1}
    assert manifest["shards"]["task4_part01"]["warm"] is True and "warm" not in manifest["shards"]["task4_part00"]
    # a shard after a warmed one resets the earlier placements at once, without trying a fresh env first
    placements, warmed = _replay_shard(tmp_path / "again", episodes[1:], {4: 1}, 32, LOWPOLY, 0, (0.5, 1.5), warm=True)
    assert placements == {episodes[1].index: 1} and warmed
