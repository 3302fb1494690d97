"""Train the built-in camera policy: LeRobot's ``SmolVLAPolicy`` from scratch on the camera demonstrations, on CPU.

LeRobot's own pieces: the policy class, its processors from ``make_pre_post_processors`` (SmolVLA's newline and
tokenizer steps over the tokenizer made here, mean-std normalisation of state and actions from the data's
statistics), the config's AdamW and cosine-decay presets, and ``EpisodeAwareSampler``. The loop is the one the
low-dim built-in policies use (:func:`eval_libero.training.loop.run_training`): an EMA of the weights is the saved
checkpoint, ``--snapshot-every`` keeps early snapshots (AutoGuidance's weak model), ``--time-limit-min`` stops and
saves, and ``--resume`` continues sample for sample.

Data: one or more LeRobotDatasets written by :mod:`eval_libero.training.camera_demos` (its merged ``dataset/`` or,
while it still runs, its finished ``shards/*``). Every frame is held in memory: both cameras as uint8 (N, 3, S, S),
the 23-d state = LeRobot's 8-d state and the five objects' positions taken from ``observation.environment_state``
(the ``lerobot_objects`` convention at evaluation), the actions as ``chunk_size`` windows with ``action_is_pad``
past the episode's end, and the task text. Cameras stored as video (LeRobot's layout, the demos' default) are
decoded once, episode by episode, with LeRobot's ``decode_video_frames`` at the frames' own timestamps; PNG columns
are read as they are::

    python -m eval_libero.training.train_camera_policy --dataset runs/demos/camera_v1/dataset --out runs/camera_v1 \\
        --steps 20000 --snapshot-every 4000 --time-limit-min 60

``--out`` holds the checkpoint (``config.json``, ``model.safetensors``, both processors), ``vlm/`` (the VLM's
config and tokenizer that ``config.json``'s ``vlm_model_name`` names), ``sgac_env.json`` (the image size and render
passes of the demonstrations, which the harness then evaluates with), ``train_log.json`` and the resumable state.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eval_libero.sim.tasks import NUM_TASKS, OBJECT_NAMES
from eval_libero.training.camera_policy import (
    IMAGE_KEYS,
    CameraPolicySizes,
    camera_policy_config,
    instruction_words,
    write_vlm,
)
from eval_libero.training.loop import STATE_FILE, TrainSummary, WeightAverage, check_loop_settings, run_training
from eval_libero.training.train_default_policy import DemoWindows

__all__ = ["CameraFrames", "CameraTrainSettings", "main", "object_positions", "train_camera_policy",
           "write_env_defaults"]

REPO_ID = "local/libero_spatial_camera"


@dataclass(frozen=True)
class CameraTrainSettings:
    """Hyper-parameters of one camera-policy run (recorded in ``train_log.json``; a resume must match them).

    Attributes:
        steps: optimiser steps (the cosine decay spans them).
        batch_size: frames per step.
        lr: peak learning rate (SmolVLA's AdamW preset otherwise).
        warmup_steps: linear warm-up of the schedule.
        seed: seeds torch, numpy, python and the sampler's shuffling.
        threads: torch intra-op threads.
        device: torch device (``None``: CUDA when available, else CPU).
        log_every, save_every: steps per loss-log entry and per checkpoint rewrite.
        time_limit_min: wall-clock budget in minutes (``None``: none); may change between resumes.
        ema_decay: decay of the weight average that is saved (``0``: the raw weights).
        snapshot_every: keep ``out/snapshots/step_N`` every N steps (``None``: none).
        sizes: the architecture (:class:`~eval_libero.training.camera_policy.CameraPolicySizes`).
    """

    steps: int = 20_000
    batch_size: int = 16
    lr: float = 3e-4
    warmup_steps: int = 500
    seed: int = 0
    threads: int = 1
    device: str | None = None
    log_every: int = 50
    save_every: int = 500
    time_limit_min: float | None = None
    ema_decay: float = 0.999
    snapshot_every: int | None = None
    sizes: CameraPolicySizes = field(default_factory=CameraPolicySizes)

    def __post_init__(self) -> None:
        check_loop_settings(self)
        if not isinstance(self.sizes, CameraPolicySizes):
            raise ValueError(f"sizes must be CameraPolicySizes, got {self.sizes!r}")


def object_positions(environment_state: np.ndarray) -> np.ndarray:
    """(N, 15) world positions of the five objects from (N, 45) ``observation.environment_state`` rows (pos 3 +
    quat 4 per object, then the task one-hot)."""
    env = np.asarray(environment_state)
    if env.ndim != 2 or env.shape[1] != 7 * len(OBJECT_NAMES) + NUM_TASKS:
        raise ValueError(f"environment_state must be (N, {7 * len(OBJECT_NAMES) + NUM_TASKS}), got {env.shape}")
    return np.concatenate([env[:, 7 * k : 7 * k + 3] for k in range(len(OBJECT_NAMES))], axis=1)


@dataclass
class CameraFrames:
    """Every frame of the camera datasets in memory, gathered into training batches by index.

    Attributes:
        images: ``key -> (N, 3, S, S)`` uint8, for both cameras.
        state: (N, 23) float32, LeRobot's state then the object positions.
        windows: the action windows (:class:`~eval_libero.training.train_default_policy.DemoWindows`, ``action``
            over offsets ``0 … chunk−1``).
        tasks: (N,) task index of each frame; ``languages`` its text by task index.
    """

    images: dict[str, torch.Tensor]
    state: torch.Tensor
    windows: DemoWindows
    tasks: torch.Tensor
    languages: dict[int, str]

    @classmethod
    def load(cls, roots: Sequence[Path], chunk: int) -> CameraFrames:
        """Read the datasets at ``roots`` (same features) and pool their frames."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from PIL import Image

        images: dict[str, list[torch.Tensor]] = {key: [] for key in IMAGE_KEYS}
        states, parts, tasks = [], [], []
        languages: dict[int, str] = {}
        for root in roots:
            dataset = LeRobotDataset(REPO_ID, root=root, video_backend="pyav")
            table = dataset.hf_dataset.data
            for key in IMAGE_KEYS:
                if key in dataset.meta.video_keys:
                    images[key].append(_decode_video(dataset, key))
                    continue
                cells = table.column(key).to_pylist()
                decoded = [np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB")) for cell in cells]
                images[key].append(torch.from_numpy(np.stack(decoded)).permute(0, 3, 1, 2).contiguous())
            part = DemoWindows.from_dataset(dataset, {"action": list(range(chunk))})
            robot = torch.from_numpy(np.stack(table.column("observation.state").to_numpy(zero_copy_only=False)))
            env = np.stack(table.column("observation.environment_state").to_numpy(zero_copy_only=False))
            states.append(torch.cat([robot.float(), torch.from_numpy(object_positions(env)).float()], dim=1))
            task = torch.from_numpy(np.argmax(env[:, -NUM_TASKS:], axis=1).astype(np.int64))
            names = {int(row): str(text) for text, row in zip(dataset.meta.tasks.index,
                                                              dataset.meta.tasks["task_index"], strict=True)}
            texts = table.column("task_index").to_numpy()
            for index, text_index in zip(task.tolist(), texts.tolist(), strict=True):
                if languages.setdefault(index, names[int(text_index)]) != names[int(text_index)]:
                    raise ValueError(f"--dataset {str(root)!r}: task {index} has two instructions")
            tasks.append(task)
            parts.append(part)
        return cls({key: torch.cat(value) for key, value in images.items()}, torch.cat(states),
                   DemoWindows.concat(parts), torch.cat(tasks), languages)

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Mean, std, min and max of the state and the actions over all frames (the normaliser's statistics)."""
        out = {}
        for key, values in (("observation.state", self.state), ("action", self.windows.columns["action"])):
            data = values.double()
            out[key] = {"mean": data.mean(0).float().numpy(), "std": data.std(0).float().numpy(),
                        "min": data.min(0).values.float().numpy(), "max": data.max(0).values.float().numpy()}
        return out

    def batch(self, index: torch.Tensor) -> dict[str, Any]:
        """The raw training batch of frames ``index`` (B,): images float [0, 1], state, action windows, task text."""
        out: dict[str, Any] = {key: value[index].float().div_(255.0) for key, value in self.images.items()}
        out["observation.state"] = self.state[index]
        out.update(self.windows.gather(index))
        out["task"] = [self.languages[int(t)] for t in self.tasks[index]]
        return out


def _decode_video(dataset: Any, key: str) -> torch.Tensor:
    """Every frame of camera ``key`` of a LeRobotDataset stored as video, in the dataset's row order:
    (N, 3, S, S) uint8, decoded episode by episode at the rows' timestamps (LeRobot's ``decode_video_frames``)."""
    from lerobot.datasets.video_utils import decode_video_frames

    table = dataset.hf_dataset.data
    episodes = table.column("episode_index").to_numpy()
    stamps = table.column("timestamp").to_numpy().astype(np.float64)
    out = torch.empty((len(episodes), 3, *dataset.meta.features[key]["shape"][:2]), dtype=torch.uint8)
    for index in np.unique(episodes):
        rows = np.flatnonzero(episodes == index)
        start = float(dataset.meta.episodes[int(index)][f"videos/{key}/from_timestamp"])
        path = dataset.root / dataset.meta.get_video_file_path(int(index), key)
        frames = decode_video_frames(path, [start + float(t) for t in stamps[rows]], dataset.tolerance_s,
                                     backend="pyav", return_uint8=True)
        out[torch.from_numpy(rows)] = frames.reshape(len(rows), *out.shape[1:])
    return out


def write_env_defaults(out: Path, roots: Sequence[Path], image_size: int) -> Path:
    """Write ``out/sgac_env.json``: the image size and render passes the demonstrations were rendered with, so the
    harness evaluates the checkpoint as it was trained (:meth:`~eval_libero.policies.PolicySource.env_defaults`).

    The render comes from the ``manifest.json`` that :mod:`~eval_libero.training.camera_demos` keeps beside a
    dataset (``OUT/dataset`` or ``OUT/shards/*``); datasets rendered differently are refused; without a manifest
    only the size is written."""
    from eval_libero.policies import ENV_DEFAULTS_FILE
    from eval_libero.sim.render import RENDER_PRESETS, RenderSettings

    renders = set()
    for root in roots:
        for manifest in (root.parent / "manifest.json", root.parent.parent / "manifest.json"):
            if manifest.is_file():
                settings = json.loads(manifest.read_text(encoding="utf-8"))["settings"]
                renders.add(json.dumps(settings["render"], sort_keys=True))
                break
    if len(renders) > 1:
        raise ValueError(f"--dataset: the datasets were rendered with different settings: {sorted(renders)}")
    values: dict[str, Any] = {"image_size": int(image_size)}
    if renders:
        render = RenderSettings(**json.loads(renders.pop()))
        names = [name for name, preset in RENDER_PRESETS.items() if preset == render]
        values["render"] = names[0] if names else render.to_dict()
    out.mkdir(parents=True, exist_ok=True)
    path = out / ENV_DEFAULTS_FILE
    path.write_text(json.dumps(values, indent=1) + "\n", encoding="utf-8")
    return path


def train_camera_policy(
    dataset_roots: Sequence[str | Path], out: str | Path, settings: CameraTrainSettings, resume: bool = False
) -> TrainSummary:
    """Train the camera policy on the datasets at ``dataset_roots``; write it to ``out`` (see the module docstring).

    Raises:
        ValueError: a root that is not a LeRobotDataset, or a resume with other settings.
    """
    from lerobot.datasets import EpisodeAwareSampler
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.utils.random_utils import set_seed

    roots = [Path(root) for root in dataset_roots]
    if not roots:
        raise ValueError("--dataset must name at least one LeRobotDataset folder")
    for root in roots:
        if not (root / "meta" / "info.json").is_file():
            raise ValueError(f"--dataset {str(root)!r} is not a LeRobotDataset (no meta/info.json)")
    out = Path(out)
    torch.set_num_threads(settings.threads)
    set_seed(settings.seed)
    sizes = settings.sizes
    frames = CameraFrames.load(roots, sizes.chunk_size)
    side = frames.images[IMAGE_KEYS[0]].shape[-1]
    if side != sizes.image_size:
        raise ValueError(f"the datasets' images are {side} px but sizes.image_size is {sizes.image_size}")
    device = settings.device or ("cuda" if torch.cuda.is_available() else "cpu")
    vlm = write_vlm(out / "vlm", instruction_words(), sizes)
    env_file = write_env_defaults(out, roots, side)
    config = camera_policy_config(vlm, sizes, settings.lr, settings.warmup_steps, settings.steps, device)
    starts, ends = frames.windows.episode_bounds()
    sampler = EpisodeAwareSampler(starts, ends, shuffle=True, seed=settings.seed)
    torch.manual_seed(settings.seed)
    policy = SmolVLAPolicy(config).to(device)
    policy.train()
    pre, post = make_pre_post_processors(config, dataset_stats=frames.stats())
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, settings.steps)
    average = WeightAverage(policy, settings.ema_decay) if settings.ema_decay > 0 else None
    log: dict[str, Any] = {
        "settings": asdict(settings),
        "datasets": [str(root) for root in roots],
        "frames": int(frames.state.shape[0]),
        "episodes": len(starts),
        "parameters": sum(p.numel() for p in policy.parameters()),
        "loss": [],
    }
    summary = run_training(
        policy=policy, pre=pre, post=post, optimizer=optimizer, scheduler=scheduler, sampler=sampler,
        make_batch=frames.batch, settings=settings, out=out, log=log, average=average, resume=resume,
        map_location=device,
    )
    snapshots = out / "snapshots"
    for snapshot in sorted(snapshots.iterdir()) if snapshots.is_dir() else []:
        if not (snapshot / "vlm").exists():  # each snapshot loads on its own (the weak model is one)
            shutil.copytree(vlm, snapshot / "vlm")
        shutil.copyfile(env_file, snapshot / env_file.name)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    defaults = CameraTrainSettings()
    parser = argparse.ArgumentParser(prog="python -m eval_libero.training.train_camera_policy",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True, nargs="+", help="camera LeRobotDataset folder(s)")
    parser.add_argument("--out", required=True, help="checkpoint folder to write")
    for item in fields(CameraTrainSettings):
        if item.name in ("sizes", "device", "time_limit_min", "snapshot_every"):
            continue
        parser.add_argument(f"--{item.name.replace('_', '-')}", type=type(getattr(defaults, item.name)),
                            default=getattr(defaults, item.name))
    parser.add_argument("--device", default=None, help="torch device (default: cuda when available)")
    parser.add_argument("--time-limit-min", type=float, default=None, help="stop (and save) after this long")
    parser.add_argument("--snapshot-every", type=int, default=None, help="keep out/snapshots/step_N every N steps")
    for item in fields(CameraPolicySizes):
        parser.add_argument(f"--{item.name.replace('_', '-')}", type=int, default=getattr(defaults.sizes, item.name),
                            help=f"architecture: {item.name}")
    parser.add_argument("--resume", action="store_true", help=f"continue from OUT/{STATE_FILE} (same settings)")
    args = parser.parse_args(argv)
    try:
        sizes = CameraPolicySizes(**{item.name: getattr(args, item.name) for item in fields(CameraPolicySizes)})
        values = {item.name: getattr(args, item.name) for item in fields(CameraTrainSettings) if item.name != "sizes"}
        settings = CameraTrainSettings(**values, sizes=sizes)
        summary = train_camera_policy(args.dataset, args.out, settings, resume=args.resume)
    except ValueError as exc:
        parser.error(str(exc))
    note = " (time limit reached)" if summary.stopped_early else ""
    print(f"trained {summary.steps_done} steps in {summary.wall_min:.1f} min{note}; final loss "
          f"{summary.final_loss:.4f}; checkpoint in {summary.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
