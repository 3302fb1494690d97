"""Camera demonstrations in LeRobot's LIBERO layout, rendered by replaying a low-dim expert dataset.

The scripted expert is expensive (it rehearses grasps on saved sim states) and cameras are expensive on this CPU
(:mod:`eval_libero.sim.render`), so the two are never paid together: the expert's episodes are recorded without
cameras once (:mod:`eval_libero.training.generate_demos`), and this module replays each episode's actions in a
camera env and writes what LeRobot's LIBERO eval would hand a policy at every frame. The simulation is
deterministic and render settings never touch the physics, so the replay is the recorded episode; that is checked,
not assumed: at every frame the replayed 9-d state and 45-d object state must equal the recorded ones bit for bit,
and the episode must end in LIBERO's success at the recorded length, or the episode is refused with its index.

Each source episode is matched to its sampled placement ``k`` (seed ``episode_seed(seed, task, 100000 + k)``,
plate speed :func:`~eval_libero.training.recorder.sampled_speed`): placements are tried in order from the one after
the previous match, because the source kept only the expert's successes.

Features written (LeRobot's LIBERO names; images upright, as LeRobot's LIBERO ``canonical_observation`` rotates them):

=================================  ============  ======================================================================
feature                            shape         content
=================================  ============  ======================================================================
``observation.images.image``       (S, S, 3)     agent-view camera, uint8 (LeRobot's float [0, 1] image × 255; exact as
                                                 PNG, within the codec's error as video)
``observation.images.image2``      (S, S, 3)     wrist camera, uint8
``observation.state``              (8,)          eef position 3 (m), axis-angle 3 (rad), finger qpos 2: LeRobot's own
                                                 state for the frame (``convention: lerobot``)
``observation.environment_state``  (45,)         object poses (pos 3 + quat xyzw 4 per object) and the task one-hot,
                                                 as in the low-dim dataset (for policies whose state adds poses)
``action``                         (7,)          the expert's action, in [−1, 1]
``task``                           text          the task's language instruction
=================================  ============  ======================================================================

Images are stored as LeRobot stores cameras, as video (``--storage video``, the default): one H.264 stream per
camera and shard, 4:4:4 chroma (the bowls are ~5 px wide at 64 px, too small for 4:2:0's 2 × 2 chroma), CRF 18 and
one keyframe per episode. Measured on a 487-frame shard at 64 px: ~300 B per frame against PNG's 5.7 KB, a PSNR of
39.8 dB (agent view) and 37.0 dB (wrist) against the rendered frames, so the whole set fits in the repository.
``--storage png`` keeps LeRobot's lossless image columns instead.

Generation is resumable: episodes are written in shards of ``--shard-size`` source episodes, each a LeRobotDataset
that is moved into ``OUT/shards/`` only when complete (the shards go round robin over the tasks, so a stopped run
covers every task); a rerun skips complete shards, and when all are there they are merged with LeRobot's
``aggregate_datasets`` into ``OUT/dataset``. Processes given disjoint ``--tasks`` may share one ``--out`` (the
manifest is merged under a file lock; the last to finish merges the dataset)::

    python -m eval_libero.training.camera_demos --source runs/demos/moving_v1 --out runs/demos/camera_v1 \\
        --speed-range 0 2 --size 64 --render lowpoly [--tasks 0 1 2 3 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval_libero.core import episode_seed
from eval_libero.sim.conventions import LEROBOT_IMAGE_KEYS, lowdim_observation
from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.moving_target import MovingTarget, heading_from_seed
from eval_libero.sim.render import RENDER_PRESETS, RenderSettings
from eval_libero.sim.tasks import ACTION_DIM, ENV_STATE_DIM, OBJECT_NAMES, STATE_DIM, check_task
from eval_libero.training.recorder import FPS, SAMPLED_BASE, check_speed_range, sampled_speed

__all__ = ["LEROBOT_STATE_DIM", "STORAGES", "VIDEO_ENCODER", "ReplaySummary", "SourceEpisode", "camera_features",
           "main", "render_demos", "source_episodes"]

LEROBOT_STATE_DIM = 8
REPO_ID = "local/libero_spatial_camera"
MAX_PLACEMENT_GAP = 20
"""Placements tried past the previous match before a source episode is refused (the source dropped failures)."""


STORAGES = ("video", "png")
VIDEO_ENCODER: dict[str, Any] = {"vcodec": "h264", "pix_fmt": "yuv444p", "g": 300, "crf": 18}
"""LeRobot ``RGBEncoderConfig`` of ``--storage video`` (the module docstring says why)."""


def camera_features(size: int, storage: str = "png") -> dict[str, dict[str, Any]]:
    """LeRobot feature specification of the camera dataset (the module table); ``storage`` ``"video"`` or
    ``"png"`` sets the cameras' dtype."""
    if storage not in STORAGES:
        raise ValueError(f"--storage must be one of {list(STORAGES)}, got {storage!r}")
    dtype = "video" if storage == "video" else "image"
    features: dict[str, dict[str, Any]] = {
        key: {"dtype": dtype, "shape": (size, size, 3), "names": ["height", "width", "channels"]}
        for key in LEROBOT_IMAGE_KEYS
    }
    features["observation.state"] = {"dtype": "float32", "shape": (LEROBOT_STATE_DIM,), "names": None}
    features["observation.environment_state"] = {"dtype": "float32", "shape": (ENV_STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}
    return features


@dataclass(frozen=True)
class SourceEpisode:
    """One episode of the low-dim source dataset: its task, and per frame (T, ·) state, object state and action."""

    index: int
    task: int
    state: np.ndarray
    environment_state: np.ndarray
    action: np.ndarray


@dataclass(frozen=True)
class ReplaySummary:
    """What :func:`render_demos` did: episodes and frames in the merged dataset, shards rendered now, wall time."""

    dataset: Path
    episodes: int
    frames: int
    rendered_shards: int
    seconds: float


def source_episodes(root: str | Path) -> list[SourceEpisode]:
    """Read a low-dim expert dataset (written by :mod:`~eval_libero.training.generate_demos`) into memory."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise ValueError(f"--source {str(root)!r} is not a LeRobotDataset (no meta/info.json)")
    table = LeRobotDataset(REPO_ID, root=root, video_backend="pyav").hf_dataset.data
    names = set(table.column_names)
    for key in ("observation.state", "observation.environment_state", "action", "episode_index", "frame_index"):
        if key not in names:
            raise ValueError(f"--source {str(root)!r} has no {key!r} column: not a low-dim expert dataset")

    def column(key: str) -> np.ndarray:
        return np.stack(table.column(key).to_numpy(zero_copy_only=False)).astype(np.float32)

    state, env_state, action = column("observation.state"), column("observation.environment_state"), column("action")
    if state.shape[1] != STATE_DIM or env_state.shape[1] != ENV_STATE_DIM:
        raise ValueError(f"--source {str(root)!r}: state {state.shape[1]}-d and environment_state "
                         f"{env_state.shape[1]}-d, expected {STATE_DIM} and {ENV_STATE_DIM}")
    episodes = table.column("episode_index").to_numpy().astype(np.int64)
    frames = table.column("frame_index").to_numpy().astype(np.int64)
    out = []
    for index in np.unique(episodes):
        rows = np.flatnonzero(episodes == index)
        rows = rows[np.argsort(frames[rows])]
        one_hot = env_state[rows[0], -10:]
        out.append(SourceEpisode(int(index), int(np.argmax(one_hot)), state[rows], env_state[rows], action[rows]))
    return out


def _reset_to(env: LiberoSpatialEnv, seed: int, speed_range: tuple[float, float] | None, k: int) -> dict[str, Any]:
    ep_seed = episode_seed(seed, env.task, SAMPLED_BASE + k)
    speed = 0.0 if speed_range is None else sampled_speed(ep_seed, speed_range)
    target = MovingTarget(speed, heading_from_seed(ep_seed)) if speed > 0 else None
    return env.reset(None, seed=ep_seed % (2**31), target=target)


def _match(env: LiberoSpatialEnv, episode: SourceEpisode, seed: int, speed_range: tuple[float, float] | None,
           first: int, gap: int) -> tuple[int, dict[str, Any]] | None:
    """Reset placements ``first, first+1, …`` until one's scene is ``episode``'s first frame; that placement and
    its observation, or ``None``."""
    for k in range(first, first + gap):
        obs = _reset_to(env, seed, speed_range, k)
        if np.array_equal(_lowdim(env)["observation.environment_state"], episode.environment_state[0]):
            return k, obs
    return None


def _lowdim(env: LiberoSpatialEnv) -> dict[str, Any]:
    return lowdim_observation(env.raw_obs, env.language, env.task, OBJECT_NAMES, camera=False)


def _frame(obs: dict[str, Any], low: dict[str, Any], action: np.ndarray, language: str) -> dict[str, Any]:
    frame: dict[str, Any] = {}
    for key in LEROBOT_IMAGE_KEYS:
        image = np.asarray(obs[key])[0]  # (3, S, S) float in [0, 1]: uint8 / 255 exactly
        frame[key] = np.ascontiguousarray(np.rint(image.transpose(1, 2, 0) * 255.0).astype(np.uint8))
    frame["observation.state"] = np.asarray(obs["observation.state"])[0].astype(np.float32)
    frame["observation.environment_state"] = low["observation.environment_state"]
    frame["action"] = action.astype(np.float32)
    frame["task"] = language
    return frame


def _replay_shard(
    path: Path,
    episodes: Sequence[SourceEpisode],
    start: dict[int, int],
    size: int,
    render: RenderSettings,
    seed: int,
    speed_range: tuple[float, float] | None,
    gap: int = MAX_PLACEMENT_GAP,
    base: int = 0,
    warm: bool = False,
    storage: str = "png",
) -> tuple[dict[int, int], bool]:
    """Render ``episodes`` (all of one task) into a new LeRobotDataset at ``path``; returns the placement of each
    and whether the env was brought to the recording's history first (``gap``: placements tried per episode before
    it is refused; ``base``: the recording's first placement; ``warm``: do that at once, without trying a fresh
    env: an earlier shard of the task needed it; ``storage``: ``"video"`` or ``"png"``)."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    video = storage == "video"
    dataset = LeRobotDataset.create(repo_id=REPO_ID, fps=FPS, features=camera_features(size, storage), root=path,
                                    robot_type="panda", use_videos=video,
                                    rgb_encoder=RGBEncoderConfig(**VIDEO_ENCODER) if video else None,
                                    encoder_threads=1 if video else None)
    placements: dict[int, int] = {}
    task = episodes[0].task
    env = LiberoSpatialEnv(task, "camera", size, max_steps=10_000, convention="lerobot", render=render)
    warmed = False
    try:
        first = start[task]
        for n, episode in enumerate(episodes):
            matched = None if warm and n == 0 and first > base else _match(env, episode, seed, speed_range, first, gap)
            if matched is None and n == 0 and first > base:
                # Some tasks' placements depend on the resets before them (task 4's drawer: each sampled scene
                # carries over from the previous reset). The recording reset placements base, base+1, ... in one
                # env, so a fresh env is brought to the same history by those resets before matching again.
                if not warm:  # the env was reset while matching: start from a fresh one (a warm start never was)
                    env.close()
                    env = LiberoSpatialEnv(task, "camera", size, max_steps=10_000, convention="lerobot",
                                           render=render)
                for earlier in range(base, first):
                    _reset_to(env, seed, speed_range, earlier)
                warmed = True
                matched = _match(env, episode, seed, speed_range, first, gap)
            if matched is None:
                warmed = n == 0 and first > base
                history = f", nor after resetting placements {base}..{first - 1} first" if warmed else ""
                raise RuntimeError(f"source episode {episode.index} (task {task}) matches none of placements "
                                   f"{first}..{first + gap - 1}{history}: were --seed and --first-placement those of "
                                   "the recording?")
            k, obs = matched
            result = None
            for t, action in enumerate(episode.action):
                low = _lowdim(env)
                if not (np.array_equal(low["observation.state"], episode.state[t])
                        and np.array_equal(low["observation.environment_state"], episode.environment_state[t])):
                    raise RuntimeError(f"source episode {episode.index} (task {task}, placement {k}) diverged from "
                                       f"its recording at frame {t}: was --speed-range that of the recording?")
                dataset.add_frame(_frame(obs, low, action, env.language))
                result = env.step(action)
                obs = result.obs
            if result is None or not result.success:
                raise RuntimeError(f"source episode {episode.index} (task {task}, placement {k}) did not end in "
                                   f"success at its recorded length {len(episode.action)}")
            dataset.save_episode()
            placements[episode.index] = k
            first = k + 1
    finally:
        env.close()
        dataset.finalize()
    return placements, warmed


