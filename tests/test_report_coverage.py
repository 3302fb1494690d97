"""The page's continuous outcome (Push-T's coverage): per-arm means, paired differences, quoted numbers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from eval_libero.reporting.merge import load_studies
from eval_libero.reporting.render import render_page
from eval_libero.reporting.stats import mean_interval, paired_mean_difference


def test_paired_mean_difference_pairs_by_episode_and_is_antisymmetric() -> None:
    a = {1: 0.9, 2: 0.5, 3: 0.7, 4: 0.2}
    r = {1: 0.8, 2: 0.5, 3: 0.4, 5: 1.0}  # episode 4 / 5 unpaired: left out
    c = paired_mean_difference(a, r)
    assert c.n == 3 and c.delta == pytest.approx((0.1 + 0.0 + 0.3) / 3)
    back = paired_mean_difference(r, a)
    assert back.delta == pytest.approx(-c.delta) and back.interval == pytest.approx((-c.interval[1], -c.interval[0]))
    assert back.p_value == pytest.approx(c.p_value) and 0 < c.p_value < 1
    mean, low, high = mean_interval([0.2, 0.4, 0.6])
    assert mean == pytest.approx(0.4) and low < mean < high and math.isclose(high - mean, mean - low)
    assert paired_mean_difference({1: 0.5}, {1: 0.5}).n == 1 and math.isnan(mean_interval([])[0])


def test_a_coverage_study_renders_means_quoted_rows_and_paired_differences(tmp_path: Path) -> None:
    folder = tmp_path / "toy"
    folder.mkdir()
    spec = {
        "title": "toy Push-T", "kind": "table", "benchmark": "pusht", "metric": "max_coverage", "P": [1],
        "tasks": [0], "inits": [100, 101, 102], "seeds": [0], "references": ["ol"],
        "arms": [{"label": "ol", "method": "ol"}, {"label": "cl", "method": "cl"}],
        "published": {"source": "a paper", "rows": {"Vanilla (paper)": [0.322]}}, "commands": [["--methods", "ol"]],
    }
    (folder / "study.json").write_text(json.dumps(spec))
    lines = []
    for method, covers in (("ol", (0.5, 0.6, 0.7)), ("cl", (0.6, 0.8, 0.7))):
        for init, cover in zip((100, 101, 102), covers, strict=True):
            lines.append(json.dumps({
                "key": f"{method}-{init}", "method": method, "params": {}, "P": 1.0, "task": 0, "init": init,
                "seed": init, "success": False, "steps": 400, "model_calls": 50, "replans": 50, "error": None,
                "max_coverage": cover, "final_coverage": cover / 2,
            }))
    (folder / "results.jsonl").write_text("\n".join(lines) + "\n")
    page = render_page(load_studies(tmp_path), page_dir=tmp_path, plots=False)
    assert "P ∈ {1} px per control step" in page
    assert "| ol | 0.600 [0.352, 0.848] (n=3) |" in page
    assert "| *Vanilla (paper)* | 0.322 |" in page and "quoted, not measured here: a paper" in page
    assert "| cl | +0.100 [" in page and "(n=3) |" in page
    assert "| cl | 0.737 |" in page  # DP's score: mean of min(1, coverage / 0.95)
    final = page[page.index("Mean final coverage"):]
    assert "| ol | 0.300 [0.176, 0.424] (n=3) |" in final  # where the block ended: the records' final_coverage


def test_coverage_curves_average_the_committed_traces_holding_an_early_end(tmp_path: Path) -> None:
    from eval_libero.reporting.merge import load_study
    from eval_libero.reporting.plots import coverage_curves
    from eval_libero.reporting.traces import TRACE_FILE, write_traces

    folder = tmp_path / "curves"
    folder.mkdir()
    spec = {"title": "t", "kind": "table", "benchmark": "pusht", "metric": "max_coverage", "P": [0], "tasks": [0],
            "inits": [0, 1], "seeds": [0], "arms": [{"label": "ol", "method": "ol"}], "commands": []}
    (folder / "study.json").write_text(json.dumps(spec))
    base = {"method": "ol", "params": {}, "P": 0.0, "task": 0, "seed": 0, "model_calls": 1, "replans": 1,
            "error": None, "final_coverage": 0.5}
    records = [{**base, "key": "a", "init": 0, "success": True, "steps": 2, "max_coverage": 0.96},
               {**base, "key": "b", "init": 1, "success": False, "steps": 4, "max_coverage": 0.4}]
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    write_traces(folder / TRACE_FILE, {
        json.dumps([None, "a"]): {"replanned": [True, False], "similarity": [None, None], "age": [0, 1],
                                  "coverage": [0.5, 0.96]},
        json.dumps([None, "b"]): {"replanned": [True] * 4, "similarity": [None] * 4, "age": [0] * 4,
                                  "coverage": [0.1, 0.2, 0.3, 0.4]},
    })
    curve, n = coverage_curves(load_study(folder), "ol", 0.0)
    assert n == 2 and curve == pytest.approx([0.3, 0.58, 0.63, 0.68])


def _block_study(folder: Path, covers: dict[str, list[float]], levels: list[int]) -> None:
    """A Push-T-like study over init states 100–299 (two blocks of 100) with ``covers[method]`` at P = 1, in init
    order (fewer than 200: the rest not yet run)."""
    folder.mkdir(exist_ok=True)
    spec = {"title": "blocks", "kind": "table", "benchmark": "pusht", "metric": "max_coverage", "P": levels,
            "tasks": [0], "inits": list(range(100, 300)), "seeds": [0], "references": ["ol"],
            "arms": [{"label": "ol", "method": "ol"}, {"label": "cl", "method": "cl"}], "commands": []}
    (folder / "study.json").write_text(json.dumps(spec))
    lines = []
    for method, values in covers.items():
        for init, cover in zip(range(100, 300), values, strict=False):
            lines.append(json.dumps({
                "key": f"{method}-{init}", "method": method, "params": {}, "P": 1.0, "task": 0, "init": init,
                "seed": 0, "success": cover >= 0.95, "steps": 400, "model_calls": 50, "replans": 50, "error": None,
                "max_coverage": cover, "final_coverage": cover,
            }))
    (folder / "results.jsonl").write_text("\n".join(lines) + "\n")


def test_a_complete_block_is_read_once_and_its_reading_stays_frozen_as_later_blocks_arrive(tmp_path: Path) -> None:
    ol = [0.5 + 0.004 * (i % 100) for i in range(200)]
    cl = [v + (0.06 if i % 3 else -0.02) for i, v in enumerate(ol)]
    _block_study(tmp_path / "s", {"ol": ol[:100], "cl": cl[:150]}, [1, 2])  # block 2 partly run
    page = render_page(load_studies(tmp_path), page_dir=tmp_path, plots=False)
    assert "Init states 100–199, P=1 (n=100 per arm):" in page
    assert "Init states 200–299" not in page and "Init states 100–199, P=2" not in page  # not complete there
    reading = page[page.index("Init states 100–199, P=1"):]
    reading = reading[:reading.index("\n\n", reading.index("| cl |"))]
    c = paired_mean_difference(dict(enumerate(cl[:100])), dict(enumerate(ol[:100])))
    expected_pb = min(1.0, 2 * c.p_value)  # m = 1 reference × 1 other arm × 2 planned levels
    assert f"| cl | {mean_interval(cl[:100])[0]:.3f} [" in reading
    assert f"{c.delta:+.3f} [{c.interval[0]:+.3f}, {c.interval[1]:+.3f}] p={c.p_value:.2g}, p_B {expected_pb:.2g}" \
        in reading
    assert "p × 2, the comparisons of one outcome the complete study plans" in page
    inside = page[page.index("| method | mean final coverage | traced |"):]
    assert f"| cl | {mean_interval(cl[:100])[0]:.3f} [" in inside and "| 0 | – | – | – | – |" in inside  # no traces
    _block_study(tmp_path / "s", {"ol": ol, "cl": cl}, [1, 2])  # the second block completes
    later = render_page(load_studies(tmp_path), page_dir=tmp_path, plots=False)
    assert reading in later and "Init states 200–299, P=1 (n=100 per arm):" in later
