"""The generated results page: paired statistics, study folders, and the committed page against its data."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from eval_libero.reporting import merge, render, report, runner
from eval_libero.reporting.stats import mcnemar_exact_p, newcombe_paired_interval, paired_comparison

REPO = Path(__file__).resolve().parents[1]


def test_mcnemar_exact_p_matches_the_binomial_tail() -> None:
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(5, 5) == 1.0
    assert mcnemar_exact_p(6, 0) == pytest.approx(2 * 0.5**6)  # 0.03125
    assert mcnemar_exact_p(0, 6) == mcnemar_exact_p(6, 0)
    assert mcnemar_exact_p(9, 2) == pytest.approx(2 * sum(math.comb(11, i) for i in range(3)) / 2**11)
    with pytest.raises(ValueError, match="a_only must be an int >= 0"):
        mcnemar_exact_p(-1, 2)


def test_newcombe_interval_contains_the_difference_is_antisymmetric_and_shrinks_with_n() -> None:
    lo, hi = newcombe_paired_interval(12, 9, 2, 21)
    assert lo < (9 - 2) / 44 < hi and lo >= -1 and hi <= 1
    mlo, mhi = newcombe_paired_interval(12, 2, 9, 21)
    assert (mlo, mhi) == pytest.approx((-hi, -lo))
    wide = newcombe_paired_interval(5, 3, 1, 1)
    narrow = newcombe_paired_interval(50, 30, 10, 10)
    assert narrow[1] - narrow[0] < wide[1] - wide[0]
    assert newcombe_paired_interval(10, 0, 0, 0) == pytest.approx((0.0, 0.0), abs=0.35)  # no discordant pair
    assert newcombe_paired_interval(0, 0, 0, 0) == (-1.0, 1.0)


def test_newcombe_interval_covers_about_95_percent_of_simulated_paired_studies() -> None:
    rng = random.Random(0)
    p_a, p_r, n, covered, trials = 0.6, 0.45, 100, 0, 400
    for _ in range(trials):
        counts = [0, 0, 0, 0]
        for _ in range(n):
            a, r = rng.random() < p_a, rng.random() < p_r
            counts[(not a) * 2 + (not r)] += 1  # both, a_only, r_only, neither
        lo, hi = newcombe_paired_interval(*counts)
        covered += lo <= p_a - p_r <= hi
    assert 0.91 <= covered / trials <= 0.99


def test_paired_comparison_uses_only_the_episodes_both_completed() -> None:
    a = {1: True, 2: True, 3: False, 4: True}
    r = {1: True, 2: False, 3: True, 5: False}
    c = paired_comparison(a, r)
    assert (c.both, c.a_only, c.r_only, c.neither, c.n) == (1, 1, 1, 0, 3)
    assert c.delta == 0.0 and c.p_value == 1.0


def _record(method: str, P: float, task: int, init: int, success: bool, error: str | None = None, **params: object):
    return {
        "key": json.dumps([method, sorted(params.items()), P, task, init, 0]),
        "method": method, "params": params, "P": P, "task": task, "init": init, "seed": 1000 + init,
        "success": success, "error": error, "steps": 10, "model_calls": 2, "replans": 1, "trace": {"x": [1]},
    }


def _study(folder: Path, records: list[dict], **spec: object) -> Path:
    folder.mkdir(parents=True)
    base = {
        "title": "Main table", "kind": "table", "main": True, "purpose": "What it shows.",
        "arms": [{"label": m, "method": m} for m in ("ol", "cl", "sg+ac")],
        "P": [0, 1], "tasks": [0], "inits": [10, 11, 12, 13], "seeds": [0], "references": ["ol", "cl"],
        "commands": [["--methods", "ol", "cl", "sg+ac"]],
    }
    (folder / "study.json").write_text(json.dumps({**base, **spec}))
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return folder


def test_page_reports_paired_differences_errors_and_incomplete_cells(tmp_path: Path) -> None:
    records = [_record("ol", p, 0, i, i % 2 == 0) for p in (0, 1) for i in range(10, 14)]
    records += [_record("cl", p, 0, i, True) for p in (0, 1) for i in range(10, 14)]
    records += [_record("sg+ac", 0, 0, i, True) for i in range(10, 13)]
    records += [_record("sg+ac", 0, 0, 13, False, error="RuntimeError: boom")]
    _study(tmp_path / "results" / "main", records)
    page = render.render_page(merge.load_studies(tmp_path / "results"), tmp_path, plots=False)
    assert "| ol | 50 % [15, 85] (2/4) | 50 % [15, 85] (2/4) |" in page
    assert "| cl | 100 % [51, 100] (4/4) | 100 % [51, 100] (4/4) |" in page
    assert "(3/3), 1 err" in page  # the error is counted apart, not as a failure
    assert "| cl | +50 [" in page and "(n=4)" in page  # cl vs ol, paired on the 4 episodes of each P
    assert "24 planned" in page and "sg+ac @ P=0: 3/4" in page and "1 not started" in page
    assert "**incomplete**" in page
    assert "BID beats vanilla" not in page  # no bid arm: the claim is not checked
    assert "- P=0, against ol: no detectable difference: cl (+50, Holm 1), sg+ac (+33, Holm 1)." in page  # generated


def test_an_arm_planned_on_fewer_init_states_is_complete_at_its_own_n(tmp_path: Path) -> None:
    records = [_record(m, p, 0, i, True) for m in ("ol", "cl") for p in (0, 1) for i in range(10, 14)]
    records += [_record("sg+ac", p, 0, i, True) for p in (0, 1) for i in (10, 11)]
    arms = [{"label": "ol", "method": "ol"}, {"label": "cl", "method": "cl"},
            {"label": "sg+ac", "method": "sg+ac", "inits": [10, 11]}]
    _study(tmp_path / "results" / "main", records, arms=arms)
    page = render.render_page(merge.load_studies(tmp_path / "results"), tmp_path, plots=False)
    assert "20 of 20 planned episodes have an outcome (complete); 6 of 6 cells complete" in page
    assert "sg+ac: init states 10–11, 2 per cell" in page
    arms[2]["inits"] = [10, 20]  # not the study's init states
    (tmp_path / "results" / "main" / "study.json").write_text(json.dumps({
        **json.loads((tmp_path / "results" / "main" / "study.json").read_text()), "arms": arms}))
    with pytest.raises(ValueError, match=r"arm 'sg\+ac': inits must be a non-empty list of the study's init"):
        merge.load_studies(tmp_path / "results")


def test_a_record_matching_two_arms_and_a_bad_plan_are_refused(tmp_path: Path) -> None:
    arms = [{"label": "sg", "method": "sg", "params": {"w": 1.0}}, {"label": "sg dt", "method": "sg",
                                                                    "params": {"delta_t": 1}}]
    _study(tmp_path / "r" / "s", [_record("sg", 1, 0, 10, True, w=1.0, delta_t=1)], arms=arms)
    with pytest.raises(ValueError, match="matches arms"):
        merge.load_studies(tmp_path / "r")
    bad = tmp_path / "b" / "s"
    bad.mkdir(parents=True)
    (bad / "study.json").write_text(json.dumps({"title": "x"}))
    with pytest.raises(ValueError, match="missing key 'kind'"):
        merge.load_study(bad)


def test_export_trims_records_keeps_the_current_one_per_key_and_skips_a_torn_line(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    first, second = _record("ol", 0, 0, 10, False), _record("ol", 0, 0, 10, True)
    (run / "results.jsonl").write_text(json.dumps(first) + "\n" + json.dumps(second) + "\n" + '{"key": [')
    study = _study(tmp_path / "results" / "main", [])
    assert merge.export_records([run], study) == 1
    (kept,) = [json.loads(line) for line in (study / "results.jsonl").read_text().splitlines()]
    assert kept["success"] is True and "trace" not in kept and set(kept) <= set(merge.KEPT_FIELDS)
    other = tmp_path / "other"  # the same episode key from another run setup (another policy) is kept apart
    other.mkdir()
    (other / "results.jsonl").write_text(json.dumps({**first, "setup": "b"}) + "\n")
    assert merge.export_records([run, other], study) == 2


def test_export_merges_into_the_committed_records_and_never_drops_one(tmp_path: Path) -> None:
    study = _study(tmp_path / "results" / "main", [_record("ol", 0, 0, 10, True), _record("ol", 0, 0, 11, False)])
    run = tmp_path / "run"  # a fresh clone's run folder holds only what ran there
    run.mkdir()
    (run / "results.jsonl").write_text(json.dumps(_record("ol", 0, 0, 11, True)) + "\n"
                                       + json.dumps(_record("ol", 0, 0, 12, True)) + "\n")
    assert merge.export_records([run], study) == 3
    by_init = {r["init"]: r["success"] for r in map(json.loads, (study / "results.jsonl").read_text().splitlines())}
    assert by_init == {10: True, 11: True, 12: True}  # kept, replaced by the run's record, added


def test_export_keeps_each_records_platform_and_the_page_says_which_ran_them(tmp_path: Path) -> None:
    from eval_libero.run.records import platform_id, platform_info

    info = platform_info()
    assert {"cpu", "torch", "numpy", "mujoco", "python", "cuda"} <= set(info) and platform_id(info) == platform_id()
    assert platform_id({**info, "cpu": "another CPU"}) != platform_id(info)
    study = _study(tmp_path / "results" / "main", [_record("ol", 0, 0, 10, True)])  # an older record: none
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.jsonl").write_text(json.dumps({**_record("ol", 0, 0, 11, True), "platform": platform_id()}) + "\n")
    (run / "run_config.json").write_text(json.dumps({"platform": {"id": platform_id(), **info}}))
    assert merge.export_records([run], study) == 2
    assert json.loads((study / merge.PLATFORM_FILE).read_text()) == {platform_id(): info}
    page = render.render_page(merge.load_studies(tmp_path / "results"), tmp_path, plots=False)
    assert f"Records by platform: `{platform_id()}` ({info['cpu']}, torch {info['torch']}" in page
    assert "not recorded (written before records carried it): 1." in page


def test_check_fails_when_the_page_is_stale_and_passes_after_regeneration(tmp_path: Path) -> None:
    _study(tmp_path / "results" / "main", [_record("ol", 0, 0, 10, True)])
    page = tmp_path / "RESULTS.md"
    args = ["--results", str(tmp_path / "results"), "--page", str(page)]
    assert report.main([*args, "--check"]) == 1
    assert report.main(args) == 0
    assert (tmp_path / "results" / "main" / "success_vs_P.png").is_file()
    assert report.main([*args, "--check"]) == 0


def test_arms_from_another_study_pair_across_studies_and_the_check_compares_matching_records(tmp_path: Path) -> None:
    results = tmp_path / "results"
    main = [_record(m, 1, 0, i, i != 10) for m in ("ol", "cl") for i in range(10, 14)]
    _study(results / "main", main, arms=[{"label": m, "method": m} for m in ("ol", "cl")], commands=[])
    def timed(record: dict, latency: float) -> dict:  # a real-time record: its latency is part of its key
        return {**record, "key": json.dumps([*json.loads(record["key"]), latency]), "realtime": {"latency_ms": latency}}

    rt = [timed(_record("ol", 1, 0, i, i not in (10, 11)), 100.0) for i in range(10, 14)]
    rt += [timed(_record("ol", 1, 0, i, i != 10), 0.0) for i in (10, 11)]
    rt[-1]["steps"] = 11  # one L = 0 record with another step count
    _study(
        results / "rt", rt, kind="sweep", P=[1], references=["ol L=0"], overlay=True,
        arms=[{"label": "ol L=0", "method": "ol", "from": "main", "x": 0.0},
              {"label": "ol L=100", "method": "ol", "where": {"realtime.latency_ms": 100.0}}],
        groups=[{"title": "ol", "param": "realtime.latency_ms", "arms": ["ol L=0", "ol L=100"]}],
        check_against={"study": "main", "where": {"realtime.latency_ms": 0.0}, "text": "L = 0 against main"},
    )
    studies = merge.load_studies(results)
    assert len(studies["rt"].outcomes("ol L=0", 1.0)) == 4  # main's ol records only, not rt's own L = 0 ones
    assert len(studies["rt"].outcomes("ol L=100", 1.0)) == 4
    page = render.render_page(studies, tmp_path, plots=True)
    assert "| ol L=100 | 1 | 50 % [15, 85] (2/4) | -25 [" in page  # paired with main's ol on the 4 episodes
    assert "L = 0 against main: 2 episodes are in both; 2 have the same outcome and 1 the same" in page
    assert (results / "rt" / "sweeps.png").is_file()
    assert "- P=1, against ol L=0: no detectable difference: ol L=100 (-25, Holm 1)." in page
    assert "realtime`: 8 of 8" not in page and "`rt`: 8 of 8 planned episodes" in page
    (results / "rt" / "study.json").write_text(
        json.dumps({**json.loads((results / "rt" / "study.json").read_text()),
                    "arms": [{"label": "ol L=0", "method": "ol", "from": "nowhere"}]})
    )
    with pytest.raises(ValueError, match="takes its records from 'nowhere'"):
        merge.load_studies(results)


def test_a_table_study_shows_its_reproduction_check_against_the_study_it_pairs_with(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _study(results / "main", [_record("ol", 1, 0, i, i != 10) for i in range(10, 14)],
           arms=[{"label": "ol", "method": "ol"}], references=["ol"], commands=[])
    rerun = [_record("ol", 1, 0, i, i != 10) for i in (10, 11)]
    rerun[1]["steps"] = 11
    _study(results / "report", [*rerun, _record("cl", 1, 0, 10, True)], P=[1], main=False,
           references=["ol"], arms=[{"label": "ol", "method": "ol", "from": "main"}, {"label": "cl", "method": "cl"}],
           check_against={"study": "main", "where": {"method": "ol"}, "text": "OL rerun"})
    page = render.render_page(merge.load_studies(results), tmp_path, plots=False)
    assert "Check — OL rerun: 2 episodes are in both; 2 have the same outcome and 1 the same" in page


def test_the_matrix_pairs_each_method_with_the_reference_in_the_same_column(tmp_path: Path) -> None:
    def timed(record: dict, latency: float) -> dict:
        return {**record, "key": json.dumps([*json.loads(record["key"]), latency]), "realtime": {"latency_ms": latency}}

    records = [timed(_record("ol", 1, 0, i, i < 12), 100.0) for i in range(10, 14)]  # ol L=100: 2/4
    records += [timed(_record("ol", 1, 0, i, True), 0.0) for i in range(10, 14)]  # ol L=0: 4/4
    records += [timed(_record("cl", 1, 0, i, True), 100.0) for i in range(10, 14)]  # cl L=100: 4/4
    records += [timed(_record("cl", 1, 0, i, i < 11), 0.0) for i in range(10, 14)]  # cl L=0: 1/4
    arms = [{"label": f"{m} L={L}", "method": m, "where": {"realtime.latency_ms": float(L)}}
            for m in ("ol", "cl") for L in (0, 100)]
    matrix = {"title": "At each latency", "rows": ["ol", "cl"], "columns": ["L=0", "L=100"], "reference": "ol",
              "text": "Against OL at the same L."}
    _study(tmp_path / "r" / "rt", records, kind="sweep", P=[1], references=["ol L=0"], arms=arms, matrix=matrix,
           groups=[{"title": m, "param": "realtime.latency_ms", "arms": [f"{m} L=0", f"{m} L=100"]} for m in
                   ("ol", "cl")])
    page = render.render_page(merge.load_studies(tmp_path / "r"), tmp_path, plots=False)
    assert "| ol | 100 % [51, 100] (4/4) | 50 % [15, 85] (2/4) |" in page
    assert "| cl | 25 % [5, 70] (1/4) | 100 % [51, 100] (4/4) |" in page
    assert "| cl | -75 [" in page and "| +50 [" in page  # cl vs ol at L=0, and at L=100: not vs ol L=0 (+0)
    assert "- L=100, against ol L=100: no detectable difference: cl (+50, Holm 0.5)." in page
    bad = {**matrix, "rows": ["ol", "sg"]}
    _study(tmp_path / "b" / "rt", records, kind="sweep", P=[1], arms=arms, matrix=bad, groups=[])
    with pytest.raises(ValueError, match=r"matrix names arms it does not have: \['sg L=0', 'sg L=100'\]"):
        render.render_page(merge.load_studies(tmp_path / "b"), tmp_path, plots=False)


def test_committed_results_page_is_generated_from_the_committed_records() -> None:
    studies = merge.load_studies(REPO / "docs" / "results")
    expected = render.render_page(studies, REPO / "docs", plots=False)
    current = (REPO / "docs" / "RESULTS.md").read_text(encoding="utf-8")
    assert current == expected, (
        "docs/RESULTS.md is out of date with docs/results/: run `python -m eval_libero.reporting.report`"
    )


def test_run_seeds_each_command_from_the_study_and_its_reference_study(tmp_path: Path, monkeypatch) -> None:
    """``report run``: every command resumes from the study's committed records, then from its reference study's
    (the investigation's default-valued arms are the main table's episodes), in that order."""
    results = tmp_path / "results"
    _study(results / "main", [_record("ol", 1, 0, 10, True)])
    _study(results / "inv", [_record("sg", 1, 0, 10, True)], kind="sweep", reference_study="main",
           commands=[["--methods", "sg"], ["--methods", "ac"]])
    calls: list[list[str]] = []
    monkeypatch.setattr(runner.subprocess, "call", lambda args: calls.append(args) or 0)
    monkeypatch.chdir(tmp_path)
    assert runner.run_study("inv", None, results) == 0
    assert len(calls) == 2
    for args in calls:
        i = args.index("--resume-from")
        assert args[i + 1 : i + 3] == [str(results / "inv" / "results.jsonl"), str(results / "main" / "results.jsonl")]


def _rendered_figures(results: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> list:
    """Render the page with plots and return its figures in drawing order (closed as usual: a closed figure can
    still be inspected). Any warning while plotting fails, e.g. matplotlib's "No artists with labels"."""
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures: list = []
    real_close = plt.close
    with monkeypatch.context() as m, warnings.catch_warnings():
        m.setattr(plt, "close", lambda fig: (figures.append(fig), real_close(fig)))
        warnings.simplefilter("error")
        render.render_page(merge.load_studies(results), tmp_path, plots=True)
    return figures


