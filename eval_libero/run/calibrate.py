"""AC's threshold from the policy's own sampling noise: ``python -m eval_libero.run.calibrate``.

Two samples drawn at the *same* observation differ only by sampling noise, so a keep/replace threshold τ at the
``q`` quantile of their similarity makes a static phase replan with probability ≈ ``q``
(:meth:`sgac_vla.execution.rules.AdaptiveChunkingRule.calibrated`). This command collects such pairs where the
policy itself goes: it runs the policy open loop (``h`` actions per chunk) on development-set episodes, and at
every query draws two samples in one batched call (``sample(obs, 2)``), executes the first, and scores the pair with
the rule (its metric, normalisation, window and gripper options as configured). It prints τ and the quantiles::

    python -m eval_libero.run.calibrate --policy default --P 1 --inits 0 1 --quantile 0.05 \\
        --ac '{"gripper": 6, "stats": "checkpoint", "center": false}'

Only development-set init states (0–9) are accepted: a threshold chosen on the reporting set would leak it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from eval_libero.run.planning import episode_seed
from eval_libero.sim.moving_target import MovingTarget, heading_from_seed
from eval_libero.sim.tasks import check_task
from sgac_vla.execution import AdaptiveChunkingRule

__all__ = ["Calibration", "calibrate", "main"]

DEV_INITS = range(10)
"""The development set's init states; calibration refuses any other."""


@dataclass(frozen=True)
class Calibration:
    """What :func:`calibrate` measured.

    Attributes:
        tau: the threshold (the rule's ``calibrated`` τ).
        pairs: sample pairs scored.
        quantiles: similarity (or distance) of the pairs at 1, 5, 10, 25 and 50 %.
    """

    tau: float
    pairs: int
    quantiles: dict[str, float]


def calibrate(
    source: Any,
    rule: AdaptiveChunkingRule,
    tasks: Sequence[int],
    inits: Sequence[int],
    level: float = 0.0,
    quantile: float = 0.05,
    h: int = 8,
    seed: int = 0,
    max_steps: int = 220,
) -> Calibration:
    """Score two samples per open-loop query over ``tasks`` × ``inits`` at plate speed ``level`` (cm/s).

    Args:
        source: a resolved ``--policy`` (:class:`eval_libero.policies.PolicySource`) with a sampling policy.
        rule: the AC rule whose comparison is calibrated (its ``tau`` is replaced).
        tasks, inits: episodes (init states of the development set only).
        level: plate speed P.
        quantile: the replan probability a static phase should have, in (0, 1).
        h: actions executed per chunk.
        seed: base episode seed.
        max_steps: control steps per episode.
    """
    from eval_libero.sim.env import LiberoSpatialEnv

    bad = [i for i in inits if i not in DEV_INITS]
    if bad:
        raise ValueError(f"--inits: calibration uses the development set (init states 0-9) only, got {bad}")
    for task in tasks:
        check_task(task)
    if isinstance(h, bool) or not isinstance(h, int) or h < 1:
        raise ValueError(f"--h must be an int >= 1, got {h!r}")
    first: list[torch.Tensor] = []
    second: list[torch.Tensor] = []
    for task in tasks:
        env = LiberoSpatialEnv(task, max_steps=max_steps)
        try:
            policy = source.bind(env)
            for init in inits:
                ep_seed = episode_seed(seed, task, init)
                target = MovingTarget(level, heading_from_seed(ep_seed)) if level > 0 else None
                obs = env.reset(init, seed=ep_seed % (2**31), target=target)
                policy.reset()
                plan: torch.Tensor | None = None
                done = False
                while not done:
                    policy.observe(obs)
                    if plan is None or plan.shape[0] == 0:
                        pair = policy.sample(obs, 2)[0].float().cpu()  # (2, H, D) at one observation
                        first.append(pair[0])
                        second.append(pair[1])
                        plan = pair[0][:h]
                    result = env.step(plan[0].numpy())
                    plan, obs, done = plan[1:], result.obs, result.done
        finally:
            env.close()
    a, b = torch.stack(first), torch.stack(second)
    tuned = rule.calibrated(a, b, quantile)
    sims = torch.cat([rule.similarity(x, y) for x, y in zip(rule.trim(a), rule.trim(b), strict=True)]).double()
    qs = {f"{100 * q:g}%": round(float(torch.quantile(sims, q)), 5) for q in (0.01, 0.05, 0.1, 0.25, 0.5)}
    return Calibration(tau=round(tuned.tau, 5), pairs=int(a.shape[0]), quantiles=qs)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    from eval_libero.policies import resolve_policy

    parser = argparse.ArgumentParser(prog="python -m eval_libero.run.calibrate", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="default")
    parser.add_argument("--tasks", nargs="+", type=int, default=list(range(10)))
    parser.add_argument("--inits", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--P", type=float, default=0.0, help="plate speed (cm/s)")
    parser.add_argument("--quantile", type=float, default=0.05)
    parser.add_argument("--h", type=int, default=8, help="actions executed per chunk (open loop)")
    parser.add_argument("--ac", default="{}", help="AC's options as JSON, e.g. '{\"gripper\": 6}'")
    args = parser.parse_args(argv)
    try:
        options: Mapping[str, Any] = json.loads(args.ac)
        if not isinstance(options, dict):
            raise ValueError(f"--ac must be a JSON object, got {args.ac!r}")
        source = resolve_policy(args.policy, quiet=True)
        if options.get("stats") == "checkpoint":
            stats = source.action_stats()
            if stats is None:
                raise ValueError(f"--ac: stats checkpoint needs action statistics; policy {args.policy!r} has none")
            options = {**options, "stats": stats}
        rule = AdaptiveChunkingRule.paper(**options)  # the comparison of the paper's rule; only tau is calibrated
        result = calibrate(source, rule, args.tasks, args.inits, args.P, args.quantile, args.h)
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        parser.error(str(exc))
    print(json.dumps({"tau": result.tau, "pairs": result.pairs, "quantiles": result.quantiles,
                      "quantile": args.quantile, "P": args.P, "policy": args.policy, "ac": json.loads(args.ac),
                      "tasks": args.tasks, "inits": args.inits}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
