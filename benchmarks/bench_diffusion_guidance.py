"""Latency and FLOPs of self-guidance on LeRobot policies, all variants side by side in one run.

For a ~7 M-parameter π0 (chunk 50, 10 Euler steps, B = 1), a tiny SmolVLA (chunk 50, 10 steps) and a small
DiffusionPolicy (DDIM-30, horizon 16) this measures

* **per chunk**: one ``predict_action_chunk`` call -- vanilla, SG batched (one 2B pass), SG cached (π0 family:
  the past prefix KV cache reused), BID with N = 15 samples in one batched call, and BID with its weak policy
  (N = 15 more samples from a second checkpoint, as BID's default setting);
* **per control step**: mean wall time per step of a ``--steps`` long episode -- vanilla open loop
  (LeRobot's ``select_action``, h = H/2), vanilla closed loop, SG batched + the paper's AC (τ = 0.97: a chunk every
  step), SG cached + AC, BID closed loop (h = 1) without and with the weak policy;
* **FLOPs per chunk** with ``torch.utils.flop_counter.FlopCounterMode``.

Every variant has its own copy of the model (same weights), and the measurements are interleaved -- one call
of each variant per round -- so load from other processes affects all variants alike. Per chunk: median and
minimum over ``--reps`` rounds (the minimum is the least disturbed by other load); per step: the mean over
the episode. The script prints one table with
absolute numbers and ratios to vanilla, checks the issue's targets (SG batched ≤ 1.9× vanilla per chunk,
SG cached ≤ 1.10×, BID ≥ 8× SG + AC per step) and writes everything to JSON.

Run: ``OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 .venv/bin/python benchmarks/bench_diffusion_guidance.py``
(``--device cuda`` on a GPU; one torch thread unless ``--threads`` says otherwise).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from sgac_vla.diffusion.observation_batches import repeat_rows
from sgac_vla.diffusion.sgac_policy import SGACPolicy
from sgac_vla.executors import PAPER_AC, BidirectionalDecoding, ClosedLoop
from sgac_vla.testing.lerobot_policies import (
    BENCHMARK_PI0_SIZES,
    count_parameters,
    make_batch,
    make_tiny_diffusion,
    make_tiny_pi0,
    make_tiny_smolvla,
)

BID_SAMPLES = 15
W = 1.0
Builder = Callable[[int], Any]  # seed -> policy


@dataclass
class Variant:
    """One measured configuration of one model (``None``: not measured for this variant)."""

    model: str
    variant: str
    chunk_ms: float | None = None
    chunk_min_ms: float | None = None
    step_ms: float | None = None
    gflops_per_chunk: float | None = None
    paths: list[str] = field(default_factory=list)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed_ms(fn: Callable[[], Any], device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    fn()
    _sync(device)
    return (time.perf_counter() - start) * 1e3


def _gflops(fn: Callable[[], Any]) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def _samples(policy: Any) -> Callable[[dict[str, Any]], Tensor]:
    """BID's sampler over a plain flow policy: N copies of each row in one call → (B, N, H, D)."""

    def sample(batch: dict[str, Any]) -> Tensor:
        rows = next(v for v in batch.values() if isinstance(v, Tensor)).shape[0]
        chunks = policy.predict_action_chunk({k: repeat_rows(v, BID_SAMPLES) for k, v in batch.items()})
        return chunks.view(BID_SAMPLES, rows, *chunks.shape[1:]).transpose(0, 1)

    return sample


def _windows(observations: list[dict[str, Tensor]]) -> list[dict[str, Tensor]]:
    """DiffusionPolicy's offline layout: each observation with its predecessor, (B, 2, ...)."""
    return [
        {k: torch.stack([observations[max(0, i - 1)][k], obs[k]], dim=1) for k in obs}
        for i, obs in enumerate(observations)
    ]


def _paths(policy_or_wrapper: Any) -> list[str]:
    handle = getattr(policy_or_wrapper, "guidance", None)
    return sorted({e.path for e in handle.trace[2:]}) if handle is not None else []


