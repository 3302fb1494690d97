"""The built-in Push-T policy: load it offline and measure it with a minimal open-loop rollout.

The shipped checkpoint (:data:`POLICY_DIR`, ``eval_libero/assets/pusht_policy``; trained by
:mod:`eval_libero.benchmarks.pusht.train`, docs/pusht_policy.md) holds a LeRobot ``DiffusionPolicy`` and its
processors; ``weak/`` is an early snapshot of the same run (BID's and AutoGuidance's weak model).

:func:`evaluate_open_loop` runs :class:`~eval_libero.benchmarks.pusht.env.PushTEnv` episodes open loop: every
``steps`` control steps one chunk is sampled from the last two observations (the first observation is repeated at
the start, as LeRobot's observation queue does) and its first ``steps`` actions are executed. With
``spread=True`` each query draws two samples at once (the first one is executed) and records their similarity
(:func:`chunk_similarity`), the sampling-spread statistic of docs/pusht_policy.md::

    python -m eval_libero.benchmarks.pusht.policy --seeds 0-99 [--P 0] [--steps 8] [--ddim 10] [--spread]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eval_libero.benchmarks.pusht.dataset import ENV_STATE_KEY, STATE_KEY, split_observation
from eval_libero.benchmarks.pusht.env import PushTEnv

__all__ = [
    "POLICY_DIR",
    "EpisodeOutcome",
    "PushTPolicy",
    "chunk_similarity",
    "evaluate_open_loop",
    "load_policy",
    "main",
    "parse_seeds",
    "summarize",
]

POLICY_DIR = Path(__file__).resolve().parents[2] / "assets" / "pusht_policy"
WEAK_SUBDIR = "weak"


@dataclass
class PushTPolicy:
    """A loaded checkpoint: the LeRobot policy (eval mode), its processors and where it came from."""

    policy: Any
    pre: Any
    post: Any
    path: Path

    @property
    def max_chunk(self) -> int:
        """Actions one sample returns (``horizon − n_obs_steps + 1``: the whole predicted future)."""
        return int(self.policy.config.n_action_steps)

    @property
    def action_stats(self) -> dict[str, np.ndarray]:
        """The action ``min`` and ``max`` (px) the checkpoint normalises with."""
        for step in self.post.steps:
            stats = getattr(step, "stats", None)
            if stats and "action" in stats:
                return {k: np.asarray(stats["action"][k], dtype=np.float32) for k in ("min", "max")}
        raise ValueError(f"{self.path}: the postprocessor holds no action statistics")

    @torch.no_grad()
    def sample(self, history: np.ndarray, n: int = 1) -> np.ndarray:
        """``n`` chunks sampled at one observation history ``(n_obs_steps, 20)`` → ``(n, max_chunk, 2)`` px."""
        parts = split_observation(np.asarray(history, dtype=np.float32))
        device = next(self.policy.parameters()).device
        batch = {
            key: torch.from_numpy(parts[key]).unsqueeze(0).expand(n, -1, -1).contiguous().to(device)
            for key in (STATE_KEY, ENV_STATE_KEY)
        }
        batch = self.pre(batch)
        self.policy.reset()  # empty queues: predict_action_chunk then reads the batch as given
        actions = self.policy.predict_action_chunk(batch)
        return self.post(actions).detach().cpu().numpy().astype(np.float32)


def load_policy(
    path: str | Path | None = None, weak: bool = False, num_inference_steps: int | None = None, device: str = "cpu"
) -> PushTPolicy:
    """Load a Push-T checkpoint offline (default: the shipped one; ``weak``: its ``weak/`` snapshot).

    ``num_inference_steps`` overrides the DDIM steps of the config; the policy returns its whole predicted future
    (``n_action_steps = horizon − n_obs_steps + 1``), of which a rollout executes the first ``steps``.
    """
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    folder = Path(path) if path is not None else POLICY_DIR
    if weak:
        folder = folder / WEAK_SUBDIR
    if not (folder / "config.json").is_file():
        raise ValueError(f"{str(folder)!r} is not a LeRobot checkpoint (no config.json)")
    config = PreTrainedConfig.from_pretrained(folder, local_files_only=True)
    config.device = device
    if num_inference_steps is not None:
        config.num_inference_steps = int(num_inference_steps)
    config.n_action_steps = config.horizon - config.n_obs_steps + 1
    policy = get_policy_class(config.type).from_pretrained(folder, config=config, local_files_only=True)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        config, pretrained_path=folder, preprocessor_overrides={"device_processor": {"device": device}}
    )
    return PushTPolicy(policy, pre, post, folder)


def chunk_similarity(
    a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, agent: np.ndarray
) -> dict[str, float]:
    """How alike two chunks ``(h, 2)`` sampled at one observation are.

    * ``cos_first``: cosine of their first actions, min-max scaled to [−1, 1] with the checkpoint's action
      statistics (what the adaptive-chunking rule compares with ``stats: checkpoint``);
    * ``cos_motion``: cosine of the commanded motion over the chunk, the flattened ``(a − agent)`` against
      ``(b − agent)`` divided by half the action range (uncentred, so a zero motion stays zero: the Push-T
      analogue of the LIBERO pages' uncentred cosine of delta actions);
    * ``l2_px``: mean over the chunk's steps of the distance between the two targets, px.
    """
    half = (hi - lo) / 2
    first_a, first_b = (a[0] - lo) / half - 1, (b[0] - lo) / half - 1
    move_a, move_b = ((a - agent) / half).ravel(), ((b - agent) / half).ravel()

    def cos(x: np.ndarray, y: np.ndarray) -> float:
        return float(np.dot(x, y) / max(np.linalg.norm(x) * np.linalg.norm(y), 1e-8))

    return {
        "cos_first": cos(first_a, first_b),
        "cos_motion": cos(move_a, move_b),
        "l2_px": float(np.linalg.norm(a - b, axis=-1).mean()),
    }


@dataclass
class EpisodeOutcome:
    """One open-loop episode: coverage (max over the episode and final), success (final coverage ≥ 0.95, the env
    stops at it), steps and chunk queries taken, wall seconds, and with ``spread`` the similarities of each query's
    two samples (:func:`chunk_similarity`, one dict per query)."""

    seed: int
    max_coverage: float
    final_coverage: float
    success: bool
    steps: int
    queries: int
    wall_s: float
    similarities: list[dict[str, float]] = field(default_factory=list)


def evaluate_open_loop(
    policy: PushTPolicy,
    seeds: Sequence[int],
    P: float = 0.0,
    steps: int = 8,
    max_steps: int | None = None,
    spread: bool = False,
    sample_seed: int = 0,
) -> list[EpisodeOutcome]:
    """Open-loop episodes of ``policy`` from reset seeds ``seeds`` (one per seed).

    Args:
        policy: from :func:`load_policy`.
        seeds: ``PushTEnv.reset`` seeds (development 0–99, reporting 100–399; never the demos' 100000+).
        P: block displacement per control step (BID's ``move`` perturbation), px; 0 = none.
        steps: actions executed per chunk (1 … ``policy.max_chunk``).
        max_steps: episode limit (default: the env's, 300, or 400 under perturbation).
        spread: draw two samples per query and record their similarity (the first one is executed).
        sample_seed: torch is seeded with ``sample_seed + seed`` at each episode's start, so an episode is
            reproducible on its own.
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= policy.max_chunk:
        raise ValueError(f"steps must be an int in [1, {policy.max_chunk}], got {steps!r}")
    if not (isinstance(P, float | int) and math.isfinite(P) and P >= 0):
        raise ValueError(f"P must be a finite number >= 0, got {P!r}")
    stats = policy.action_stats if spread else None
    env = PushTEnv(perturbation=f"move:{float(P)}" if P > 0 else None, max_steps=max_steps)
    outcomes = []
    try:
        for seed in seeds:
            start = time.perf_counter()
            torch.manual_seed(sample_seed + int(seed))
            obs = env.reset(int(seed))
            previous = obs
            best = coverage = float(env.coverage)
            queries = taken = 0
            sims: list[dict[str, float]] = []
            done = False
            while not done:
                history = np.stack([previous, obs])
                chunks = policy.sample(history, n=2 if spread else 1)
                queries += 1
                if stats is not None:
                    sims.append(chunk_similarity(chunks[0], chunks[1], stats["min"], stats["max"], obs[18:20]))
                for action in chunks[0, :steps]:
                    result = env.step(action.astype(np.float64))
                    previous, obs = obs, result.obs
                    coverage = float(result.coverage)
                    best = max(best, coverage)
                    taken += 1
                    done = bool(result.done)
                    if done:
                        break
            outcomes.append(EpisodeOutcome(int(seed), best, coverage, bool(env.success), taken, queries,
                                           time.perf_counter() - start, sims))
    finally:
        env.close()
    return outcomes


def _t_interval(values: np.ndarray) -> tuple[float, float]:
    from scipy import stats

    n = len(values)
    if n < 2:
        return float("nan"), float("nan")
    half = float(stats.t.ppf(0.975, n - 1) * values.std(ddof=1) / math.sqrt(n))
    return float(values.mean() - half), float(values.mean() + half)


def summarize(outcomes: Sequence[EpisodeOutcome]) -> dict[str, Any]:
    """Mean max/final coverage with 95 % t intervals, success rate (Wilson 95 %), and the spread quantiles."""
    final = np.array([o.final_coverage for o in outcomes])
    best = np.array([o.max_coverage for o in outcomes])
    wins = sum(o.success for o in outcomes)
    n = len(outcomes)
    z = 1.959964
    centre = (wins + z * z / 2) / (n + z * z)
    half = z * math.sqrt(wins * (n - wins) / n + z * z / 4) / (n + z * z)
    out: dict[str, Any] = {
        "episodes": n,
        "final_coverage": {"mean": float(final.mean()), "ci95_t": _t_interval(final)},
        "max_coverage": {"mean": float(best.mean()), "ci95_t": _t_interval(best)},
        "success_rate": wins / n,
        "success_ci95_wilson": (centre - half, centre + half),
        "mean_steps": float(np.mean([o.steps for o in outcomes])),
        "mean_wall_s": float(np.mean([o.wall_s for o in outcomes])),
    }
    sims = [s for o in outcomes for s in o.similarities]
    if sims:
        out["spread"] = {"queries": len(sims)}
        for key in sims[0]:
            values = np.array([s[key] for s in sims])
            qs = np.quantile(values, [0.01, 0.05, 0.10, 0.25, 0.50])
            out["spread"][key] = {"mean": float(values.mean()),
                                  **{f"q{int(p * 100):02d}": float(v) for p, v in zip((0.01, 0.05, 0.1, 0.25, 0.5), qs,
                                                                                    strict=True)}}
    return out


def parse_seeds(spec: str) -> list[int]:
    """Reset seeds from a spec such as ``"0-99"`` or ``"0-9,20,30-31"`` (ranges inclusive), in the order given."""
    seeds: list[int] = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    return seeds


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m eval_libero.benchmarks.pusht.policy --seeds 0-99 [--policy DIR] [--weak] [--P 0] [--steps 8]
    [--ddim N] [--spread] [--out FILE.json]``."""
    parser = argparse.ArgumentParser(prog="python -m eval_libero.benchmarks.pusht.policy",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=None, help=f"checkpoint folder (default {POLICY_DIR})")
    parser.add_argument("--weak", action="store_true", help="evaluate its weak/ snapshot")
    parser.add_argument("--seeds", default="0-99", help="reset seeds, e.g. 0-99 or 0,5,7-9")
    parser.add_argument("--P", type=float, default=0.0, help="block displacement per step, px")
    parser.add_argument("--steps", type=int, default=8, help="actions executed per chunk")
    parser.add_argument("--ddim", type=int, default=None, help="DDIM steps (default: the checkpoint's)")
    parser.add_argument("--spread", action="store_true", help="two samples per query; report their similarity")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="write per-episode outcomes and the summary as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    policy = load_policy(args.policy, weak=args.weak, num_inference_steps=args.ddim)
    outcomes = evaluate_open_loop(policy, parse_seeds(args.seeds), P=args.P, steps=args.steps, spread=args.spread)
    summary = summarize(outcomes)
    root = POLICY_DIR.parents[2]
    where = policy.path.resolve()
    shown = where.relative_to(root) if where.is_relative_to(root) else where  # the repo's own: no machine path
    summary.update(policy=str(shown), P=args.P, steps=args.steps,
                   ddim=int(policy.policy.config.num_inference_steps), seeds=args.seeds)
    print(json.dumps(summary, indent=1))
    if args.out:
        records = [{k: v for k, v in asdict(o).items() if k != "similarities"} for o in outcomes]
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"summary": summary, "episodes": records}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
