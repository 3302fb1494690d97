"""The built-in camera policy: LeRobot's SmolVLA built from scratch with a tokenizer made here, trained by
LeRobot's own pieces on camera demonstrations, resumable bit for bit."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from eval_libero.training.camera_policy import CameraPolicySizes, instruction_words
from eval_libero.training.train_camera_policy import CameraTrainSettings, object_positions

TINY = CameraPolicySizes(text_width=32, text_depth=2, vision_width=16, vision_depth=1, patch_size=4, image_size=16,
                         chunk_size=4, n_action_steps=2, num_steps=2)


def _camera_dataset(root: Path) -> Path:
    """Two short episodes (tasks 0 and 3) in the camera-demo layout, with random images and vectors."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eval_libero.sim.env import task_language
    from eval_libero.training.camera_demos import REPO_ID, camera_features

    dataset = LeRobotDataset.create(repo_id=REPO_ID, fps=20, features=camera_features(16), root=root,
                                    robot_type="panda", use_videos=False)
    rng = np.random.default_rng(0)
    for task, length in ((0, 9), (3, 7)):
        for _ in range(length):
            env = rng.normal(size=45).astype(np.float32)
            env[-10:] = 0.0
            env[-10 + task] = 1.0
            dataset.add_frame({
                "observation.images.image": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                "observation.images.image2": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                "observation.state": rng.normal(size=8).astype(np.float32),
                "observation.environment_state": env,
                "action": rng.uniform(-1, 1, 7).astype(np.float32),
                "task": task_language(task),
            })
        dataset.save_episode()
    dataset.finalize()
    return root


def test_the_tokenizer_made_here_knows_every_instruction_word_and_sizes_are_checked(tmp_path: Path) -> None:
    from transformers import AutoTokenizer

    from eval_libero.sim.env import task_language
    from eval_libero.training.camera_policy import write_vlm

    words = instruction_words()
    assert "ramekin" in words and "between" in words and words == sorted(set(words))
    tokenizer = AutoTokenizer.from_pretrained(write_vlm(tmp_path / "vlm", words, TINY))
    for task in range(10):
        ids = tokenizer(task_language(task))["input_ids"]
        assert tokenizer.unk_token_id not in ids, f"task {task} has a word outside the vocabulary"
    assert tokenizer("pick up the spoon")["input_ids"][-1] == tokenizer.unk_token_id
    with pytest.raises(ValueError, match="sizes.image_size .* multiple of 2 × sizes.patch_size"):
        CameraPolicySizes(image_size=60, patch_size=8)
    with pytest.raises(ValueError, match="sizes.n_action_steps"):
        CameraPolicySizes(chunk_size=4, n_action_steps=8)
    env = np.arange(90, dtype=np.float32).reshape(2, 45)
    assert object_positions(env)[0].tolist() == [0, 1, 2, 7, 8, 9, 14, 15, 16, 21, 22, 23, 28, 29, 30]