def measure_model(
    name: str, build: Builder, *, flow: bool, reps: int, steps: int, device: torch.device
) -> tuple[list[Variant], int]:
    """All variants of one model, interleaved; returns the results and the parameter count."""
    plain, weak = build(0), build(1)
    observations = [make_batch(plain, 1, seed=s, device=device) for s in range(max(reps + 4, steps + 1))]
    inputs = observations if flow else _windows(observations)
    horizon = plain.predict_action_chunk(dict(inputs[0])).shape[1]

    # ---------------------------------------------------------------- per chunk
    paper_ac = {"executor_params": dict(PAPER_AC)}  # a chunk every step (the shipped AC queries every 2nd)
    guided = {"sg_batched": SGACPolicy(build(0), w=W, **paper_ac, **({"mode": "batched"} if flow else {}))}
    if flow:
        guided["sg_cached"] = SGACPolicy(build(0), w=W, mode="cached", **paper_ac)
    bid_strong, bid_weak = _samples(plain), _samples(weak)

    def bid_with_weak(batch: dict[str, Any]) -> Tensor:
        return torch.cat([bid_strong(batch), bid_weak(batch)], dim=1)

    chunk_fns: dict[str, Callable[[int], Any]] = {
        "vanilla": lambda i: plain.predict_action_chunk(dict(inputs[i])),
        **{key: (lambda i, s=sgac: s.predict_action_chunk(dict(inputs[i]))) for key, sgac in guided.items()},
    }
    if flow:
        chunk_fns[f"bid_n{BID_SAMPLES}"] = lambda i: bid_strong(dict(inputs[i]))
        chunk_fns[f"bid_n{BID_SAMPLES}_weak"] = lambda i: bid_with_weak(dict(inputs[i]))
    else:
        chunk_fns[f"bid_n{BID_SAMPLES}"] = lambda i: _diffusion_samples(plain, inputs[i])
        chunk_fns[f"bid_n{BID_SAMPLES}_weak"] = lambda i: (
            _diffusion_samples(plain, inputs[i]),
            _diffusion_samples(weak, inputs[i]),
        )
    for sgac in guided.values():
        sgac.reset()
    for fn in chunk_fns.values():  # warm-up; the guided ones now have a past (and a cached prefix)
        fn(0)
        fn(1)
    times: dict[str, list[float]] = {key: [] for key in chunk_fns}
    for i in range(2, reps + 2):
        for key, fn in chunk_fns.items():
            times[key].append(_timed_ms(lambda fn=fn, i=i: fn(i), device))
    results = {
        key: Variant(name, key, chunk_ms=statistics.median(t), chunk_min_ms=min(t))
        for key, t in times.items()
    }
    for key, fn in chunk_fns.items():
        results[key].gflops_per_chunk = _gflops(lambda fn=fn: fn(reps + 2))
    for key, sgac in guided.items():
        results[key].paths = _paths(sgac)

    # ---------------------------------------------------------------- per control step
    executors = _step_executors(build, plain, weak, guided, flow=flow, horizon=horizon)
    totals = {key: 0.0 for key in executors}
    for step in executors.values():
        step[1]()
    for obs in observations[:steps]:
        for key, (step, _) in executors.items():
            totals[key] += _timed_ms(lambda step=step, obs=obs: step(dict(obs)), device)
    for key, total in totals.items():
        results.setdefault(key, Variant(name, key)).step_ms = total / steps
    for sgac in guided.values():
        sgac.remove()
    return list(results.values()), count_parameters(plain)


def _diffusion_samples(policy: Any, window: dict[str, Tensor]) -> Tensor:
    """N samples per row from DiffusionPolicy's offline path (windows tiled N times) → (N·B, T, A)."""
    return policy.predict_action_chunk({k: repeat_rows(v, BID_SAMPLES) for k, v in window.items()})


