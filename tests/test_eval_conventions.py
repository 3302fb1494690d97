"""Observation conventions: detection from a checkpoint's features, and parity with LeRobot's / OFT's pipelines."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from eval_libero.sim.conventions import (
    CONVENTION_DEFAULTS,
    check_features,
    detect_convention,
)

LEROBOT_LIBERO = {
    "observation.images.image": {"type": "VISUAL", "shape": [3, 256, 256]},
    "observation.images.image2": {"type": "VISUAL", "shape": [3, 256, 256]},
    "observation.state": {"type": "STATE", "shape": [8]},
}
HARNESS_LOWDIM = {
    "observation.state": {"type": "STATE", "shape": [9]},
    "observation.environment_state": {"type": "ENV", "shape": [45]},
}


def test_detection_reads_the_feature_layout() -> None:
    assert detect_convention(LEROBOT_LIBERO) == "lerobot"
    assert detect_convention(HARNESS_LOWDIM) == "lowdim"
    assert detect_convention({"observation.state": {"shape": [8]}}) == "lerobot"  # state-only LeRobot LIBERO
    camera = {"observation.images.agentview": {"shape": [3, 128, 128]}, "observation.state": {"shape": [9]}}
    assert detect_convention(camera) == "lowdim"
    # a checkpoint with other camera names is detected through the rename map (env key -> policy key)
    renamed = {"observation.images.base_0_rgb": {"shape": [3, 224, 224]}, "observation.state": {"shape": [8]}}
    rename = {"observation.images.image": "observation.images.base_0_rgb"}
    assert detect_convention(renamed, rename) == "lerobot"
    objects = {**LEROBOT_LIBERO, "observation.state": {"type": "STATE", "shape": [23]}}
    assert detect_convention(objects) == "lerobot_objects", "LeRobot's images and a 23-d state: poses appended"
    check_features(objects, "lerobot_objects")
    with pytest.raises(ValueError, match=r"shape \[23\].*provides \[8\].*lerobot_objects: 23-d state"):
        check_features(objects, "lerobot")
    assert CONVENTION_DEFAULTS["lerobot"].max_steps == 280 and CONVENTION_DEFAULTS["oft"].max_steps == 220
    assert CONVENTION_DEFAULTS["lerobot"].render_size == 360 and CONVENTION_DEFAULTS["oft"].render_size == 256


def test_a_feature_the_convention_lacks_is_named() -> None:
    check_features(LEROBOT_LIBERO, "lerobot")
    check_features(HARNESS_LOWDIM, "lowdim")
    with pytest.raises(ValueError, match=r"'observation.images.image'.*'lowdim' observation convention"):
        check_features(LEROBOT_LIBERO, "lowdim", where="ckpt")
    with pytest.raises(ValueError, match=r"expects 'observation.state' of shape \[9\].*provides \[8\]"):
        check_features(HARNESS_LOWDIM | {"observation.images.image": {"shape": [3, 8, 8]}}, "lerobot")
    renamed = {"observation.images.cam": {"shape": [3, 8, 8]}, "observation.state": {"shape": [8]}}
    with pytest.raises(ValueError, match="policy.rename_map"):
        check_features(renamed, "lerobot")
    check_features(renamed, "lerobot", {"observation.images.image": "observation.images.cam"})
    with pytest.raises(ValueError, match="py:module:factory"):
        check_features(LEROBOT_LIBERO, "oft")


def _lerobot_vector_env(task: int, init: int, size: int, wait: int):
    """LeRobot's own LIBERO env, built as ``lerobot-eval`` builds it (``make_task_env`` → ``LocalVectorEnv``).

    LeRobot's ``get_task_init_states`` reads ``<task>.pruned_init`` (or a converted ``.npy`` beside it), a file
    libero-pro ships as NumPy ``.npz``: so the env is built without init states and then given the suite's (the same
    50 states, loaded by LIBERO's own ``get_task_init_states``) and the wait-step count, after which LeRobot's
    ``reset`` runs its usual path (hard reset, seed, ``set_init_state``, the no-op wait steps).
    """
    from lerobot.envs.configs import LiberoEnvConfig
    from lerobot.envs.factory import make_task_env

    from eval_libero.sim.tasks import _suite

    config = LiberoEnvConfig(
        task="libero_spatial", task_ids=[task], observation_height=size, observation_width=size, init_states=False
    )
    vec = make_task_env(config, "libero_spatial", task, n_envs=1)
    (env,) = vec._envs  # LocalVectorEnv builds its env to describe it
    env.init_states = True
    env._init_states = np.asarray(_suite().get_task_init_states(task))
    env.init_state_id = init
    env.num_steps_wait = wait
    return vec


def _lerobot_policy_input(vec, observation) -> dict:
    """What ``lerobot-eval``'s ``rollout`` hands the policy preprocessor (same calls, same order)."""
    from lerobot.envs.configs import LiberoEnvConfig
    from lerobot.envs.utils import prepare_canonical_observation

    assert vec.metadata["canonical_observations"], "LeRobot's sim envs return observations with LeRobot keys"
    env_pre, _ = LiberoEnvConfig(task="libero_spatial").get_env_processors()
    obs = prepare_canonical_observation(observation)
    obs["task"] = list(vec.call("task_description"))
    return env_pre(obs)