def render_demos(
    source: str | Path | Sequence[str | Path],
    out: str | Path,
    size: int = 64,
    render: RenderSettings = RENDER_PRESETS["lowpoly"],
    seed: int = 0,
    speed_range: tuple[float, float] | None = None,
    shard_size: int = 10,
    max_shards: int | None = None,
    log: Any = None,
    first_placement: int = 0,
    tasks: Sequence[int] | None = None,
    storage: str = "video",
) -> ReplaySummary | None:
    """Replay every episode of ``source`` with cameras into ``out`` (resumable; see the module docstring).

    Args:
        source: low-dim expert dataset folder, or several (e.g. one per task, recorded separately): their episodes
            in order, numbered on from one folder to the next.
        out: output folder (``shards/``, ``manifest.json``, and ``dataset/`` when all shards are done).
        size: camera height = width, pixels.
        render: the cameras' render settings (recorded in ``manifest.json``; evaluate with the same).
        seed: the recording's base episode seed.
        speed_range: the recording's ``--speed-range`` (``None``: the plate stood still).
        shard_size: source episodes per shard (the work a stop can lose).
        max_shards: render at most this many shards now (``None``: all), then return ``None`` if some are left.
        log: a text stream for progress lines (``None``: quiet).
        first_placement: the recording's first sampled placement (its ``first_init``).
        tasks: render only these tasks' shards (``None``: all). Processes given disjoint tasks may share ``out``:
            the manifest is merged under a file lock, and whichever finishes the last shard merges the dataset.
        storage: ``"video"`` (H.264 per camera, :data:`VIDEO_ENCODER`) or ``"png"`` (lossless image columns).

    Returns:
        The summary once the merged dataset exists, else ``None`` (shards left, here or in another process).
    """
    if isinstance(size, bool) or not isinstance(size, int) or size < 16:
        raise ValueError(f"--size must be an int >= 16 (pixels), got {size!r}")
    if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
        raise ValueError(f"--shard-size must be an int >= 1, got {shard_size!r}")
    if speed_range is not None:
        check_speed_range(speed_range)
    if isinstance(first_placement, bool) or not isinstance(first_placement, int) or first_placement < 0:
        raise ValueError(f"--first-placement must be an int >= 0, got {first_placement!r}")
    if storage not in STORAGES:
        raise ValueError(f"--storage must be one of {list(STORAGES)}, got {storage!r}")
    if max_shards is not None and (isinstance(max_shards, bool) or not isinstance(max_shards, int) or max_shards < 0):
        raise ValueError(f"--max-shards must be an int >= 0, got {max_shards!r}")
    out = Path(out)
    sources = [Path(source)] if isinstance(source, (str, Path)) else [Path(s) for s in source]
    if not sources:
        raise ValueError("--source: give at least one low-dim expert dataset")
    named = [str(s.resolve()) for s in sources]
    settings = {"source": named[0] if len(named) == 1 else named, "size": size, "render": render.to_dict(),
                "seed": seed, "speed_range": None if speed_range is None else list(speed_range),
                "shard_size": shard_size}
    if first_placement:
        settings["first_placement"] = first_placement
    settings["storage"] = {"video": VIDEO_ENCODER} if storage == "video" else "png"
    mine = None if tasks is None else {check_task(task) for task in tasks}
    manifest_path = out / "manifest.json"
    out.mkdir(parents=True, exist_ok=True)
    manifest = _update_manifest(manifest_path, settings)
    episodes: list[SourceEpisode] = []
    for root in sources:
        episodes += [dataclasses.replace(e, index=len(episodes) + n) for n, e in enumerate(source_episodes(root))]
    for episode in episodes:
        check_task(episode.task)
    by_task: dict[int, list[list[SourceEpisode]]] = {}
    for task in sorted({e.task for e in episodes}):
        of_task = [e for e in episodes if e.task == task]
        by_task[task] = [of_task[i:i + shard_size] for i in range(0, len(of_task), shard_size)]
    # round robin over the tasks (part 0 of every task, then part 1, ...), so a stopped run covers all tasks
    order = [(task, part) for part in range(max(len(p) for p in by_task.values()))
             for task in by_task if part < len(by_task[task])]
    (out / "shards").mkdir(parents=True, exist_ok=True)
    start_time = time.perf_counter()
    rendered = 0
    for task, part in order:
        name, shard = _shard_name(task, part), by_task[task][part]
        if name in manifest["shards"] or (mine is not None and task not in mine):
            continue
        if max_shards is not None and rendered >= max_shards:
            return None
        start, warm = {task: first_placement}, False
        if part > 0:  # one past the previous part's last match (the source kept only the expert's successes)
            previous = manifest["shards"][_shard_name(task, part - 1)]
            start[task] = max(int(k) for k in previous["placements"].values()) + 1
            warm = bool(previous.get("warm", False))
        partial = out / "partial" / name
        if partial.exists():
            shutil.rmtree(partial)
        partial.parent.mkdir(parents=True, exist_ok=True)
        began = time.perf_counter()
        placements, warmed = _replay_shard(partial, shard, start, size, render, seed, speed_range,
                                           base=first_placement, warm=warm, storage=storage)
        partial.rename(out / "shards" / name)
        entry = {"task": task, "placements": {str(i): k for i, k in placements.items()},
                 "frames": int(sum(len(e.action) for e in shard)), "seconds": round(time.perf_counter() - began, 1)}
        if warmed:  # the task's scenes carry over between resets: its next shard warms up at once
            entry["warm"] = True
        manifest = _update_manifest(manifest_path, settings, name, entry)
        rendered += 1
        if log is not None:
            print(f"{name}: {len(shard)} episodes, {manifest['shards'][name]['frames']} frames in "
                  f"{manifest['shards'][name]['seconds']} s ({len(manifest['shards'])}/{len(order)} shards)",
                  file=log, flush=True)
    dataset = out / "dataset"
    with _locked(manifest_path):
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        if len(manifest["shards"]) < len(order):
            return None  # another process still renders its tasks; it merges the dataset when it is done
        if not dataset.exists():
            from lerobot.datasets.aggregate import aggregate_datasets

            names = [_shard_name(task, part) for task, part in sorted(order)]
            aggregate_datasets([f"{REPO_ID}_{n}" for n in names], REPO_ID,
                               roots=[out / "shards" / n for n in names], aggr_root=dataset)
    frames = sum(s["frames"] for s in manifest["shards"].values())
    return ReplaySummary(dataset, len(episodes), frames, rendered, time.perf_counter() - start_time)


