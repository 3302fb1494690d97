"""Demonstrations from the scripted expert, written as a local LeRobotDataset (nothing is pushed to a hub).

Each recorded frame holds the observation the policy would see and the expert's action:

=================================  ============  ===================================================
feature                            shape         content
=================================  ============  ===================================================
``observation.state``              (9,)          eef position, quaternion, finger positions
``observation.environment_state``  (45,)         object poses and the task one-hot
``action``                         (7,)          OSC pose delta + gripper, in [−1, 1]
``observation.images.agentview``   (S, S, 3)     ``cameras=True`` only (stored as images, not video)
``observation.images.wrist``       (S, S, 3)     ``cameras=True`` only
``task``                           text          the task's language instruction
=================================  ============  ===================================================

Only successful episodes are kept by default (a failed demonstration teaches failure). Run it as a module::

    python -m eval_libero.training.recorder --root data/libero_spatial_expert --tasks 0 1 --episodes 50 --P 0 2
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval_libero.core import episode_seed
from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.expert import ScriptedExpert
from eval_libero.sim.moving_target import MovingTarget, heading_from_seed
from eval_libero.sim.tasks import ACTION_DIM, ENV_STATE_DIM, STATE_DIM, check_task

__all__ = [
    "RecordingSummary",
    "check_init_range",
    "check_speed_range",
    "dataset_features",
    "main",
    "record_demos",
    "sampled_speed",
]

FPS = 20
SAMPLED_BASE = 100_000
"""Offset of sampled-placement indices in the episode-seed space (fixed init states are 0–49)."""


def check_init_range(count: int, first_init: int, count_name: str) -> None:
    """``count`` init states from ``first_init`` must fit LIBERO's 50 per task; a bad value raises ``ValueError``."""
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 50:
        raise ValueError(f"{count_name} must be an int in [1, 50], got {count!r}")
    if isinstance(first_init, bool) or not isinstance(first_init, int) or not 0 <= first_init <= 50 - count:
        raise ValueError(f"first_init must be an int in [0, {50 - count}] for {count_name} {count}: {first_init!r}")


def check_speed_range(speed_range: Sequence[float]) -> None:
    """``speed_range`` must be two finite speeds ``0 <= low <= high`` in cm/s; a bad value raises ``ValueError``."""
    values = tuple(speed_range)
    if (
        len(values) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in values)
        or not 0 <= values[0] <= values[1]
    ):
        raise ValueError(f"speed_range must be (low, high) with 0 <= low <= high cm/s, got {speed_range!r}")


def sampled_speed(ep_seed: int, speed_range: Sequence[float]) -> float:
    """The plate speed (cm/s) of the episode with seed ``ep_seed``: uniform over ``speed_range``, rounded to 0.01.

    Drawn from its own stream (``default_rng([ep_seed, 1])``), so it does not change the placement or the heading
    that the same seed gives.
    """
    low, high = float(speed_range[0]), float(speed_range[1])
    return round(low + (high - low) * float(np.random.default_rng([ep_seed, 1]).random()), 2)


def dataset_features(cameras: bool = False, image_size: int = 128) -> dict[str, dict[str, Any]]:
    """LeRobot feature specification of the recorded dataset."""
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    if cameras:
        for key in ("observation.images.agentview", "observation.images.wrist"):
            features[key] = {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["h", "w", "c"]}
    return features


@dataclass(frozen=True)
class RecordingSummary:
    """What :func:`record_demos` wrote: episodes kept and attempted, frames, and the dataset root."""

    root: Path
    kept: int
    attempted: int
    frames: int