def _step_executors(
    build: Builder, plain: Any, weak: Any, guided: dict[str, SGACPolicy], *, flow: bool, horizon: int
) -> dict[str, tuple[Callable[[dict[str, Any]], Tensor], Callable[[], None]]]:
    """Per variant: (step(obs) -> action, reset())."""
    executors: dict[str, tuple[Callable[[dict[str, Any]], Tensor], Callable[[], None]]] = {}
    open_loop = build(0)  # LeRobot's own select_action with n_action_steps = H/2
    open_loop.config.n_action_steps = max(1, horizon // 2)
    executors["vanilla"] = (open_loop.select_action, open_loop.reset)
    if flow:
        closed = ClosedLoop(plain.predict_action_chunk)
        executors["vanilla_cl"] = (closed.step, closed.reset)
    else:
        closed_dp = SGACPolicy(build(0), w=0.0, executor="cl")
        executors["vanilla_cl"] = (closed_dp.select_action, closed_dp.reset)
    for key, sgac in guided.items():
        executors[key] = (sgac.select_action, sgac.reset)
    if flow:
        strong_only = BidirectionalDecoding(_samples(plain), h=1, num_samples=BID_SAMPLES)
        with_weak = BidirectionalDecoding(_samples(plain), h=1, num_samples=BID_SAMPLES, weak=_samples(weak))
        executors[f"bid_n{BID_SAMPLES}"] = (strong_only.step, strong_only.reset)
        executors[f"bid_n{BID_SAMPLES}_weak"] = (with_weak.step, with_weak.reset)
    else:
        bid_dp = SGACPolicy(
            build(0), w=0.0, executor="bid", executor_params={"h": 1, "num_samples": BID_SAMPLES}
        )
        executors[f"bid_n{BID_SAMPLES}"] = (bid_dp.select_action, bid_dp.reset)
    return executors


def _ratio(value: float | None, base: float | None) -> float | None:
    if value is None or base is None or base == 0:
        return None
    return value / base


def _cell(value: float | None, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}.{digits}f}"


def print_table(results: list[Variant]) -> None:
    header = (
        f"{'model':<10} {'variant':<15} {'chunk ms':>9} {'x van':>6} {'min ms':>9} {'x van':>6} "
        f"{'step ms':>9} {'x van-OL':>8} "
        f"{'GFLOP/chunk':>11} {'x van':>6}  paths"
    )
    print(header)
    print("-" * len(header))
    for model in dict.fromkeys(r.model for r in results):
        rows = [r for r in results if r.model == model]
        base = next(r for r in rows if r.variant == "vanilla")
        for r in rows:
            print(
                f"{r.model:<10} {r.variant:<15} {_cell(r.chunk_ms, 9, 2)} "
                f"{_cell(_ratio(r.chunk_ms, base.chunk_ms), 6, 2)} {_cell(r.chunk_min_ms, 9, 2)} "
                f"{_cell(_ratio(r.chunk_min_ms, base.chunk_min_ms), 6, 2)} {_cell(r.step_ms, 9, 2)} "
                f"{_cell(_ratio(r.step_ms, base.step_ms), 8, 2)} {_cell(r.gflops_per_chunk, 11, 4)} "
                f"{_cell(_ratio(r.gflops_per_chunk, base.gflops_per_chunk), 6, 2)}  {','.join(r.paths)}"
            )