@contextmanager
def _locked(manifest_path: Path) -> Iterator[None]:
    """An exclusive lock on ``manifest_path`` (a ``.lock`` file beside it) for one read-merge-write."""
    import fcntl

    with open(manifest_path.with_suffix(".lock"), "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _update_manifest(path: Path, settings: dict[str, Any], name: str | None = None,
                     entry: dict[str, Any] | None = None) -> dict[str, Any]:
    """Read the manifest (checking its settings), add shard ``name`` if given, write it atomically; under the lock,
    so processes rendering other tasks into the same folder never lose each other's shards."""
    with _locked(path):
        if path.is_file():
            manifest = json.loads(path.read_text(encoding="utf-8"))
            if manifest["settings"] != settings:
                raise ValueError(f"{path} was written with {manifest['settings']}, not {settings}: use another "
                                 "--out or the same arguments")
        else:
            manifest = {"settings": settings, "shards": {}}
        if name is not None:
            manifest["shards"][name] = entry
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        tmp.replace(path)
        return manifest


def _shard_name(task: int, part: int) -> str:
    return f"task{task}_part{part:02d}"


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m eval_libero.training.camera_demos",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--source", required=True, nargs="+",
                        help="low-dim expert dataset(s) (generate_demos --sampled), e.g. one per task")
    parser.add_argument("--out", required=True, help="output folder (resumable)")
    parser.add_argument("--size", type=int, default=64, help="camera height = width, pixels")
    parser.add_argument("--render", default="lowpoly", choices=sorted(RENDER_PRESETS))
    parser.add_argument("--seed", type=int, default=0, help="the recording's base episode seed")
    parser.add_argument("--speed-range", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="the recording's --speed-range in cm/s (omit for a static recording)")
    parser.add_argument("--first-placement", type=int, default=0, help="the recording's --first-init")
    parser.add_argument("--shard-size", type=int, default=10)
    parser.add_argument("--storage", default="video", choices=STORAGES,
                        help="cameras as H.264 video (LeRobot's layout, compact) or lossless PNG columns")
    parser.add_argument("--max-shards", type=int, help="stop after rendering this many shards")
    parser.add_argument("--tasks", type=int, nargs="+",
                        help="render only these tasks (run processes with disjoint tasks on the same --out)")
    args = parser.parse_args(argv)
    try:
        summary = render_demos(args.source, args.out, args.size, RENDER_PRESETS[args.render], args.seed,
                               None if args.speed_range is None else tuple(args.speed_range), args.shard_size,
                               args.max_shards, log=sys.stdout, first_placement=args.first_placement,
                               tasks=args.tasks, storage=args.storage)
    except ValueError as exc:
        parser.error(str(exc))
    if summary is None:
        print("shards are left (--max-shards, or other tasks another process renders); rerun to go on")
    else:
        print(f"{summary.episodes} episodes, {summary.frames} frames in {summary.dataset}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