def record_demos(
    root: str | os.PathLike[str],
    tasks: Sequence[int],
    episodes: int,
    levels: Sequence[float] = (0.0,),
    seed: int = 0,
    cameras: bool = False,
    image_size: int = 128,
    keep_failures: bool = False,
    max_steps: int = 220,
    repo_id: str = "local/libero_spatial_expert",
    first_init: int = 0,
    sampled: bool = False,
    speed_range: tuple[float, float] | None = None,
) -> RecordingSummary:
    """Run the expert over ``tasks`` × init states ``first_init … first_init+episodes−1`` × ``levels``.

    With ``sampled=True`` no fixed init state is used: episode ``k`` of a task starts from object placements that
    LIBERO's placement samplers draw with seed ``episode_seed(seed, task, SAMPLED_BASE + first_init + k)``
    (:data:`SAMPLED_BASE` keeps these seeds apart from the fixed init states' 0–49), so a policy trained on them is
    evaluated on init states it never saw.

    Args:
        root: dataset folder (must not exist yet; LeRobot creates it).
        tasks: LIBERO-Spatial task indices.
        episodes: init states per task.
        levels: plate speeds P in cm/s (the plate heading comes from the episode seed).
        seed: base seed (episode seeds as in :func:`eval_libero.core.episode_seed`).
        cameras: also store agentview and wrist images (rendering is slow on CPU).
        image_size: camera size in pixels.
        keep_failures: keep episodes the expert failed.
        max_steps: control steps per episode.
        repo_id: dataset name recorded in its metadata (no upload happens).
        first_init: first init state recorded (so a second dataset can extend a first one); with ``sampled``,
            the first sampled placement index.
        sampled: sample placements instead of loading LIBERO's fixed init states (``episodes`` is then any int ≥ 1).
        speed_range: ``(low, high)`` in cm/s: instead of ``levels``, each episode's plate speed is drawn uniformly
            from it, seeded by the episode seed (:func:`sampled_speed`), so a dataset covers a range of speeds
            with one episode per placement.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for task in tasks:
        check_task(task)
    if sampled:
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
        if isinstance(first_init, bool) or not isinstance(first_init, int) or first_init < 0:
            raise ValueError(f"first_init must be an int >= 0, got {first_init!r}")
    else:
        check_init_range(episodes, first_init, "episodes")
    if speed_range is not None:
        check_speed_range(speed_range)
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=dataset_features(cameras, image_size),
        root=Path(root),
        robot_type="panda",
        use_videos=False,
    )
    kept = attempted = frames = 0
    mode = "camera" if cameras else "lowdim"
    try:
        for task in tasks:
            env = LiberoSpatialEnv(task, obs_mode=mode, image_size=image_size, max_steps=max_steps)
            expert = ScriptedExpert(env)
            try:
                for init in range(first_init, first_init + episodes):
                    ep_seed = episode_seed(seed, task, SAMPLED_BASE + init if sampled else init)
                    speeds = levels if speed_range is None else (sampled_speed(ep_seed, speed_range),)
                    for level in speeds:
                        target = MovingTarget(level, heading_from_seed(ep_seed)) if level > 0 else None
                        obs = env.reset(None if sampled else init, seed=ep_seed % (2**31), target=target)
                        expert.reset()
                        buffer = []
                        while True:
                            action = expert.act().astype(np.float32)
                            buffer.append(_frame(obs, action))
                            result = env.step(action)
                            obs = result.obs
                            if result.done:
                                break
                        attempted += 1
                        if not (result.success or keep_failures):
                            continue
                        for frame in buffer:
                            dataset.add_frame(frame)
                        dataset.save_episode()
                        kept += 1
                        frames += len(buffer)
            finally:
                env.close()
    finally:
        dataset.finalize()
    return RecordingSummary(root=Path(root), kept=kept, attempted=attempted, frames=frames)


def _frame(obs: dict[str, Any], action: np.ndarray) -> dict[str, Any]:
    frame = {
        "observation.state": obs["observation.state"],
        "observation.environment_state": obs["observation.environment_state"],
        "action": action,
        "task": obs["task"],
    }
    for key in ("observation.images.agentview", "observation.images.wrist"):
        if key in obs:
            frame[key] = obs[key]
    return frame


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m eval_libero.training.recorder --root DIR [--tasks ...] [--episodes N] [--P ...]``."""
    parser = argparse.ArgumentParser(
        prog="python -m eval_libero.training.recorder", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--root", required=True, help="dataset folder to create")
    parser.add_argument("--tasks", nargs="+", type=int, default=list(range(10)))
    parser.add_argument("--episodes", type=int, default=50, help="init states per task")
    parser.add_argument("--first-init", type=int, default=0, help="first init state")
    parser.add_argument("--P", nargs="+", type=float, default=[0.0], help="plate speeds in cm/s")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cameras", action="store_true", help="also store agentview and wrist images")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--keep-failures", action="store_true")
    args = parser.parse_args(argv)
    try:
        summary = record_demos(
            args.root,
            args.tasks,
            args.episodes,
            args.P,
            args.seed,
            args.cameras,
            args.image_size,
            args.keep_failures,
            first_init=args.first_init,
        )
    except ValueError as exc:
        parser.error(str(exc))
    print(f"kept {summary.kept}/{summary.attempted} episodes ({summary.frames} frames) in {summary.root}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