def targets(results: list[Variant]) -> list[dict[str, Any]]:
    """The issue's targets for the π0 benchmark model, measured."""
    pi0 = {r.variant: r for r in results if r.model == "pi0_7m"}
    bid, bid_weak = pi0[f"bid_n{BID_SAMPLES}"], pi0[f"bid_n{BID_SAMPLES}_weak"]
    vanilla, batched, cached = pi0["vanilla"], pi0["sg_batched"], pi0["sg_cached"]
    checks = [
        ("sg_batched / vanilla, chunk median", _ratio(batched.chunk_ms, vanilla.chunk_ms), "<=", 1.9),
        ("sg_batched / vanilla, chunk min", _ratio(batched.chunk_min_ms, vanilla.chunk_min_ms), "<=", 1.9),
        ("sg_cached / vanilla, chunk median", _ratio(cached.chunk_ms, vanilla.chunk_ms), "<=", 1.10),
        ("sg_cached / vanilla, chunk min", _ratio(cached.chunk_min_ms, vanilla.chunk_min_ms), "<=", 1.10),
        ("bid / sg_cached+AC, step", _ratio(bid.step_ms, cached.step_ms), ">=", 8.0),
        ("bid+weak / sg_cached+AC, step", _ratio(bid_weak.step_ms, cached.step_ms), ">=", 8.0),
        ("bid+weak / sg_batched+AC, step", _ratio(bid_weak.step_ms, batched.step_ms), ">=", 8.0),
    ]
    out = []
    for label, value, op, bound in checks:
        met = value is not None and (value <= bound if op == "<=" else value >= bound)
        out.append({"ratio": label, "value": value, "target": f"{op} {bound}", "met": met})
    return out


def _builders(device: torch.device, vlm_dir: str) -> list[tuple[str, Builder, bool]]:
    return [
        (
            "pi0_7m",
            lambda seed: make_tiny_pi0(
                sizes=BENCHMARK_PI0_SIZES,
                image_size=64,
                chunk_size=50,
                n_action_steps=50,
                num_inference_steps=10,
                device=device,
                seed=seed,
            ),
            True,
        ),
        (
            "smolvla",
            lambda seed: make_tiny_smolvla(
                vlm_dir, chunk_size=50, n_action_steps=50, num_steps=10, device=device, seed=seed
            ),
            True,
        ),
        (
            "dp_ddim30",
            lambda seed: make_tiny_diffusion(
                "DDIM",
                horizon=16,
                n_action_steps=8,
                num_inference_steps=30,
                down_dims=(64, 128, 256),
                device=device,
                seed=seed,
            ),
            False,
        ),
    ]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--reps", type=int, default=11, help="interleaved rounds per chunk measurement")
    parser.add_argument("--steps", type=int, default=50, help="control steps per episode measurement")
    parser.add_argument("--models", nargs="*", default=["pi0_7m", "smolvla", "dp_ddim30"])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/diffusion_guidance.json"))
    args = parser.parse_args(argv)
    if args.reps < 1 or args.steps < 1:
        parser.error(f"--reps and --steps must be >= 1, got {args.reps} and {args.steps}")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    load_start = os.getloadavg()[0]  # other processes on the box: the variants are interleaved against them

    results: list[Variant] = []
    params: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as vlm_dir:
        for name, build, flow in _builders(device, vlm_dir):
            if name not in args.models:
                continue
            found, params[name] = measure_model(
                name, build, flow=flow, reps=args.reps, steps=args.steps, device=device
            )
            results += found

    print(
        f"device={device} threads={torch.get_num_threads()} reps={args.reps} steps={args.steps} B=1 "
        f"w={W} | params: " + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in params.items())
    )
    print_table(results)
    checked = targets(results) if "pi0_7m" in params else []
    if checked:
        print("\ntargets (pi0_7m):")
    for check in checked:
        value = "-" if check["value"] is None else f"{check['value']:.2f}"
        verdict = "met" if check["met"] else "MISSED"
        print(f"  {check['ratio']:<36} {value:>6}  target {check['target']:<7} {verdict}")
    report = {
        "device": str(device),
        "device_name": (
            torch.cuda.get_device_name(device)
            if device.type == "cuda"
            else f"{platform.machine()} CPU, {os.cpu_count()} cores"
        ),
        "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "reps": args.reps,
        "steps": args.steps,
        "w": W,
        "bid_samples": BID_SAMPLES,
        "parameters": params,
        "results": [asdict(r) for r in results],
        "targets": checked,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.out}")
    return report


if __name__ == "__main__":
    main()
