"""Train the built-in default policy: LeRobot's ``DiffusionPolicy`` on the scripted-expert demos, on CPU.

A thin loop over LeRobot's own components -- ``LeRobotDataset`` (with the policy's delta timestamps, so each
sample holds ``n_obs_steps`` observations and a ``horizon``-step action chunk with ``action_is_pad``),
``EpisodeAwareSampler`` (drops the last ``drop_n_last_frames`` of each episode, as LeRobot's trainer does),
the policy's pre/post-processors (min-max normalisation from the dataset statistics), its optimiser and
cosine-with-warm-up scheduler presets -- in the paper's shape: ``n_obs_steps=2``, ``horizon=16``,
``n_action_steps=8``, a DDIM sampler (10 inference steps). Inputs are low-dimensional: the proprio
``observation.state`` (9) and ``observation.environment_state`` (45: object poses and the task one-hot).
The 1-D UNet is small (``down_dims=(32, 64, 128)``, ~1.5 M parameters): one CPU thread trains the shipped
policy (30 000 steps, batch 64, with an EMA of the weights) in ~45 minutes::

    python -m eval_libero.training.train_default_policy --dataset runs/demos/libero_spatial_expert \\
        --out runs/default_policy --snapshot-every 5000 --time-limit-min 59

``--out`` receives ``config.json`` + ``model.safetensors`` (``save_pretrained``), the processors with their
normalisation statistics, and ``train_log.json`` (settings, loss curve, wall time). It is rewritten every
``--save-every`` steps, so an interrupted run leaves a usable checkpoint. ``--time-limit-min`` stops early
(and says so in the log) when the wall-clock budget runs out.

Resuming: every save also writes ``out/training_state.pt`` (live weights, optimiser, scheduler, the weight average,
the step, the sampler's epoch and offset, torch's RNG state). ``--resume`` continues from it with the same settings
(a different setting is refused), sample for sample: the data order is a pure function of ``(seed, epoch)``
(LeRobot's ``EpisodeAwareSampler``), so a killed and resumed run sees the same batches as an unbroken one.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch

from eval_libero.training.loop import STATE_FILE, TrainSummary, WeightAverage, check_loop_settings, run_training

__all__ = [
    "DemoWindows",
    "TrainSettings",
    "TrainSummary",
    "WeightAverage",
    "default_policy_config",
    "main",
    "train_default_policy",
]

REPO_ID = "local/libero_spatial_expert"
DOWN_DIMS = (32, 64, 128)
INFERENCE_STEPS = 10


@dataclass(frozen=True)
class TrainSettings:
    """Hyper-parameters of one training run (recorded verbatim in ``train_log.json``).

    Attributes:
        steps: optimiser steps (the cosine schedule spans them).
        batch_size: samples per step.
        lr: peak learning rate (AdamW, LeRobot's diffusion preset otherwise).
        warmup_steps: linear warm-up steps of the cosine schedule.
        seed: seeds torch/numpy/python and the sampler's shuffling.
        threads: torch intra-op threads.
        device: torch device (``None``: CUDA when available, else CPU).
        log_every: steps per loss-log entry (the entry is the mean loss over those steps).
        save_every: steps between checkpoint rewrites.
        time_limit_min: wall-clock budget in minutes; training stops (and saves) when it runs out.
        ema_decay: decay of the exponential moving average of the weights that is saved as the checkpoint
            (Chi et al.'s diffusion policy evaluates its EMA model); the decay ramps up as
            ``min(ema_decay, (1 + step) / (10 + step))``. ``0`` saves the raw weights.
        down_dims: channel widths of the 1-D UNet's levels (LeRobot's ``DiffusionConfig.down_dims``).
        snapshot_every: also keep a copy of the checkpoint every this many steps in ``out/snapshots/step_NNNNNN``
            (early snapshots are the "weak" checkpoints of BID and AutoGuidance); ``None`` keeps none.
        init_from: a checkpoint folder of the same config whose ``model.safetensors`` initialises the weights (and
            their average) instead of the seeded random ones: a second training stage with its own schedule.
            Read with safetensors (no code runs); every tensor name and shape must match. ``None``: from scratch.
    """

    steps: int = 30000
    batch_size: int = 64
    lr: float = 3e-4
    warmup_steps: int = 500
    seed: int = 0
    threads: int = 1
    device: str | None = None
    log_every: int = 100
    save_every: int = 1000
    time_limit_min: float | None = None
    ema_decay: float = 0.999
    snapshot_every: int | None = None
    down_dims: tuple[int, ...] = DOWN_DIMS
    init_from: str | None = None

    def __post_init__(self) -> None:
        check_loop_settings(self)
        if self.init_from is not None and not (Path(self.init_from) / "model.safetensors").is_file():
            raise ValueError(f"--init-from {self.init_from!r}: no model.safetensors in that folder")
        dims = self.down_dims
        if not dims or any(isinstance(d, bool) or not isinstance(d, int) or d < 8 for d in dims):
            raise ValueError(f"down_dims must be a non-empty tuple of ints >= 8, got {dims!r}")


class DemoWindows:
    """The dataset's frames held as tensors, gathered into training windows by index arithmetic.

    It returns what ``LeRobotDataset.__getitem__`` returns with ``delta_timestamps`` (offsets clamped to the
    episode, ``<key>_is_pad`` flags where they fall outside it) for a whole batch at once, so a batch costs
    microseconds instead of ~12 ms per sample; :meth:`check_against` compares it with LeRobot's own items.

    Attributes:
        columns: ``key -> (num_frames, dim)`` float32 tensors (frames in dataset order).
        episode_start / episode_end: ``(num_frames,)`` first and one-past-last frame index of each frame's episode.
        offsets: ``key -> (K,)`` frame offsets of that key's window (e.g. ``[-1, 0]`` for 2 observations).
    """

    def __init__(
        self,
        columns: dict[str, torch.Tensor],
        episode_start: torch.Tensor,
        episode_end: torch.Tensor,
        offsets: dict[str, list[int]],
    ) -> None:
        missing = sorted(set(offsets) - set(columns))
        if missing:
            raise ValueError(f"offsets name keys {missing} that are not dataset columns {sorted(columns)}")
        self.columns = columns
        self.episode_start = episode_start
        self.episode_end = episode_end
        self.offsets = {key: torch.tensor(value, dtype=torch.long) for key, value in offsets.items()}

    @classmethod
    def from_dataset(cls, dataset: Any, offsets: dict[str, list[int]]) -> DemoWindows:
        """Read every float column named in ``offsets`` of a ``LeRobotDataset`` into memory."""
        table = dataset.hf_dataset.data
        columns = {}
        for key in offsets:
            column = table.column(key).combine_chunks()
            width = column.type.list_size
            columns[key] = torch.from_numpy(column.flatten().to_numpy().reshape(-1, width).astype("float32"))
        episodes = torch.from_numpy(table.column("episode_index").to_numpy().astype("int64"))
        start = torch.as_tensor(list(dataset.meta.episodes["dataset_from_index"]), dtype=torch.long)
        end = torch.as_tensor(list(dataset.meta.episodes["dataset_to_index"]), dtype=torch.long)
        return cls(columns, start[episodes], end[episodes], offsets)

    @classmethod
    def concat(cls, parts: Sequence[DemoWindows]) -> DemoWindows:
        """Pool several datasets' frames (frame indices of later parts are shifted past the earlier ones)."""
        if not parts:
            raise ValueError("concat needs at least one DemoWindows")
        offsets = {key: value.tolist() for key, value in parts[0].offsets.items()}
        columns = {key: torch.cat([part.columns[key] for part in parts]) for key in parts[0].columns}
        shift, starts, ends = 0, [], []
        for part in parts:
            if {key: value.tolist() for key, value in part.offsets.items()} != offsets:
                raise ValueError("concat needs parts with the same window offsets")
            starts.append(part.episode_start + shift)
            ends.append(part.episode_end + shift)
            shift += len(part.episode_start)
        return cls(columns, torch.cat(starts), torch.cat(ends), offsets)

    def episode_bounds(self) -> tuple[list[int], list[int]]:
        """First and one-past-last frame index of every episode, in frame order."""
        first = torch.ones_like(self.episode_start, dtype=torch.bool)
        first[1:] = self.episode_start[1:] != self.episode_start[:-1]
        return self.episode_start[first].tolist(), self.episode_end[first].tolist()

    def gather(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """Windows for frames ``index`` (B,): ``key -> (B, K, dim)`` and ``key_is_pad -> (B, K)`` bool."""
        batch: dict[str, torch.Tensor] = {}
        start = self.episode_start[index].unsqueeze(1)
        end = self.episode_end[index].unsqueeze(1)
        for key, offsets in self.offsets.items():
            query = index.unsqueeze(1) + offsets.unsqueeze(0)
            batch[f"{key}_is_pad"] = (query < start) | (query >= end)
            batch[key] = self.columns[key][torch.maximum(torch.minimum(query, end - 1), start)]
        return batch

    def check_against(self, dataset: Any, indices: Sequence[int]) -> None:
        """Raise ``RuntimeError`` unless :meth:`gather` equals ``dataset[i]`` for each of ``indices``."""
        for i in indices:
            item = dataset[i]
            mine = self.gather(torch.tensor([i]))
            for key, value in mine.items():
                if not torch.equal(value[0], item[key].to(value.dtype)):
                    raise RuntimeError(f"DemoWindows differs from LeRobotDataset at frame {i}, key {key!r}")


def default_policy_config(
    input_features: dict[str, Any],
    output_features: dict[str, Any],
    settings: TrainSettings,
    inference_steps: int = INFERENCE_STEPS,
) -> Any:
    """The ``DiffusionConfig`` of the built-in policies (the paper's shape: 2 observation steps, horizon 16, 8 actions
    executed; a small 1-D UNet, min-max normalisation, DDIM sampling with ``inference_steps`` steps). The LIBERO
    policies and the Push-T policy share it."""
    from lerobot.configs.types import NormalizationMode
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    device = settings.device or ("cuda" if torch.cuda.is_available() else "cpu")
    return DiffusionConfig(
        input_features=input_features,
        output_features=output_features,
        n_obs_steps=2,
        horizon=16,
        n_action_steps=8,
        drop_n_last_frames=16 - 8 - 2 + 1,
        down_dims=tuple(settings.down_dims),
        noise_scheduler_type="DDIM",
        num_train_timesteps=100,
        num_inference_steps=inference_steps,
        pretrained_backbone_weights=None,
        normalization_mapping={
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        },
        optimizer_lr=float(settings.lr),
        scheduler_warmup_steps=settings.warmup_steps,
        device=device,
        push_to_hub=False,
    )


def train_default_policy(
    dataset_roots: Sequence[str | Path], out: str | Path, settings: TrainSettings, resume: bool = False
) -> TrainSummary:
    """Train the default ``DiffusionPolicy`` on the LeRobotDatasets at ``dataset_roots``; write it to ``out``.

    Args:
        dataset_roots: local LeRobotDatasets written by :mod:`eval_libero.training.generate_demos` (same features);
            their frames are pooled and their statistics aggregated with LeRobot's ``aggregate_stats``.
        out: checkpoint folder (created; files in it are overwritten).
        settings: hyper-parameters.
        resume: continue from ``out/training_state.pt`` (written at every save); its settings must equal
            ``settings`` except ``time_limit_min``, which may change between sessions.

    Returns:
        the run's :class:`TrainSummary` (also in ``out/train_log.json``).
    """
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from lerobot.utils.random_utils import set_seed

    roots = [Path(root) for root in dataset_roots]
    if not roots:
        raise ValueError("dataset_roots must name at least one LeRobotDataset folder")
    for root in roots:
        if not (root / "meta" / "info.json").is_file():
            raise ValueError(f"dataset root {str(root)!r} is not a LeRobotDataset (no meta/info.json)")
    out = Path(out)
    torch.set_num_threads(settings.threads)
    set_seed(settings.seed)

    metas = [LeRobotDatasetMetadata(REPO_ID, root=root) for root in roots]
    features = dataset_to_policy_features(metas[0].features)
    for root, meta in zip(roots, metas, strict=True):
        if dataset_to_policy_features(meta.features) != features:
            raise ValueError(f"dataset {str(root)!r} has other features than {str(roots[0])!r}")
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    inputs = {k: f for k, f in features.items() if k not in outputs}
    config = default_policy_config(inputs, outputs, settings)
    parts = []
    for root, meta in zip(roots, metas, strict=True):
        dataset = LeRobotDataset(REPO_ID, root=root, delta_timestamps=resolve_delta_timestamps(config, meta))
        part = DemoWindows.from_dataset(dataset, {k: list(v) for k, v in dataset.reader.delta_indices.items()})
        part.check_against(dataset, [0, len(dataset) // 2, len(dataset) - 1])
        parts.append(part)
    windows = DemoWindows.concat(parts)
    stats = aggregate_stats([meta.stats for meta in metas]) if len(metas) > 1 else metas[0].stats
    datasets = [
        {"root": str(root), "episodes": meta.total_episodes, "frames": meta.total_frames}
        for root, meta in zip(roots, metas, strict=True)
    ]
    return train_diffusion(config, windows, stats, datasets, settings, out, resume)


def train_diffusion(
    config: Any,
    windows: DemoWindows,
    stats: dict[str, Any],
    datasets: list[dict[str, Any]],
    settings: TrainSettings,
    out: str | Path,
    resume: bool,
) -> TrainSummary:
    """One ``DiffusionPolicy`` training run from its config and data (the built-in LIBERO and Push-T policies):
    LeRobot's ``EpisodeAwareSampler`` over ``windows``, the policy, its processors from ``stats``, the config's
    optimiser and scheduler presets, the weight average, then :func:`~eval_libero.training.loop.run_training`.
    ``datasets`` is what the log records of the data (root, episodes, frames)."""
    from lerobot.datasets import EpisodeAwareSampler
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    starts, ends = windows.episode_bounds()
    sampler = EpisodeAwareSampler(
        starts, ends, drop_n_last_frames=config.drop_n_last_frames, shuffle=True, seed=settings.seed
    )
    policy = DiffusionPolicy(config).to(config.device)
    init = None if settings.init_from is None else load_initial_weights(policy, settings.init_from)
    policy.train()
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, settings.steps)
    average = WeightAverage(policy, settings.ema_decay) if settings.ema_decay > 0 else None
    log: dict[str, Any] = {
        "settings": asdict(settings),
        "datasets": datasets,
        "parameters": sum(p.numel() for p in policy.parameters()),
        **({"init_from": init} if init is not None else {}),
        "loss": [],
    }
    return run_training(
        policy=policy, pre=pre, post=post, optimizer=optimizer, scheduler=scheduler, sampler=sampler,
        make_batch=windows.gather, settings=settings, out=Path(out), log=log, average=average, resume=resume,
        map_location=config.device,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m eval_libero.training.train_default_policy --dataset DIR --out DIR [options]``."""
    defaults = TrainSettings()
    parser = argparse.ArgumentParser(
        prog="python -m eval_libero.training.train_default_policy", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--dataset",
        required=True,
        nargs="+",
        help="LeRobotDataset folder(s) written by eval_libero.training.generate_demos",
    )
    add_train_arguments(parser, defaults, DOWN_DIMS)
    args = parser.parse_args(argv)
    try:
        settings = settings_from_args(TrainSettings, args)
        summary = train_default_policy(args.dataset, args.out, settings, resume=args.resume)
    except ValueError as exc:
        parser.error(str(exc))
    print(summary_line(summary))
    return 0


def load_initial_weights(policy: Any, folder: str | Path) -> dict[str, str]:
    """Load ``folder/model.safetensors`` into ``policy`` (strict: the same tensor names and shapes); returns what
    the training log records of it (folder and the file's SHA-256).

    Raises:
        ValueError: a tensor is missing, extra or of another shape (naming the first few and the file).
    """
    import hashlib

    from safetensors.torch import load_file

    path = Path(folder) / "model.safetensors"
    weights = load_file(str(path), device="cpu")
    own = policy.state_dict()
    missing = sorted(set(own) - set(weights))
    extra = sorted(set(weights) - set(own))
    shapes = sorted(k for k in set(own) & set(weights) if tuple(own[k].shape) != tuple(weights[k].shape))
    if missing or extra or shapes:
        raise ValueError(
            f"--init-from {str(folder)!r}: {path} does not fit this config (missing {missing[:3]}, extra "
            f"{extra[:3]}, other shape {shapes[:3]})"
        )
    policy.load_state_dict(weights, strict=True)
    return {"folder": str(folder), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def add_train_arguments(parser: argparse.ArgumentParser, defaults: TrainSettings, down_dims: Sequence[int]) -> None:
    """The training flags every built-in policy's trainer takes (``--out``, ``--steps``... ``--resume``), with the
    defaults of ``defaults``."""
    parser.add_argument("--out", required=True, help="checkpoint folder to write")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--warmup-steps", type=int, default=defaults.warmup_steps)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument("--device", default=None, help="torch device (default: cuda when available)")
    parser.add_argument("--log-every", type=int, default=defaults.log_every)
    parser.add_argument("--save-every", type=int, default=defaults.save_every)
    parser.add_argument("--time-limit-min", type=float, default=None, help="stop (and save) after this long")
    parser.add_argument("--ema-decay", type=float, default=defaults.ema_decay, help="0 saves the raw weights")
    parser.add_argument("--down-dims", type=int, nargs="+", default=list(down_dims), help="UNet channel widths")
    parser.add_argument("--snapshot-every", type=int, default=defaults.snapshot_every,
                        help="keep out/snapshots/step_N every N steps")
    parser.add_argument("--init-from", default=None,
                        help="checkpoint folder whose model.safetensors initialises the weights (a second stage)")
    parser.add_argument("--resume", action="store_true", help=f"continue from OUT/{STATE_FILE} (same settings)")


def settings_from_args(cls: type[Any], args: argparse.Namespace) -> Any:
    """The settings dataclass ``cls`` from parsed flags (its fields by name; ``down_dims`` as a tuple)."""
    values = {f.name: getattr(args, f.name) for f in fields(cls)}
    return cls(**{**values, "down_dims": tuple(args.down_dims)})


def summary_line(summary: TrainSummary) -> str:
    """The one line a trainer prints at its end."""
    note = " (time limit reached)" if summary.stopped_early else ""
    return (
        f"trained {summary.steps_done} steps in {summary.wall_min:.1f} min{note}; "
        f"final loss {summary.final_loss:.4f}; checkpoint in {summary.out}"
    )


if __name__ == "__main__":
    raise SystemExit(main())
