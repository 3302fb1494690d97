"""The SGAC wrapper: a self-guided LeRobot policy driven by a chunk executor, inside LeRobot's own loops."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from lerobot_fixtures import tiny_policy
from torch import Tensor

from sgac_vla.diffusion.sgac_policy import SGACPolicy
from sgac_vla.executors import PAPER_AC, AdaptiveChunking, BidirectionalDecoding
from sgac_vla.testing.lerobot_policies import TOKEN_MASK_KEY, TOKENS_KEY, make_batch

PAPER = dict(PAPER_AC)
"""The paper's AC (a guided call every step), for the tests that count calls; the default queries every 2nd."""


@pytest.fixture
def pi0() -> Iterator[Any]:
    policy = tiny_policy("pi0")
    policy.reset()
    yield policy
    policy.reset()
    assert "predict_action_chunk" not in policy.__dict__, "a test left the policy guided"


@pytest.fixture
def dp() -> Iterator[Any]:
    policy = tiny_policy("dp_ddim")
    policy.reset()
    yield policy
    policy.reset()
    assert "predict_action_chunk" not in policy.__dict__, "a test left the policy guided"


def test_wrapper_exposes_the_lerobot_policy_surface(pi0: Any) -> None:
    sgac = SGACPolicy(pi0, w=1.0, executor_params=PAPER)  # a chunk every step
    try:
        assert isinstance(sgac, torch.nn.Module)
        assert sgac.config is pi0.config
        assert sgac.device == next(pi0.parameters()).device
        assert sgac.name == "pi0"
        assert isinstance(sgac.executor, AdaptiveChunking) and sgac.executor.tau == 0.97
        sgac.reset()
        batch = make_batch(pi0, 2, seed=1)
        assert sgac.select_action(dict(batch)).shape == (2, 6)
        assert sgac.predict_action_chunk(dict(batch)).shape == (2, 10, 6)
    finally:
        sgac.remove()


def test_w0_closed_loop_wrapper_executes_the_plain_policys_first_action(pi0: Any) -> None:
    observations = [make_batch(pi0, 2, seed=s) for s in range(4)]
    plain = []
    for i, obs in enumerate(observations):
        torch.manual_seed(i)
        plain.append(pi0.predict_action_chunk(dict(obs))[:, 0])
    sgac = SGACPolicy(pi0, w=0.0, executor="cl")
    try:
        sgac.reset()
        for i, obs in enumerate(observations):
            torch.manual_seed(i)
            assert torch.equal(sgac.select_action(dict(obs)), plain[i])
    finally:
        sgac.remove()


def test_wrapper_records_every_control_step_and_reset_isolates_episodes(pi0: Any) -> None:
    observations = [make_batch(pi0, 1, seed=s) for s in range(5)]
    sgac = SGACPolicy(pi0, w=1.0, executor="ol", executor_params={"h": 2})
    try:

        def run() -> Tensor:
            sgac.reset()
            actions = []
            for i, obs in enumerate(observations):
                torch.manual_seed(i)
                actions.append(sgac.select_action(dict(obs)))
            return torch.stack(actions)

        first = run()
        recorder = sgac.guidance.recorder  # type: ignore[attr-defined]
        assert recorder.calls == 5  # every step recorded, although the policy ran at steps 0, 2, 4 only
        assert [e.call for e in sgac.guidance.trace] == [1, 3, 5]
        assert torch.equal(run(), first)
    finally:
        sgac.remove()


@pytest.mark.parametrize("kind", ["pi0", "dp_ddim"])
def test_bid_executor_samples_n_chunks_per_row_in_one_call(kind: str) -> None:
    policy = tiny_policy(kind)
    policy.reset()
    sgac = SGACPolicy(
        policy, w=1.0, executor="bid", executor_params={"num_samples": 3, "h": 2, "num_modes": 1}
    )
    try:
        assert isinstance(sgac.executor, BidirectionalDecoding)
        sgac.reset()
        for step in range(3):
            action = sgac.select_action(dict(make_batch(policy, 2, seed=step)))
        assert action.shape == (2, policy.config.action_feature.shape[0])
        assert [e.rows for e in sgac.guidance.trace] == [6, 6]
        assert [e.path for e in sgac.guidance.trace] == ["unguided", "batched"]
    finally:
        sgac.remove()
        policy.reset()


def test_diffusion_wrapper_feeds_the_observation_window_every_step(dp: Any) -> None:
    observations = [make_batch(dp, 2, seed=s) for s in range(3)]
    sgac = SGACPolicy(dp, w=1.0, executor_params=PAPER)
    try:
        sgac.reset()
        for obs in observations:
            sgac.select_action(dict(obs))
        window = torch.stack(list(dp._queues["observation.state"]), dim=1)
        expected = torch.stack(
            [observations[1]["observation.state"], observations[2]["observation.state"]], 1
        )
        assert torch.equal(window, expected)
        assert [e.path for e in sgac.guidance.trace] == ["unguided", "batched", "batched"]
    finally:
        sgac.remove()


