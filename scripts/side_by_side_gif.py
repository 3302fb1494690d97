"""Episode videos side by side as one looping GIF, each panel labelled, for the docs.

Reads the MP4s ``sgac-eval --video`` writes (``OUT/videos/*.mp4``), keeps every ``--every``-th frame, scales each
panel to ``--size`` px, writes a caption bar (label and control step) under each panel, and holds the last frame of
a shorter episode until the longest ends::

    sgac-eval --config docs/results/pusht_table1/paper.yaml --policy pusht --P 1 --first-init 0 --episodes 1 \
        --seeds 0 --methods ol cl sg sg+ac --video --workers 1 --out runs/video
    V=runs/video/videos S=P1_task0_init0_seed2968811710.mp4
    python scripts/side_by_side_gif.py "$V/ol_$S=OL" "$V/cl_$S=CL" "$V/sg_$S=SG w=2.23" "$V/sg+ac_$S=SG+AC (paper)" \
        --every 4 --size 128 --fps 10 --out docs/results/pusht_policy/episode_dev0_P1.gif
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

CAPTION_PX = 18
PALETTE_COLOURS = 32  # flat-shaded scenes: a small palette keeps the GIF small


def read_frames(path: Path) -> list[np.ndarray]:
    """All frames of an MP4 as (H, W, 3) uint8 RGB arrays."""
    import av

    with av.open(str(path)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


def compose(panels: list[tuple[str, list[np.ndarray]]], every: int, size: int) -> list[Image.Image]:
    """One image per kept step: the panels left to right, each with its caption (label, step)."""
    length = max(len(frames) for _, frames in panels)
    out = []
    for step in range(0, length, every):
        canvas = Image.new("RGB", (size * len(panels), size + CAPTION_PX), "white")
        draw = ImageDraw.Draw(canvas)
        for k, (label, frames) in enumerate(panels):
            image = Image.fromarray(frames[min(step, len(frames) - 1)]).resize((size, size), Image.BILINEAR)
            canvas.paste(image, (k * size, 0))
            draw.text((k * size + 4, size + 3), f"{label}  step {min(step, len(frames) - 1)}", fill="black")
        out.append(canvas.quantize(colors=PALETTE_COLOURS, method=Image.Quantize.MEDIANCUT))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("videos", nargs="+", help="PATH=LABEL, one per panel, left to right")
    parser.add_argument("--every", type=int, default=2, help="keep every k-th frame (k >= 1)")
    parser.add_argument("--size", type=int, default=192, help="panel side, px")
    parser.add_argument("--fps", type=float, default=10.0, help="frames per second of the GIF")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.every < 1 or args.size < 16 or args.fps <= 0:
        parser.error(f"--every >= 1, --size >= 16 and --fps > 0 required, got {args.every}, {args.size}, {args.fps}")
    panels = []
    for spec in args.videos:
        path, sep, label = spec.partition("=")
        if not sep or not Path(path).is_file():
            parser.error(f"videos: expected PATH=LABEL with an existing PATH, got {spec!r}")
        panels.append((label, read_frames(Path(path))))
    images = compose(panels, args.every, args.size)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        args.out, save_all=True, append_images=images[1:], duration=int(1000 / args.fps), loop=0, optimize=True
    )
    print(f"{args.out}: {len(images)} frames, {args.out.stat().st_size / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
