"""Push-T benchmark: the env wrapper (DP's observation, replay determinism, BID's perturbations), the expert and
the resumable demonstration recorder."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from eval_libero.benchmarks.noise import ChunkNoise
from eval_libero.benchmarks.pusht.demos import record, shard_name
from eval_libero.benchmarks.pusht.env import (
    DP_BLOCK_KEYPOINTS,
    GOAL_POSE,
    Perturbation,
    PushTEnv,
    block_keypoints,
    derive_dp_block_keypoints,
    dp_initial_state,
)

DEMO_SEEDS = (100001, 100002)


def test_keypoints_are_dps_derivation() -> None:
    np.testing.assert_allclose(derive_dp_block_keypoints(), DP_BLOCK_KEYPOINTS, atol=1e-6)


def test_observation_layout() -> None:
    env = PushTEnv()
    obs = env.reset(100000)
    assert obs.shape == (20,) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[:18], block_keypoints(env.block_pose).reshape(-1), rtol=0, atol=1e-4)
    np.testing.assert_array_equal(obs[18:], env.agent_pos.astype(np.float32))
    state = dp_initial_state(100000)
    np.testing.assert_array_equal(env.agent_pos, state[:2])  # DP's seeded draw, agent untouched by the reset step
    assert env.block_pose[2] == pytest.approx(state[4])
    assert env.max_steps == 300 and 0.0 <= env.coverage <= 1.0
    goal = PushTEnv()
    goal.reset(0)
    goal._env.block.angle = GOAL_POSE[2]
    goal._env.block.position = tuple(GOAL_POSE[:2])
    assert goal._env._get_coverage() == pytest.approx(1.0)
    img = env.render(96)
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8


def test_replay_is_bit_identical() -> None:
    rng = np.random.default_rng(3)
    actions = rng.uniform(80, 430, size=(60, 2))
    runs = []
    for _ in range(2):
        env = PushTEnv()
        obs = [env.reset(100007)]
        cov = []
        for a in actions:
            o, c, done = env.step(a)
            obs.append(o)
            cov.append(c)
            assert not done or env.success
            if done:
                break
        runs.append((np.array(obs), np.array(cov)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert np.ptp(runs[0][1]) > 0  # the block was actually pushed


def _block_pixels_centroid(img: np.ndarray) -> np.ndarray:
    colours = np.array([[142, 163, 183], [119, 136, 153]])  # the T's fill and outline (LightSlateGray)
    mask = (np.abs(img[:, :, None, :].astype(int) - colours).max(-1) <= 2).any(-1)
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), rows.mean()])


def test_move_perturbation_drifts_block_by_level_per_control_step() -> None:
    seed = next(s for s in range(100) if np.hypot(*(dp_initial_state(s)[:2] - dp_initial_state(s)[2:4])) > 230)
    level = 2.0
    env = PushTEnv(perturbation="move:2")
    assert env.max_steps == 400 and Perturbation.parse("move:2") == env.perturbation
    still = PushTEnv()
    env.reset(seed)
    still.reset(seed)
    start, img0 = env.block_pose, env.render(512)
    for k in range(1, 11):
        _, cov, _ = env.step(env.agent_pos)  # the agent holds still, far from the block
        still.step(still.agent_pos)
        np.testing.assert_allclose(env.block_pose - start, [level * k, level * k, 0.0], atol=1e-9)
        assert cov == pytest.approx(_coverage(env.block_pose), abs=1e-9)  # the coverage of the drifted pose
    np.testing.assert_allclose(still.block_pose, start, atol=1e-9)  # without the perturbation nothing moves
    # towards the image's bottom-right corner; pymunk draws the shapes as of the last physics step, so the picture
    # lags the state by one drift (9 of the 10 drifts are drawn)
    shift = _block_pixels_centroid(env.render(512)) - _block_pixels_centroid(img0)
    np.testing.assert_allclose(shift, [9 * level, 9 * level], atol=1.0)


def _coverage(pose: np.ndarray) -> float:
    """Coverage from the pose alone (shapely on the T's two rectangles), independent of pymunk's state."""
    import shapely.geometry as sg

    rects = ([(-60, 0), (60, 0), (60, 30), (-60, 30)], [(-15, 30), (15, 30), (15, 120), (-15, 120)])

    def poly(p: np.ndarray) -> sg.MultiPolygon:
        return sg.MultiPolygon([sg.Polygon(block_keypoints(p, np.array(r, dtype=float))) for r in rects])

    goal = poly(GOAL_POSE)
    return poly(pose).intersection(goal).area / goal.area


def test_chunk_noise() -> None:
    rng = np.random.default_rng(0)
    chunk = np.cumsum(rng.normal(0, 5, size=(16, 2)), axis=0) + 256
    assert np.all(ChunkNoise(0.0)(chunk, rng) == 0)
    with pytest.raises(ValueError, match="action noise is sgac-eval's --noise"):
        PushTEnv("noise:1")

    # first draw: BID's formula, σ · sign · U[0.5, 1.5) · diff, accumulated; last entry extrapolated
    gen = ChunkNoise(1.5)
    noise = gen(chunk, np.random.default_rng(7))
    ref = np.random.default_rng(7)
    mag = ref.random(2) + 0.5
    sign = ref.choice(np.array([-1.0, 1.0]), size=2)
    step = 1.5 * sign * mag * np.diff(chunk, axis=0)
    assert noise.shape == (16, 2)
    np.testing.assert_allclose(noise[:-1], np.cumsum(step, axis=0))
    np.testing.assert_allclose(noise[-1], noise[-2] + step[-1])

    # mixing: for identical chunks the step noise is an AR(1) with coefficient ρ
    line = np.stack([np.arange(8.0), np.zeros(8)], axis=1)
    for rho, lo, hi in ((0.9, 0.8, 0.97), (0.0, -0.1, 0.1)):
        gen = ChunkNoise(1.0, rho)
        draws = np.array([gen(line, rng)[0, 0] for _ in range(3000)])
        corr = np.corrcoef(draws[:-1], draws[1:])[0, 1]
        assert lo < corr < hi, (rho, corr)
    gen.reset()
    assert gen._previous is None

    assert PushTEnv("move:1").max_steps == 400 and PushTEnv().max_steps == 300  # BID's limit under move


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pusht_demos")
    record(out, episodes=len(DEMO_SEEDS), first_seed=DEMO_SEEDS[0], log=io.StringIO())
    return out


def test_expert_solves_two_seeds(demos: Path) -> None:
    manifest = json.loads((demos / "manifest.json").read_text())
    assert [e["seed"] for e in manifest["episodes"]] == list(DEMO_SEEDS)
    for e in manifest["episodes"]:
        assert e["kept"] and e["final_coverage"] >= 0.95 and e["length"] < 300
    assert manifest["summary"]["kept"] == 2 and manifest["summary"]["success_rate"] == 1.0


def test_shard_format_and_replay(demos: Path) -> None:
    with np.load(demos / "shards" / shard_name(DEMO_SEEDS[0])) as z:
        data = {k: z[k] for k in z.files}
    t = len(data["action"])
    assert data["obs"].shape == (t, 20) and data["action"].shape == (t, 2) and data["coverage"].shape == (t,)
    assert data["block_pose"].shape == (t, 3) and data["agent_pos"].shape == (t, 2)
    assert all(data[k].dtype == np.float32 for k in ("obs", "action", "coverage", "block_pose", "agent_pos"))
    assert int(data["seed"]) == DEMO_SEEDS[0] and str(data["expert_version"])
    assert np.all((data["block_pose"][:, 2] >= 0) & (data["block_pose"][:, 2] < 2 * math.pi))
    env = PushTEnv()
    env.reset(DEMO_SEEDS[0])
    obs, cov = [], []
    for action in data["action"]:
        obs.append(env.observation())
        cov.append(env.step(action).coverage)
    np.testing.assert_array_equal(np.array(cov, dtype=np.float32), data["coverage"])
    np.testing.assert_array_equal(np.array(obs), data["obs"])
    np.testing.assert_array_equal(env.observation(), data["final_obs"])
    assert env.success and not np.any(data["coverage"][:-1] >= 0.95)


def test_recorder_resumes_without_rewriting(demos: Path) -> None:
    files = [demos / "manifest.json", *sorted((demos / "shards").iterdir())]
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in files}
    record(demos, episodes=len(DEMO_SEEDS), first_seed=DEMO_SEEDS[0], log=io.StringIO())
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in files} == before
    assert sorted((demos / "shards").iterdir()) == files[1:]