def _assert_same(ours: dict, theirs: dict) -> None:
    assert set(ours) == set(theirs)
    for key, value in theirs.items():
        if isinstance(value, torch.Tensor):
            assert ours[key].dtype == value.dtype and ours[key].shape == value.shape, key
            assert torch.equal(ours[key], value), key
        else:
            assert ours[key] == value, key


@pytest.mark.slow
def test_lerobot_convention_is_lerobots_env_plus_processor() -> None:
    from eval_libero.sim.env import LiberoSpatialEnv

    size, wait, init, seed = 48, 2, 3, 11
    vec = _lerobot_vector_env(0, init, size, wait)
    env = LiberoSpatialEnv(0, "camera", image_size=size, num_wait_steps=wait, convention="lerobot")
    try:
        theirs_raw, _ = vec.reset(seed=[seed])
        ours = env.reset(init, seed=seed)
        theirs = _lerobot_policy_input(vec, theirs_raw)
        _assert_same(ours, theirs)
        assert ours["observation.images.image"].shape == (1, 3, size, size)
        assert ours["observation.state"].shape == (1, 8)
        image = ours["observation.images.image"]
        assert image.dtype == torch.float32 and float(image.min()) >= 0.0 and float(image.max()) <= 1.0
        # the 180° rotation: LeRobot's pixels are LIBERO's raw render, flipped in H and W by the processor
        raw = torch.from_numpy(env.raw_obs["agentview_image"].copy()).permute(2, 0, 1).float() / 255
        assert torch.equal(image[0], torch.flip(raw, dims=[1, 2]))
        for action in ([0.3, 0.0, -0.2, 0.0, 0.1, 0.0, -1.0], [0.0, -0.4, 0.2, 0.05, 0.0, 0.0, 1.0]):
            theirs_raw, _, _, _, _ = vec.step(np.asarray([action], dtype=np.float32))
            ours = env.step(np.asarray(action, dtype=np.float32)).obs
            _assert_same(ours, _lerobot_policy_input(vec, theirs_raw))
    finally:
        env.close()
        vec.close()


def test_lerobot_objects_is_lerobots_state_followed_by_the_object_positions() -> None:
    from eval_libero.sim.conventions import LeRobotObservation
    from eval_libero.sim.env import LiberoSpatialEnv
    from eval_libero.sim.tasks import OBJECT_NAMES

    with LiberoSpatialEnv(2, "camera", image_size=16, num_wait_steps=1, convention="lerobot_objects") as env:
        ours = env.reset(0, seed=0)
        plain = LeRobotObservation(2, env._env, 16)(env.raw_obs)
        assert ours["observation.state"].shape == (1, 23) and ours["observation.state"].dtype == torch.float32
        assert torch.equal(ours["observation.state"][:, :8], plain["observation.state"])
        positions = np.concatenate([env.raw_obs[f"{name}_pos"] for name in OBJECT_NAMES]).astype(np.float32)
        assert np.array_equal(ours["observation.state"][0, 8:].numpy(), positions)
        assert torch.equal(ours["observation.images.image"], plain["observation.images.image"])