def test_unsupported_policy_is_rejected() -> None:
    with pytest.raises(TypeError, match="SGACPolicy supports"):
        SGACPolicy(torch.nn.Linear(2, 2))


def test_bad_weight_leaves_the_policy_unpatched(pi0: Any) -> None:
    with pytest.raises(ValueError, match="guidance weight"):
        SGACPolicy(pi0, w=-1.0)
    assert "select_action" not in pi0.__dict__


# ----------------------------------------------------------------------------------------- LeRobot's rollout
class ReachEnv(gym.Env):
    """A minimal gymnasium env with LeRobot's observation layout (``pixels`` dict + ``agent_pos``)."""

    metadata = {"render_fps": 10}
    task = "reach the target"
    task_description = "reach the target"

    def __init__(self) -> None:
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({"front": spaces.Box(0, 255, (32, 32, 3), dtype=np.uint8)}),
                "agent_pos": spaces.Box(-np.inf, np.inf, (6,), dtype=np.float64),
            }
        )
        self.action_space = spaces.Box(-np.inf, np.inf, (6,), dtype=np.float32)
        self._pos = np.zeros(6)

    def _observation(self) -> dict[str, Any]:
        image = np.full((32, 32, 3), int(abs(self._pos[0]) * 20) % 255, dtype=np.uint8)
        return {"pixels": {"front": image}, "agent_pos": self._pos.copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self._pos = self.np_random.normal(size=6)
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        self._pos = self._pos + 0.1 * np.asarray(action, dtype=np.float64)
        return self._observation(), -float(np.abs(self._pos).sum()), False, False, {"is_success": False}


class _Step:
    """A processor stand-in: LeRobot 0.7's eval rollout resets its processors with the policy."""

    def __init__(self, fn: Any) -> None:
        self.fn = fn

    def __call__(self, value: Any) -> Any:
        return self.fn(value)

    def reset(self) -> None:
        """Stateless."""


def test_wrapper_runs_inside_lerobots_eval_rollout(pi0: Any) -> None:
    from lerobot.scripts.lerobot_eval import rollout

    env = gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.TimeLimit(ReachEnv(), max_episode_steps=6) for _ in range(2)]
    )
    tokens = torch.randint(4, 100, (2, 5), generator=torch.Generator().manual_seed(0))

    def add_language(observation: dict[str, Any]) -> dict[str, Any]:
        rows = observation["observation.state"].shape[0]
        return {
            **observation,
            TOKENS_KEY: tokens[:rows],
            TOKEN_MASK_KEY: torch.ones(rows, 5, dtype=torch.bool),
        }

    sgac = SGACPolicy(pi0, w=1.0, mode="cached", executor_params=PAPER)
    try:
        result = rollout(
            env,
            sgac,
            env_preprocessor=_Step(lambda obs: obs),
            env_postprocessor=_Step(lambda transition: transition),
            preprocessor=_Step(add_language),
            postprocessor=_Step(lambda action: action),
            seeds=[0, 1],
        )
        paths = [e.path for e in sgac.guidance.trace]
    finally:
        sgac.remove()
        env.close()
    assert result["action"].shape == (2, 6, 6)
    assert torch.isfinite(result["action"]).all()
    assert paths == ["unguided"] + ["cached"] * 5
    assert len(sgac.executor.trace) == 6


class _LanguageStep:
    """Stands in for the π0 tokenizer processor (a hub download): adds fixed token ids; has ``reset``."""

    def __call__(self, observation: dict[str, Any]) -> dict[str, Any]:
        rows = observation["observation.state"].shape[0]
        tokens = torch.arange(4, 9).repeat(rows, 1)
        return {**observation, TOKENS_KEY: tokens, TOKEN_MASK_KEY: torch.ones(rows, 5, dtype=torch.bool)}

    def reset(self) -> None:
        """Stateless."""


class _IdentityStep:
    def __call__(self, value: Any) -> Any:
        return value

    def reset(self) -> None:
        """Stateless."""


def test_wrapper_runs_inside_lerobots_sync_rollout_engine(pi0: Any) -> None:
    from lerobot.inference import SyncInferenceEngine

    names = [f"joint_{i}" for i in range(6)]
    sgac = SGACPolicy(pi0, w=1.0, executor_params=PAPER)
    engine = SyncInferenceEngine(
        policy=sgac,
        preprocessor=_LanguageStep(),
        postprocessor=_IdentityStep(),
        dataset_features={"action": {"dtype": "float32", "shape": (6,), "names": names}},
        ordered_action_keys=names,
        task="reach the target",
        device="cpu",
        robot_type="so101_follower",
    )
    rng = np.random.default_rng(0)
    try:
        engine.start()
        engine.reset()
        actions = []
        for _ in range(4):
            frame = {
                "observation.images.front": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                "observation.state": rng.normal(size=6).astype(np.float32),
            }
            actions.append(engine.get_action(frame))
        engine.stop()
        paths = [e.path for e in sgac.guidance.trace]
    finally:
        sgac.remove()
    assert all(a is not None and a.shape == (6,) and torch.isfinite(a).all() for a in actions)
    assert paths == ["unguided", "batched", "batched", "batched"]
