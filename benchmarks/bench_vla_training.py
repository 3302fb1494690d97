"""Training cost per step of LeRobot's π0-family policies at a CPU-trainable size: which one the camera policy trains
(docs/camera_policy.md).

Builds LeRobot's own ``SmolVLAPolicy``, ``PI0Policy`` and ``PI05Policy`` from scratch at comparable sizes (random
weights, no hub: SmolVLA's VLM is described by a local tiny ``SmolVLMConfig``; π0's Gemma/SigLIP sizes are swapped
in while the policy is built, :func:`sgac_vla.testing.lerobot_policies.tiny_gemma`), with the camera policy's
inputs — two ``--size`` px cameras (``observation.images.image`` / ``image2``), a ``--state``-d state, 7-d actions,
chunks of ``--chunk`` — and times one training step (``policy.forward`` → loss, backward, AdamW step) on random
batches of ``--batch`` with every parameter trained (SmolVLA's defaults would freeze its VLM), best of
``--repeats`` blocks of ``--steps`` steps, in one process, alternating policies (other processes only slow a
block down)::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_vla_training.py --batch 16 --steps 5 --repeats 3

Prints parameters, ms per step, samples/s and the ratio to SmolVLA; writes JSON (``--out``).

Measured (commit 2ee1e9e, 2026-12-18, ``--steps 3 --repeats 2``, two background jobs on the 2 cores): SmolVLA
4 767 648 parameters 1 263 ms/step; PI0 6 003 744, 5 196 ms (4.11×); PI05 6 427 808, 5 214 ms (4.13×).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from sgac_vla.testing.lerobot_policies import TinyGemmaSizes, count_parameters, tiny_gemma, write_tiny_smolvlm

IMAGE_KEYS = ("observation.images.image", "observation.images.image2")
POLICIES = ("smolvla", "pi0", "pi05")

PI_SIZES = TinyGemmaSizes(vlm_width=256, expert_width=128, depth=4, num_heads=8, num_kv_heads=2, head_dim=32,
                          vision_width=128, vision_depth=4, vision_heads=4, patch_size=8, vocab_size=256,
                          mlp_ratio=4)
"""π0 / π0.5 at ~6 M parameters (VLM 256×4, expert 128×4, SigLIP 128×4)."""


def _features(size: int, state: int) -> tuple[dict[str, Any], dict[str, Any]]:
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {key: PolicyFeature(type=FeatureType.VISUAL, shape=(3, size, size)) for key in IMAGE_KEYS}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state,))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}


def build(name: str, size: int, state: int, chunk: int, workdir: Path) -> Any:
    """The policy ``name`` (train mode) with the camera policy's inputs."""
    inputs, outputs = _features(size, state)
    max_dim = max(32, state)
    common = {"input_features": inputs, "output_features": outputs, "chunk_size": chunk, "n_action_steps": chunk,
              "max_state_dim": max_dim, "max_action_dim": max_dim, "device": "cpu"}
    torch.manual_seed(0)
    if name == "smolvla":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

        vlm = write_tiny_smolvlm(workdir / "smolvlm", text_width=256, text_depth=4, vision_width=128,
                                 image_size=size, patch_size=8, vocab_words=200)
        # from scratch everything trains (SmolVLA's defaults freeze the pretrained VLM; π0's train all)
        config = SmolVLAConfig(**common, resize_imgs_with_padding=(size, size), vlm_model_name=str(vlm),
                               load_vlm_weights=False, num_vlm_layers=4, num_steps=10,
                               freeze_vision_encoder=False, train_expert_only=False)
        return SmolVLAPolicy(config).train()
    if name == "pi0":
        from lerobot.policies.pi0 import modeling_pi0 as modeling
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
    else:
        from lerobot.policies.pi05 import modeling_pi05 as modeling
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
    config = Config(**common, image_resolution=(size, size), dtype="float32", num_inference_steps=10)
    policy_class = modeling.PI0Policy if name == "pi0" else modeling.PI05Policy
    with tiny_gemma(modeling, PI_SIZES):
        return policy_class(config).train()


def batch_for(policy: Any, batch: int, chunk: int, size: int, state: int, tokens: int = 16) -> dict[str, Any]:
    """A random training batch (images in [0, 1], normalised state and actions, ``tokens`` language tokens)."""
    gen = torch.Generator().manual_seed(0)
    out: dict[str, Any] = {key: torch.rand(batch, 3, size, size, generator=gen) for key in IMAGE_KEYS}
    out["observation.state"] = torch.randn(batch, state, generator=gen)
    out["action"] = torch.randn(batch, chunk, 7, generator=gen)
    out["action_is_pad"] = torch.zeros(batch, chunk, dtype=torch.bool)
    out["observation.language.tokens"] = torch.randint(8, 150, (batch, tokens), generator=gen)
    out["observation.language.attention_mask"] = torch.ones(batch, tokens, dtype=torch.bool)
    return out


def step_time(policy: Any, optimizer: torch.optim.Optimizer, data: dict[str, Any], steps: int) -> float:
    """Seconds per training step over ``steps`` steps."""
    start = time.perf_counter()
    for _ in range(steps):
        loss, _ = policy.forward(data)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=64, help="camera height = width, pixels")
    parser.add_argument("--state", type=int, default=23, help="state length (8 robot + 15 object positions)")
    parser.add_argument("--chunk", type=int, default=16)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_vla_training.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        built = {}
        for name in args.policies:
            policy = build(name, args.size, args.state, args.chunk, Path(tmp))
            optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
            data = batch_for(policy, args.batch, args.chunk, args.size, args.state)
            step_time(policy, optimizer, data, 1)  # warm-up
            built[name] = (policy, optimizer, data)
        times: dict[str, list[float]] = {name: [] for name in built}
        for _ in range(args.repeats):
            for name, (policy, optimizer, data) in built.items():
                times[name].append(step_time(policy, optimizer, data, args.steps))
    best = {name: min(t) for name, t in times.items()}
    params = {name: count_parameters(policy) for name, (policy, _, _) in built.items()}
    base = best.get("smolvla")
    print(f"({args.size} px × 2 cameras, state {args.state}, chunk {args.chunk}, batch {args.batch}, 1 thread, "
          f"best of {args.repeats} × {args.steps} steps)")
    print(f"{'policy':<8} {'params':>10} {'ms/step':>9} {'samples/s':>10}  ratio to smolvla")
    for name, seconds in best.items():
        ratio = f"{seconds / base:6.2f}" if base else "   n/a"
        print(f"{name:<8} {params[name]:>10,} {seconds * 1e3:9.1f} {args.batch / seconds:10.1f}  {ratio}")
    result = {"settings": vars(args) | {"out": str(args.out)}, "params": params, "best_s_per_step": best,
              "all_s_per_step": times}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
