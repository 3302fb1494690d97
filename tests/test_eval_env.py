"""LIBERO-Spatial env of the harness: offline build, observations, and the moving plate's per-step motion."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.libero_config import prepare_libero
from eval_libero.sim.moving_target import CONTROL_PERIOD_S, Bounds, MovingTarget, heading_from_seed
from eval_libero.sim.tasks import ENV_STATE_DIM, NOOP_ACTION, STATE_DIM, check_task


@pytest.fixture(scope="module")
def env() -> LiberoSpatialEnv:
    environment = LiberoSpatialEnv(0)
    yield environment
    environment.close()


def _plate_xy(env: LiberoSpatialEnv) -> np.ndarray:
    return np.array(env.raw_obs["plate_1_pos"][:2])


def test_config_is_written_where_the_harness_says(tmp_path) -> None:
    folder = prepare_libero(tmp_path / "cfg")
    text = (folder / "config.yaml").read_text()
    assert os.environ["LIBERO_CONFIG_PATH"] == str(folder)
    for key in ("bddl_files", "init_states", "assets"):
        assert key in text
    prepare_libero()  # back to the default folder for the other tests


def test_env_builds_offline_and_observes(env: LiberoSpatialEnv) -> None:
    obs = env.reset(0, seed=1)
    assert obs["observation.state"].shape == (STATE_DIM,)
    assert obs["observation.environment_state"].shape == (ENV_STATE_DIM,)
    assert obs["observation.environment_state"][-10:].tolist() == [1.0] + [0.0] * 9
    assert obs["task"].startswith("pick up the black bowl")
    assert env.steps == 0 and env.num_init_states == 50
    result = env.step(NOOP_ACTION)
    assert env.steps == 1 and not result.success and not result.done


@pytest.mark.parametrize("level", [2.0, 5.0])
def test_plate_moves_P_dt_per_step_within_1mm(env: LiberoSpatialEnv, level: float) -> None:
    # +y from the plate's start is free table in task 0 (towards the bowl the plate would push it)
    target = MovingTarget(level, heading=math.pi / 2)
    env.reset(1, seed=3, target=target)
    expected = level * CONTROL_PERIOD_S / 100.0  # cm/s -> m per control step
    before = _plate_xy(env)
    for _ in range(12):
        env.step(NOOP_ACTION)
        after = _plate_xy(env)
        assert abs(np.linalg.norm(after - before) - expected) < 1e-3
        before = after
    assert np.linalg.norm(target.displacement) == pytest.approx(12 * expected, abs=1e-6)


def test_static_plate_at_P0(env: LiberoSpatialEnv) -> None:
    env.reset(2, seed=0, target=MovingTarget(0.0, heading=0.0))
    before = _plate_xy(env)
    for _ in range(5):
        env.step(NOOP_ACTION)
    assert np.linalg.norm(_plate_xy(env) - before) < 1e-4


def test_plate_stays_inside_bounds(env: LiberoSpatialEnv) -> None:
    bounds = Bounds()
    target = MovingTarget(200.0, heading=math.pi / 4)  # 10 cm per step: reaches the edges at once
    env.reset(0, seed=0, target=target)
    for _ in range(8):
        env.step(NOOP_ACTION)
        x, y = _plate_xy(env)
        assert bounds.x_min - 2e-3 <= x <= bounds.x_max + 2e-3
        assert bounds.y_min - 2e-3 <= y <= bounds.y_max + 2e-3


def test_grasp_start_waits_for_the_bowl(env: LiberoSpatialEnv) -> None:
    target = MovingTarget(5.0, heading=0.0, start="grasp")
    env.reset(0, seed=0, target=target)
    before = _plate_xy(env)
    for _ in range(5):
        env.step(NOOP_ACTION)
    assert not target.moving
    assert np.linalg.norm(_plate_xy(env) - before) < 1e-4


def test_save_restore_is_exact(env: LiberoSpatialEnv) -> None:
    env.reset(0, seed=0)
    snapshot = env.save_state()
    action = np.array([0.5, 0.2, -0.3, 0.0, 0.0, 0.1, 1.0])
    first = [env.step(action).obs["observation.state"] for _ in range(5)]
    env.restore_state(snapshot)
    second = [env.step(action).obs["observation.state"] for _ in range(5)]
    np.testing.assert_array_equal(np.stack(first), np.stack(second))


@pytest.mark.parametrize("bad", [-1, 10, 2.5, True])
def test_bad_task_index_is_named(bad) -> None:
    with pytest.raises(ValueError, match=str(bad)):
        check_task(bad)


@pytest.mark.parametrize("bad", [-1.0, math.inf, math.nan])
def test_bad_plate_speed_is_named(bad: float) -> None:
    with pytest.raises(ValueError, match="plate speed"):
        MovingTarget(bad, heading=0.0)


def test_heading_is_a_function_of_the_seed() -> None:
    assert heading_from_seed(11) == heading_from_seed(11)
    assert heading_from_seed(11) != heading_from_seed(12)
    assert 0 <= heading_from_seed(5) < 2 * math.pi