@pytest.mark.slow
def test_oft_convention_is_ofts_prepare_observation() -> None:
    from eval_libero.sim.env import LiberoSpatialEnv

    env = LiberoSpatialEnv(0, "camera", image_size=32, num_wait_steps=1, convention="oft")
    try:
        obs = env.reset(0, seed=7)
        assert env.image_size == 32 and env.max_steps == 220
        raw = env.raw_obs
        assert set(obs) == {"full_image", "wrist_image", "state", "task", "task_index"}
        np.testing.assert_array_equal(obs["full_image"], raw["agentview_image"][::-1, ::-1])
        np.testing.assert_array_equal(obs["wrist_image"], raw["robot0_eye_in_hand_image"][::-1, ::-1])
        assert obs["full_image"].dtype == np.uint8 and obs["full_image"].shape == (32, 32, 3)
        # OFT: eef pos, quat2axisangle(quat) (angle·axis from the xyzw quaternion), gripper qpos
        x, y, z, w = raw["robot0_eef_quat"]
        angle = 2 * np.arccos(np.clip(w, -1, 1))
        axis = np.array([x, y, z]) / np.sqrt(1 - min(w * w, 1.0))
        expected = np.concatenate([raw["robot0_eef_pos"], axis * angle, raw["robot0_gripper_qpos"]])
        np.testing.assert_allclose(obs["state"], expected, rtol=1e-12, atol=1e-12)
        assert obs["task"] == env.language
        # LeRobot's state is the same composition (float32): the two conventions agree on it
        from lerobot.sim.integrations.libero import canonical_observation

        robot = {"eef": {"pos": raw["robot0_eef_pos"], "quat": raw["robot0_eef_quat"]},
                 "gripper": {"qpos": raw["robot0_gripper_qpos"]}}
        lerobot_state = canonical_observation({"robot_state": robot})["observation.state"]
        assert lerobot_state.dtype == np.float32 and lerobot_state.shape == (8,)
        np.testing.assert_allclose(obs["state"], lerobot_state, atol=1e-5)
    finally:
        env.close()


def test_conventions_that_render_need_camera_mode() -> None:
    from eval_libero.sim.env import LiberoSpatialEnv

    with pytest.raises(ValueError, match="'lerobot' observation convention renders both cameras"):
        LiberoSpatialEnv(0, "lowdim", convention="lerobot")
    with pytest.raises(ValueError, match="convention must be one of lowdim, lerobot, lerobot_objects, oft"):
        LiberoSpatialEnv(0, "camera", convention="openvla")  # type: ignore[arg-type]


def test_a_renamed_checkpoint_reads_lerobots_keys_through_its_rename_step(tmp_path) -> None:
    """policy.rename_map (env key -> policy key) reaches the checkpoint's own rename step, as lerobot-eval's does."""
    from vla_checkpoints import build_libero_checkpoint, offline_hub_cache, write_hub_cache

    from eval_libero.policies import LeRobotSource

    cache = write_hub_cache(tmp_path / "hub")
    keys = ("observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb")
    checkpoint = build_libero_checkpoint("smolvla", tmp_path / "ckpt", cache, image_keys=keys)
    rename = {"observation.images.image": keys[0], "observation.images.image2": keys[1]}
    with pytest.raises(ValueError, match="base_0_rgb.*policy.rename_map"):
        LeRobotSource(str(checkpoint), device="cpu")
    source = LeRobotSource(str(checkpoint), device="cpu", rename_map=rename)
    assert source.convention == "lerobot" and source.obs_mode == "camera" and source.n_action_steps() == 5
    assert source.identity()["rename_map"] == rename
    obs = {
        "observation.images.image": torch.rand(1, 3, 40, 40),
        "observation.images.image2": torch.rand(1, 3, 40, 40),
        "observation.state": torch.zeros(1, 8),
        "task": ["pick up the black bowl"],
    }
    with offline_hub_cache(cache):
        policy = source.bind_shared(None, source.load_shared())  # type: ignore[arg-type]
    policy.reset()
    policy.observe(obs)
    batch = policy._batch
    assert set(keys) <= set(batch) and "observation.images.image" not in batch
    assert batch["observation.language.tokens"].dtype == torch.int64  # the tokenizer step's output is kept
    assert "observation.language.attention_mask" in batch
    assert tuple(policy(obs).shape) == (1, 10, 7)

    # self-guidance on the same policy: the recorded past (s_{t-1}) carries the tokens too
    from eval_libero.methods import method_spec
    from eval_libero.run.arms import build_method

    run = build_method(method_spec("sg"), policy)
    try:
        run.reset()
        policy.reset()
        for _ in range(2):
            assert tuple(run.step(obs).shape) == (1, 7)
        past = run.guidance.history.frame(1)
        assert {"observation.language.tokens", "observation.language.attention_mask", keys[0]} <= set(past)
    finally:
        run.remove()