def test_a_sweep_panel_keeps_every_planned_tick_and_an_empty_panel_gets_no_legend(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    results = tmp_path / "results"
    records = [_record("sg", 1, 0, i, i != 10, w=1.0) for i in range(10, 14)]
    _study(
        results / "inv", records, kind="sweep", P=[1], references=[], commands=[],
        arms=[{"label": f"sg w={w}", "method": "sg", "params": {"w": w}} for w in (0.5, 1.0, 2.0)]
        + [{"label": f"ac τ={t}", "method": "ac", "params": {"tau": t}} for t in (0.97, 0.99)],
        groups=[{"title": "SG w", "param": "w", "arms": ["sg w=0.5", "sg w=1.0", "sg w=2.0"]},
                {"title": "AC τ", "param": "tau", "arms": ["ac τ=0.97", "ac τ=0.99"]}],
    )
    sg_ax, ac_ax = _rendered_figures(results, tmp_path, monkeypatch)[-1].axes
    assert [t.get_text() for t in sg_ax.get_xticklabels()] == ["0.5", "1.0", "2.0"]  # unrun arms keep ticks
    assert sg_ax.get_legend() is not None and ac_ax.get_legend() is None
    assert any(t.get_text() == "no records yet" for t in ac_ax.texts)


def test_reference_lines_draw_the_reference_over_the_sweeps_episodes_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    results = tmp_path / "results"
    main = [_record("ol", 1, 0, i, i < 14) for i in range(10, 18)]  # 10–13 succeed, 14–17 fail
    _study(results / "main", main, P=[1], arms=[{"label": "ol", "method": "ol"}], references=["ol"], order=1)
    _study(
        results / "inv", order=2, records=[_record("sg", 1, 0, i, i == 10, w=2.0) for i in range(10, 14)],
        kind="sweep", P=[1],
        reference_study="main", references=["ol"], reference_lines=True, commands=[], main=False,
        arms=[{"label": "sg w=2.0", "method": "sg", "params": {"w": 2.0}}],
        groups=[{"title": "SG w", "param": "w", "arms": ["sg w=2.0"]}],
    )
    (ax,) = _rendered_figures(results, tmp_path, monkeypatch)[-1].axes
    dashed = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert [line.get_label() for line in dashed] == ["ol, same episodes (n=4)"]  # main's 8 cut to the sweep's 4
    assert list(dashed[0].get_ydata()) == [1.0, 1.0]


def test_holm_adjusts_step_down_and_interval_and_test_must_agree_for_a_verdict() -> None:
    from eval_libero.reporting.stats import agreed_direction, holm_adjust

    adjusted = holm_adjust([0.01, 0.04, float("nan"), 0.03, 0.5])
    assert adjusted[0] == pytest.approx(0.04) and adjusted[3] == pytest.approx(0.09)
    assert adjusted[1] == pytest.approx(0.09) and adjusted[4] == pytest.approx(0.5)  # monotone
    assert math.isnan(adjusted[2])
    assert holm_adjust([0.3, 0.6]) == [0.6, 0.6]
    assert agreed_direction((0.01, 0.2), 0.01) == 1 and agreed_direction((-0.3, -0.1), 0.001) == -1
    assert agreed_direction((-0.1, 0.1), 0.5) == 0
    assert agreed_direction((0.001, 0.2), 0.052) == 2  # the interval excludes 0, the exact test does not: at the margin
    assert agreed_direction((-0.01, 0.2), 0.04) == 2


def test_run_skips_a_command_its_run_folder_marks_complete_and_reruns_it_when_that_changes(
    tmp_path: Path, monkeypatch
) -> None:
    """A command that ended with status 0 and no error record is not started again; one whose records file changed
    since, or whose latest record of an episode is an error (a resume retries it), is."""
    results = tmp_path / "results"
    _study(results / "s", [], commands=[["--methods", "ol"], ["--methods", "cl"]])
    calls: list[list[str]] = []
    errors = {"cl": "RuntimeError: boom"}

    def fake_call(args: list[str]) -> int:
        calls.append(args)
        out = Path(args[args.index("--out") + 1])
        out.mkdir(parents=True, exist_ok=True)
        method = args[args.index("--methods") + 1]
        record = _record(method, 1, 0, 10, True, error=errors.get(method))
        (out / "results.jsonl").write_text(json.dumps(record) + "\n")
        return 0

    monkeypatch.setattr(runner.subprocess, "call", fake_call)
    monkeypatch.chdir(tmp_path)
    assert runner.run_study("s", None, results) == 0 and len(calls) == 2
    assert (tmp_path / "runs/studies/s/0" / runner.DONE_FILE).is_file()
    assert not (tmp_path / "runs/studies/s/1" / runner.DONE_FILE).exists()  # its episode ended in an error
    calls.clear()
    assert runner.run_study("s", None, results) == 0
    assert [c[c.index("--methods") + 1] for c in calls] == ["cl"]  # the complete command is skipped
    assert len(merge.read_records(results / "s" / "results.jsonl")) == 2  # and its records still exported
    with open(tmp_path / "runs/studies/s/0/results.jsonl", "a") as f:
        f.write(json.dumps(_record("ol", 1, 0, 11, True)) + "\n")  # the folder changed after it was marked
    calls.clear()
    errors.clear()
    assert runner.run_study("s", None, results) == 0
    assert [c[c.index("--methods") + 1] for c in calls] == ["ol", "cl"]
