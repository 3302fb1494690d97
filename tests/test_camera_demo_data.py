"""The camera demonstrations kept in the repository (``data/camera_demos_v1``) are what their manifest says: every
finished shard is a LeRobot dataset stored as video with the manifest's episode and frame counts, nothing else lies
in ``shards/``, and the settings are the camera policy's (64 px, lowpoly, the moving expert's speed range)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eval_libero.sim.render import LOWPOLY
from eval_libero.training.camera_demos import VIDEO_ENCODER
from eval_libero.training.camera_policy import IMAGE_KEYS

DATA = Path(__file__).resolve().parents[1] / "data" / "camera_demos_v1"


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((DATA / "manifest.json").read_text(encoding="utf-8"))


def test_the_settings_are_the_camera_policys(manifest: dict) -> None:
    settings = manifest["settings"]
    assert settings["size"] == 64 and settings["render"] == LOWPOLY.to_dict()
    assert settings["speed_range"] == [0.0, 2.0] and settings["seed"] == 0 and settings["shard_size"] == 5
    assert settings["storage"] == {"video": VIDEO_ENCODER}


def test_every_shard_is_a_video_dataset_with_the_manifests_counts(manifest: dict) -> None:
    folders = {p.name for p in (DATA / "shards").iterdir()}
    assert folders == set(manifest["shards"]), "shards/ holds exactly the manifest's shards"
    for name, entry in manifest["shards"].items():
        info = json.loads((DATA / "shards" / name / "meta" / "info.json").read_text(encoding="utf-8"))
        assert info["total_frames"] == entry["frames"] and info["total_episodes"] == len(entry["placements"]), name
        assert name.startswith(f"task{entry['task']}_part")
        for key in IMAGE_KEYS:
            assert info["features"][key]["dtype"] == "video", (name, key)
            videos = list((DATA / "shards" / name / "videos" / key).rglob("*.mp4"))
            assert len(videos) == 1 and videos[0].stat().st_size > 0, (name, key)
