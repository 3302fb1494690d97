"""The Push-T diagnostics the findings page cites: the action diagnostic's per-episode metrics and its refusal of
reporting states, and the side-by-side GIF of episode videos."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from PIL import Image

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_action_metrics_on_a_synthetic_episode() -> None:
    diag = _load("pusht_action_diagnostic")
    drift = 1.0
    head = {"init": 7, "block": np.array([100.0, 100.0, 0.0]), "coverage": 0.05}
    rows = []
    for t in range(1, 5):
        # targets 10 px to the right of the agent, the agent moves 3 px per step, the block only drifts
        agent = np.array([3.0 * t, 0.0])
        block = np.array([100.0 + drift * t, 100.0 + drift * t, 0.0])
        rows.append({"action": agent + [10.0, 0.0], "agent": agent, "block": block, "coverage": 0.1 * t})
    rows[-1]["action"] = np.array([600.0, 0.0])  # one target outside the arena
    m = diag._metrics([head, *rows], drift)
    assert m["init"] == 7 and m["steps"] == 4
    assert m["pushed"] == pytest.approx(0.0)  # the drift alone is not a push
    assert m["path"] == pytest.approx(9.0)  # three 3-px moves between the four logged agent positions
    assert m["outside"] == pytest.approx(0.25)
    assert m["lead"] == pytest.approx((10 + 10 + 10 + (600 - 12)) / 4)
    assert m["max_coverage"] == pytest.approx(0.4) and m["final_coverage"] == pytest.approx(0.4)
    # the reset state counts towards the max, as in the records: a block pushed off a goal it started on
    m = diag._metrics([{**head, "coverage": 0.9}, *rows], drift)
    assert m["max_coverage"] == pytest.approx(0.9) and m["final_coverage"] == pytest.approx(0.4)


def test_action_diagnostic_refuses_reporting_states_before_any_work(tmp_path: Path) -> None:
    diag = _load("pusht_action_diagnostic")
    with pytest.raises(SystemExit):
        diag.main(["--seeds", "95-120", "--out", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()


def test_side_by_side_gif_holds_the_shorter_episode(tmp_path: Path) -> None:
    gif = _load("side_by_side_gif")
    short = [np.full((8, 8, 3), 10 * k, np.uint8) for k in range(3)]
    long = [np.full((8, 8, 3), 200, np.uint8) for _ in range(5)]
    images = gif.compose([("a", short), ("b", long)], every=2, size=16)
    assert len(images) == 3  # steps 0, 2, 4
    assert all(im.size == (32, 16 + gif.CAPTION_PX) for im in images)
    last = np.asarray(images[-1].convert("RGB"))
    assert np.allclose(last[2:14, 2:14], 20, atol=8)  # panel a holds its last frame (value 20)


def test_side_by_side_gif_refuses_a_missing_video(tmp_path: Path) -> None:
    gif = _load("side_by_side_gif")
    with pytest.raises(SystemExit):
        gif.main([f"{tmp_path / 'missing.mp4'}=A", "--out", str(tmp_path / "x.gif")])
    assert not (tmp_path / "x.gif").exists()


def test_side_by_side_gif_writes_a_looping_gif(tmp_path: Path) -> None:
    from eval_libero.sim.video import write_video

    gif = _load("side_by_side_gif")
    frames = [np.full((16, 16, 3), 40 * k, np.uint8) for k in range(4)]
    video = write_video(frames, tmp_path / "ep.mp4", fps=10)
    out = tmp_path / "ep.gif"
    assert gif.main([f"{video}=OL", f"{video}=CL", "--every", "1", "--size", "32", "--out", str(out)]) == 0
    with Image.open(out) as image:
        assert image.n_frames == 4 and image.size == (64, 32 + gif.CAPTION_PX)