@pytest.mark.slow
def test_training_writes_a_smolvla_checkpoint_that_acts_and_resumes_bit_for_bit(tmp_path: Path) -> None:
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from safetensors.torch import load_file

    from eval_libero.sim.render import LOWPOLY
    from eval_libero.training.train_camera_policy import train_camera_policy

    data = _camera_dataset(tmp_path / "data")
    (tmp_path / "manifest.json").write_text(json.dumps({"settings": {"render": LOWPOLY.to_dict(), "size": 16}}))
    settings = CameraTrainSettings(steps=4, batch_size=4, warmup_steps=0, device="cpu", log_every=2, save_every=4,
                                   snapshot_every=2, sizes=TINY)
    result = train_camera_policy([data], tmp_path / "ckpt", settings)
    assert result.steps_done == 4 and len(result.loss_curve) == 2 and np.isfinite(result.final_loss)
    assert sorted(p.name for p in (tmp_path / "ckpt" / "snapshots").iterdir()) == ["step_000002", "step_000004"]
    assert (tmp_path / "ckpt" / "snapshots" / "step_000002" / "vlm" / "config.json").is_file(), "snapshots load alone"

    policy = SmolVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert policy.config.vlm_model_name == str((tmp_path / "ckpt" / "vlm").resolve())
    assert policy.config.input_features["observation.state"].shape == (23,)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(tmp_path / "ckpt"))
    obs = {"observation.images.image": torch.rand(1, 3, 16, 16), "observation.images.image2": torch.rand(1, 3, 16, 16),
           "observation.state": torch.randn(1, 23), "task": ["pick up the black bowl on the stove and place it on the "
                                                             "plate"]}
    with torch.no_grad():
        action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 7) and torch.isfinite(action).all()

    # moved elsewhere (the training folder gone), the harness loads it from its own vlm/ folder
    import shutil

    from eval_libero.policies import LeRobotSource

    moved = tmp_path / "elsewhere" / "camera"
    shutil.copytree(tmp_path / "ckpt", moved, ignore=shutil.ignore_patterns("snapshots", "training_state.pt"))
    shutil.move(tmp_path / "ckpt", tmp_path / "gone")
    source = LeRobotSource(str(moved), device="cpu")
    assert source.convention == "lerobot_objects" and source.obs_mode == "camera" and source.n_action_steps() == 2
    # evaluated as it was trained (the demos' size and render) where the config leaves env.* null
    from eval_libero.cli import env_choice

    assert source.env_defaults() == {"image_size": 16, "render": "lowpoly"}
    assert json.loads((tmp_path / "gone" / "snapshots" / "step_000002" / "sgac_env.json").read_text())["render"] == \
        "lowpoly", "the weak snapshot carries it too"
    assert env_choice({"image_size": None, "render": None}, source) == (16, "lowpoly")
    assert env_choice({"image_size": 32, "render": "parity"}, source) == (32, "parity"), "the config wins"
    loaded, pre2, post2 = source.load()
    assert loaded.config.vlm_model_name == str((moved / "vlm").resolve())
    with torch.no_grad():
        assert post2(loaded.select_action(pre2(obs))).shape == (1, 7)
    shutil.move(tmp_path / "gone", tmp_path / "ckpt")

    # shipped as a built-in folder: the checkpoint's files byte for byte, its vlm/ and env defaults, an early
    # snapshot as weak/; never the resumable state or the snapshots
    from eval_libero.policies import files_sha256
    from eval_libero.training.ship import ship_checkpoint

    shipped = ship_checkpoint(tmp_path / "ckpt", tmp_path / "assets" / "camera_policy",
                              weak=tmp_path / "ckpt" / "snapshots" / "step_000002")
    folder = tmp_path / "assets" / "camera_policy"
    assert not (folder / "training_state.pt").exists() and not (folder / "snapshots").exists()
    assert {"config.json", "model.safetensors", "sgac_env.json", "train_log.json", "vlm/config.json",
            "weak/model.safetensors", "weak/vlm/config.json"} <= set(shipped.files)
    # LeRobot 0.7's tokenizer step saves its tokenizer beside the processor: it ships too, or loading refuses
    assert {"tokenizer/tokenizer_config.json", "weak/tokenizer/tokenizer_config.json"} <= set(shipped.files)
    assert shipped.bytes == sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    ship_source = LeRobotSource(str(folder), device="cpu")
    assert ship_source.weak_checkpoint() == str(folder / "weak") and ship_source.env_defaults() == source.env_defaults()
    assert files_sha256(str(folder)) == files_sha256(str(moved)), "the same checkpoint, wherever it lies"
    weak_model, weak_pre, weak_post = LeRobotSource(str(folder / "weak"), device="cpu").load()
    with torch.no_grad():
        assert weak_post(weak_model.select_action(weak_pre(obs))).shape == (1, 7)
    with pytest.raises(ValueError, match="exists; pass --replace"):
        ship_checkpoint(tmp_path / "ckpt", folder)
    with pytest.raises(ValueError, match=r"--max-mb: the shipped folder would be .* MB"):
        ship_checkpoint(tmp_path / "ckpt", tmp_path / "small", max_bytes=1000)
    assert not (tmp_path / "small").exists(), "refused before anything is written"
    with pytest.raises(ValueError, match="not a LeRobot checkpoint"):
        ship_checkpoint(tmp_path / "data", tmp_path / "other")

    stopped = train_camera_policy([data], tmp_path / "ckpt2", replace(settings, save_every=2, time_limit_min=1e-9))
    assert stopped.stopped_early and stopped.steps_done == 2
    resumed = train_camera_policy([data], tmp_path / "ckpt2", replace(settings, save_every=2), resume=True)
    assert resumed.steps_done == 4
    unbroken, continued = (load_file(tmp_path / d / "model.safetensors") for d in ("ckpt", "ckpt2"))
    assert unbroken.keys() == continued.keys() and all(torch.equal(unbroken[k], continued[k]) for k in unbroken)
    log = json.loads((tmp_path / "ckpt2" / "train_log.json").read_text())
    assert [(s["from_step"], s["device"], s["threads"]) for s in log["segments"]] == [(0, "cpu", 1), (2, "cpu", 1)]
    assert all(s["hardware"] for s in log["segments"]), "each stretch of steps names the hardware it ran on"
    # the time limit, threads and device may change between resumes; anything else is refused
    assert train_camera_policy([data], tmp_path / "ckpt2", replace(settings, save_every=2, threads=2),
                               resume=True).steps_done == 4
    with pytest.raises(ValueError, match="other settings"):
        train_camera_policy([data], tmp_path / "ckpt2", replace(settings, lr=1e-3), resume=True)
    bad = tmp_path / "bad"
    shutil.copytree(moved, bad)
    (bad / "sgac_env.json").write_text(json.dumps({"image_size": 16, "render": "glossy"}))
    with pytest.raises(ValueError, match=r"bad/sgac_env.json: render must be one of parity, fast, lowpoly"):
        LeRobotSource(str(bad), device="cpu").env_defaults()
    (bad / "sgac_env.json").write_text(json.dumps({"image_size": 16, "size": 3}))
    with pytest.raises(ValueError, match="unknown key 'size'"):
        LeRobotSource(str(bad), device="cpu").env_defaults()
    with pytest.raises(ValueError, match="images are 16 px but sizes.image_size is 32"):
        train_camera_policy([data], tmp_path / "ckpt3", replace(settings, sizes=replace(TINY, image_size=32)))