def test_activation_kind_is_a_method_parameter_and_default_labels_do_not_change() -> None:
    from eval_libero.methods import method_spec

    plain = method_spec("sg")
    assert plain.params["kind"] == "auto" and plain.params["layers"] is None
    assert "kind" not in plain.label and "layers" not in plain.label  # results recorded before keep their keys
    steer = method_spec("sg+ac", {"kind": "activation", "layers": [-2, -1]})
    assert '"kind": "activation"' in steer.label and steer.config().guidance.layers == (-2, -1)
    assert steer.config().guidance.kind == "activation"
    with pytest.raises(ValueError, match="activation"):
        method_spec("sg", {"kind": "activation"})  # steering needs its layers
    assert method_spec("ol").params["h"] == 8 and method_spec("ol", n_action_steps=5).params["h"] == 5
    assert method_spec("ol", {"h": 3}, n_action_steps=5).params["h"] == 3


def test_config_keys_of_the_conventions_are_checked(tmp_path) -> None:
    from eval_libero.config import load_config

    good = tmp_path / "good.yaml"
    good.write_text("policy: {convention: lerobot, rename_map: {observation.images.image: observation.images.cam}}\n")
    config = load_config(good)
    assert config["policy"]["rename_map"] == {"observation.images.image": "observation.images.cam"}
    assert config["env"]["max_steps"] is None and config["env"]["image_size"] is None  # the convention's defaults
    bad = tmp_path / "bad.yaml"
    bad.write_text("policy: {convention: openvla}\n")
    with pytest.raises(ValueError, match="bad.yaml: policy.convention must be one of"):
        load_config(bad)
    bad.write_text("policy: {rename_map: {observation.images.image: 3}}\n")
    with pytest.raises(ValueError, match="policy.rename_map must be a mapping of environment key to policy key"):
        load_config(bad)


SEEN_BY_THE_OFT_PROBE: list[dict] = []


class _OFTProbe:
    """A plugin policy that records what it is handed and holds still (gripper open)."""

    horizon = 8

    def __call__(self, obs: dict) -> np.ndarray:
        SEEN_BY_THE_OFT_PROBE.append({k: (np.shape(v), getattr(v, "dtype", type(v))) for k, v in obs.items()})
        chunk = np.zeros((1, self.horizon, 7), dtype=np.float32)
        chunk[..., -1] = -1.0
        return chunk


def make_oft_probe() -> _OFTProbe:
    return _OFTProbe()


make_oft_probe.convention = "oft"  # type: ignore[attr-defined]


@pytest.mark.slow
def test_a_plugin_declaring_oft_gets_ofts_inputs_through_sgac_eval(tmp_path) -> None:
    from eval_libero.cli import main
    from eval_libero.run.records import RESULTS_FILE, read_results

    SEEN_BY_THE_OFT_PROBE.clear()
    config = tmp_path / "oft.yaml"
    config.write_text("env: {max_steps: 2, num_wait_steps: 1}\n")  # image size: the oft default
    out = tmp_path / "run"
    argv = ["--policy", "py:test_eval_conventions:make_oft_probe", "--methods", "ol", "--P", "2", "--tasks", "0"]
    assert main([*argv, "--episodes", "1", "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    (record,) = read_results(out / RESULTS_FILE)
    assert record["error"] is None and record["steps"] == 2 and record["params"]["h"] == 8
    seen = SEEN_BY_THE_OFT_PROBE[0]
    assert set(seen) == {"full_image", "wrist_image", "state", "task", "task_index"}
    assert seen["full_image"] == ((256, 256, 3), np.dtype(np.uint8)) and seen["state"][0] == (8,)
    setup = json.loads((out / "run_config.json").read_text())["settings"]
    assert setup["convention"] == "oft" and setup["image_size"] == 256
