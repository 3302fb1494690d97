"""Latency of activation-steering self-guidance on the OFT-structured reference VLA, side by side.

One process, one torch thread, the same model and observations for every variant:

* ``no hooks``        — ``predict_action`` at batch 1;
* ``hooks, w=0``      — cached-mode hooks installed with ``w = 0`` (they still store each block's output);
* ``cached, w>0``     — cached mode, batch 1, steered by the previous call's activations;
* ``batched, w>0``    — the paper's form: one forward at batch 2 (current + past rows stacked).

Variants run in interleaved rounds (the order rotates every round): in each round every variant is installed,
called once untimed (which also fills cached mode's store) and once timed, then removed. ``ratio`` is the
median over rounds of the variant's time divided by ``no hooks``' time in the same round (paired, so drift
of a shared machine cancels); ``median ms`` is the median time. Targets (set with the
benchmark, commit 3fec6b1, 2026-12-14): ``w=0`` ≤ 1.03×, ``cached`` ≤ 1.05×. Results are printed as a table and
written as JSON.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_activation_steering.py --out runs/bench.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from sgac_vla import apply_self_guidance
from sgac_vla.hooks import ActivationSteeringHandle, current_half, stack_current_past
from sgac_vla.hooks.reference_vla import ReferenceVLA, ReferenceVLAConfig, reference_inputs

BENCH_CONFIG = ReferenceVLAConfig(
    hidden_size=512,
    num_layers=8,
    num_heads=8,
    num_kv_heads=8,
    intermediate_size=1376,
    vocab_size=2048,
    image_size=64,
    patch_size=8,
    num_images=2,
    vision_dim=128,
)
"""A ~25 M-parameter Llama backbone; 2 images × 64 patches + proprio + 20-token prompt + 56 action tokens."""


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, nargs="+", default=[4], help="blocks to steer")
    parser.add_argument("--positions", choices=["all", "actions"], default="actions", help="tokens to steer")
    parser.add_argument("--w", type=float, default=1.0, help="guidance weight of the steered variants")
    parser.add_argument("--prompt-len", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=21, help="interleaved rounds (one timed call each)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_activation_steering.json"))
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    device = torch.device(args.device)
    torch.manual_seed(0)
    vla = ReferenceVLA(BENCH_CONFIG).to(device).eval()
    backbone_params = sum(p.numel() for p in vla.language_model.parameters())
    total_params = sum(p.numel() for p in vla.parameters())
    episode = [
        reference_inputs(BENCH_CONFIG, prompt_len=args.prompt_len, seed=s, device=device) for s in range(2)
    ]
    stacked = [stack_current_past(episode[i], episode[1 - i]) for i in range(2)]
    positions = None if args.positions == "all" else vla.action_positions(args.prompt_len)
    steer = {"layers": args.layers, "positions": positions, "method": "activation"}

    def plain(i: int) -> Tensor:
        return vla.predict_action(**episode[i])

    def batched(i: int) -> Tensor:
        return current_half(vla.predict_action(**stacked[i]))

    variants: dict[str, tuple[Callable[[int], Tensor], dict[str, Any] | None]] = {
        "no hooks": (plain, None),
        "hooks, w=0": (plain, {"w": 0.0, "mode": "cached"}),
        "cached, w>0": (plain, {"w": args.w, "mode": "cached"}),
        "batched, w>0": (batched, {"w": args.w, "mode": "batched"}),
    }

    # correctness first: w=0 is the plain model bit for bit; single-layer cached == batched
    reference = plain(1)
    with apply_self_guidance(vla, **steer, w=0.0, mode="cached"):
        plain(0)
        w0_identical = torch.equal(plain(1), reference)
    with apply_self_guidance(vla, **steer, w=args.w, mode="cached"):
        plain(0)
        cached_out = plain(1)
    with apply_self_guidance(vla, **steer, w=args.w, mode="batched"):
        batched_out = batched(1)
    cached_vs_batched = float((cached_out - batched_out).abs().max())

    times: dict[str, list[float]] = {name: [] for name in variants}
    names = list(variants)
    for round_index in range(args.rounds):
        for name in names[round_index % len(names) :] + names[: round_index % len(names)]:
            run, options = variants[name]
            handle: ActivationSteeringHandle | None = None
            if options is not None:
                handle = apply_self_guidance(vla, **steer, **options)  # type: ignore[assignment]
            try:
                run(round_index % 2)  # untimed: warms up and fills cached mode's store
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                start = time.perf_counter()
                run((round_index + 1) % 2)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                times[name].append(time.perf_counter() - start)
                if name == "cached, w>0" and handle is not None:
                    assert handle.trace[-1].guided, handle.trace
            finally:
                if handle is not None:
                    handle.remove()

    base = times["no hooks"]
    rows = [
        {
            "variant": name,
            "median_ms": 1e3 * statistics.median(times[name]),
            "ratio": statistics.median(t / b for t, b in zip(times[name], base, strict=True)),
            "calls": len(times[name]),
        }
        for name in names
    ]
    result = {
        "benchmark": "activation_steering",
        "device": str(device),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "backbone": BENCH_CONFIG.backbone,
        "backbone_params": backbone_params,
        "total_params": total_params,
        "sequence_length": BENCH_CONFIG.num_patches + args.prompt_len + BENCH_CONFIG.num_action_tokens + 1,
        "layers": args.layers,
        "positions": args.positions,
        "w": args.w,
        "w0_bit_identical": w0_identical,
        "cached_vs_batched_max_abs_diff": cached_vs_batched,
        "targets": {"hooks, w=0": 1.03, "cached, w>0": 1.05},
        "results": rows,
    }
    print(
        f"reference VLA: {BENCH_CONFIG.backbone} backbone {backbone_params / 1e6:.1f} M params "
        f"({total_params / 1e6:.1f} M total), sequence {result['sequence_length']} tokens, device {device}, "
        f"{torch.get_num_threads()} thread(s); steering layers {args.layers}, positions={args.positions}, "
        f"w={args.w}"
    )
    print(f"{'variant':<14} {'median ms':>10} {'ratio':>7}  target  ({args.rounds} paired rounds)")
    for row in rows:
        target = result["targets"].get(row["variant"])
        mark = "" if target is None else f"<= {target:.2f}  {'ok' if row['ratio'] <= target else 'MISSED'}"
        print(f"{row['variant']:<14} {row['median_ms']:>10.2f} {row['ratio']:>6.3f}x  {mark}")
    print(f"w=0 bit-identical to no hooks: {w0_identical}; max |cached − batched| = {cached_vs_batched:.2e}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
