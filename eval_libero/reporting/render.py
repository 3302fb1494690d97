"""The markdown of docs/RESULTS.md, from the studies' records alone (:func:`render_page`).

Per study: completeness (planned episodes with an outcome, cells complete / partly run / not started, committed
sizes, platforms), then its tables — success per arm and P with the 95 % Wilson interval, and the paired difference
to each reference (Newcombe interval, exact McNemar p; :mod:`eval_libero.reporting.stats`), with a continuous
``metric`` its means and paired t intervals — and the lines "in words" generated from those intervals ("better" /
"worse": the paired interval excludes 0); a continuous-outcome study with several blocks of 100 init states also
its frozen per-block readings (:func:`_block_readings`), which a hand-written page can quote as they never change.
Sweeps add their groups and ``matrix``; studies with committed traces
their replans, freshness and similarity (:mod:`eval_libero.reporting.traces`); every study its model compute per
control step. The page ends with the paper's published numbers and claims, which are data in one place
(:data:`PAPER_TABLES`, :data:`PAPER_CLAIMS`, :data:`PAPER_SENSITIVITY`), checked on the main study's paired episodes.

Invariant: no number on the page is typed by hand except the quoted published ones, and the text does not depend on
whether the figures (:mod:`eval_libero.reporting.plots`) are drawn.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eval_libero.reporting.merge import read_platforms, record_identity, reference_study_of
from eval_libero.reporting.plots import plot_coverage, plot_phases, plot_sweep, plot_table
from eval_libero.reporting.provenance import order_line
from eval_libero.reporting.stats import (
    PairedComparison,
    PairedMean,
    agreed_direction,
    holm_adjust,
    mean_interval,
    paired_comparison,
    paired_mean_difference,
)
from eval_libero.reporting.study import FROM_STUDY, Arm, Study, episode_id, record_value
from eval_libero.reporting.summary import wilson_interval
from eval_libero.reporting.traces import PHASES, TRACE_FILE, phase_stats

__all__ = ["PAGE", "PAPER_CLAIMS", "PAPER_SENSITIVITY", "PAPER_TABLES", "Claim", "PaperTable", "render_page"]

PAGE = Path("docs/RESULTS.md")
"""The page (the CLI's ``--page`` default); plots are linked relative to its folder."""


@dataclass(frozen=True)
class PaperTable:
    """One of the paper's tables, its numbers quoted on the page; its claims are :data:`PAPER_CLAIMS`."""

    name: str
    """What the claims call it, e.g. ``"Table 1"``."""
    quoting: str
    """What the table is, up to its numbers."""
    levels: tuple[float, ...]
    """The P of each quoted value, in the paper's units."""
    rows: tuple[tuple[str, tuple[float, ...]], ...]
    """(row name, success rate as a fraction at each of :attr:`levels`)."""
    percent: bool
    """Quote each value as a percentage with its P; else as fractions (3 decimals) followed by the P once."""
    checking: str
    """How its claims are checked here, after its numbers."""

    def __post_init__(self) -> None:
        for name, values in self.rows:
            if len(values) != len(self.levels):
                raise ValueError(f"paper table {self.name!r}, row {name!r}: {len(values)} values for "
                                 f"{len(self.levels)} levels")

    def paragraph(self) -> str:
        """The page's paragraph: :attr:`quoting`, the rows' numbers, :attr:`checking`."""
        levels = ", ".join(f"{p:g}" for p in self.levels)

        def quote(values: tuple[float, ...]) -> str:
            if self.percent:
                return ", ".join(f"{100 * v:.1f} % at P = {p:g}" for v, p in zip(values, self.levels, strict=True))
            return ", ".join(f"{v:.3f}" for v in values) + f" at P = {levels}"

        return self.quoting + "; ".join(f"{name} {quote(values)}" for name, values in self.rows) + self.checking


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims, checked on the main study's paired episodes: arm ``arm`` against arm ``against``
    (labels of the main study's arms; a claim whose arms the main study lacks is left off the page)."""

    table: str
    """The :attr:`PaperTable.name` of the table the claim is drawn from."""
    arm: str
    against: str
    text: str
    """The claim in words, e.g. ``"SG + AC beats vanilla"``."""


PAPER_TABLES: tuple[PaperTable, ...] = (
    PaperTable(  # So et al., Table 1 (Push-T, mean ± s.d. over 3 seeds × 100 episodes; the means quoted)
        name="Table 1",
        quoting="The paper's Table 1 (Push-T, a moving T-block, mean ± s.d. over 3 × 100 episodes), quoted: ",
        levels=(0, 1, 2, 3),
        rows=(
            ("Vanilla", (0.496, 0.322, 0.231, 0.204)),
            ("EMA", (0.456, 0.306, 0.229, 0.204)),
            ("BID", (0.652, 0.454, 0.236, 0.200)),
            ("SG + AC (ours)", (0.819, 0.718, 0.413, 0.261)),
        ),
        percent=False,
        checking=". Its claims, checked on this harness's paired episodes (\"better\"/\"worse\": the 95 % interval of "
        "the paired difference excludes 0; in brackets the difference and its interval, percentage points):",
    ),
    PaperTable(  # So et al., the LIBERO table (pi0 and OpenVLA-OFT on moving-target LIBERO)
        name="LIBERO",
        quoting="The paper's LIBERO table (π0 and OpenVLA-OFT on moving-target LIBERO, quoted; the paper prints the "
        "same numbers for both models): ",
        levels=(1, 5),
        rows=(
            ("open loop", (0.820, 0.122)),
            ("closed loop", (0.734, 0.144)),
            ("SG + AC (ours)", (0.838, 0.199)),
        ),
        percent=True,
        checking=". Its claims, checked here with the built-in DiffusionPolicy (another policy; P is this harness's "
        "plate speed in cm/s, and the paper's LIBERO scale may differ):",
    ),
)
"""The paper's tables the page quotes, in page order."""

PAPER_CLAIMS: tuple[Claim, ...] = (
    Claim("Table 1", "sg+ac", "ol", "SG + AC beats vanilla"),
    Claim("Table 1", "bid", "ol", "BID beats vanilla"),
    Claim("Table 1", "ema", "ol", "EMA is not better than vanilla"),
    Claim("Table 1", "sg+ac", "bid", "SG + AC beats BID"),
    Claim("LIBERO", "cl", "ol", "closed loop is worse than open loop"),
    Claim("LIBERO", "sg+ac", "ol", "SG + AC beats open loop"),
    Claim("LIBERO", "sg+ac", "cl", "SG + AC beats closed loop"),
)
"""The paper's claims the page checks, each under its table, in page order."""

PAPER_SENSITIVITY = (
    "The paper's sensitivity claim (its sensitivity figure: EMA's best λ varies, AC is robust to τ), on the "
    "investigation's episodes:"
)
"""The lead of the sensitivity lines (the arms compared are each study's ``sensitivity`` entries)."""


COMPUTE_REFERENCE = "cl"
"""The arm label the compute table divides by (``× CL``: closed loop, one call per control step), where a study has
an arm of that label."""

def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.0f} %"


def _cell(successes: int, n: int) -> str:
    if n == 0:
        return "–"
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] ({successes}/{n})"


def _delta(c: PairedComparison) -> str:
    """``"+5 [-3, +12]"``: the paired difference and its 95 % interval, percentage points."""
    lo, hi = c.interval
    return f"{100 * c.delta:+.0f} [{100 * lo:+.0f}, {100 * hi:+.0f}]"


def _diff(c: PairedComparison, holm: float | None = None) -> str:
    """The paired difference, its interval and exact p, and the Holm-adjusted p when the comparison is one of a
    family (``None``: a single comparison)."""
    if c.n == 0:
        return "–"
    adjusted = "" if holm is None else f", Holm {holm:.2g}"
    return f"{_delta(c)} p={c.p_value:.2g}{adjusted} (n={c.n})"


VERDICTS = ("better", "worse", "at the margin", "no detectable difference")
"""The words of the generated findings: *better* / *worse* when the 95 % interval excludes 0 and the test's p < 0.05
agree, *at the margin* when one of them excludes "no difference" and the other does not."""


WORDS = ("better / worse: the 95 % interval excludes 0 and the test's p < 0.05, before any correction; at the margin: "
         "one of the two does and the other does not; Holm: the p adjusted for the study's comparisons")


def _verdict(interval: tuple[float, float], p_value: float) -> str:
    return {1: "better", -1: "worse", 0: "no detectable difference", 2: "at the margin"}[
        agreed_direction(interval, p_value)
    ]


Family = dict[tuple[str, str, float], tuple[Any, float]]
"""(reference, arm, P) → (paired comparison, its Holm-adjusted p over the study's comparisons of one outcome)."""


def _family(studies: Mapping[str, Study], study: Study, levels: Sequence[float], metric: str | None) -> Family:
    """Every paired comparison of ``study`` (each arm against each reference at each P) of one outcome: success
    (``metric`` ``None``, McNemar) or ``metric`` (paired t), with Holm's adjustment over all of them."""
    keys, comparisons = [], []
    for ref in study.spec.get("references", []):
        ref_study = reference_study_of(studies, study, ref)
        for arm in study.arms:
            if arm.label == ref:
                continue
            for p in levels:
                if metric is None:
                    c: Any = paired_comparison(study.outcomes(arm.label, p), ref_study.outcomes(ref, p))
                else:
                    c = paired_mean_difference(study.values(arm.label, p, metric), ref_study.values(ref, p, metric))
                keys.append((ref, arm.label, p))
                comparisons.append(c)
    pvals = [c.p_value if c.n >= (1 if metric is None else 2) else math.nan for c in comparisons]
    adjusted = holm_adjust(pvals)
    return {k: (c, h) for k, c, h in zip(keys, comparisons, adjusted, strict=True)}


def _paired_tables(
    study: Study, family: Family, levels: Sequence[float], cell: Callable[[Any, float], str], title: str
) -> list[str]:
    """One table per reference: each other arm's paired comparison at each P (``cell``), ``title`` formatted with
    the reference."""
    out: list[str] = []
    for ref in study.spec.get("references", []):
        out += ["", f"{title.format(ref=ref)} ({_holm_note(family)}):", ""]
        out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
        out.append("|---|" + "---|" * len(levels))
        for arm in study.arms:
            if arm.label != ref:
                out.append(f"| {arm.label} | " + " | ".join(cell(*family[(ref, arm.label, p)]) for p in levels) + " |")
    return out


def _holm_note(family: Family) -> str:
    m = sum(1 for _, h in family.values() if not math.isnan(h))
    return f"Holm: p adjusted over the study's {m} paired comparisons of this outcome"



def _kb(path: Path) -> float:
    return path.stat().st_size / 1000 if path.is_file() else 0.0


def _sizes(study: Study) -> str:
    """What the study commits: records, ``results.jsonl`` and ``traces.jsonl.gz`` sizes (kB)."""
    own = sum(1 for r in study.records if r.get(FROM_STUDY) is None)
    text = f"Committed: {own} records, results.jsonl {_kb(study.folder / 'results.jsonl'):.1f} kB"
    if study.traces:
        text += f", {len(study.traces)} traces in {TRACE_FILE} {_kb(study.folder / TRACE_FILE):.1f} kB"
    return text + "."


def _platforms(study: Study) -> str:
    """Which platforms the study's own records ran on (their ``platform`` id), with what each is."""
    counts: dict[str | None, int] = {}
    for r in study.records:
        if r.get(FROM_STUDY) is None:
            counts[r.get("platform")] = counts.get(r.get("platform"), 0) + 1
    if not any(k is not None for k in counts):
        return ""
    known = read_platforms(study.folder)
    parts = []
    for pid in sorted(k for k in counts if k is not None):
        info = known.get(pid, {})
        what = ", ".join([info["cpu"]] * ("cpu" in info) + [f"{k} {info[k]}" for k in ("torch", "numpy", "mujoco")
                                                             if k in info]) or "not described"
        parts.append(f"`{pid}` ({what}): {counts[pid]}")
    if None in counts:
        parts.append(f"not recorded (written before records carried it): {counts[None]}")
    return "  Records by platform: " + "; ".join(parts) + "."


def _completeness(study: Study) -> list[str]:
    partial, empty, complete = [], 0, 0
    total = done = 0
    for arm in study.arms:
        planned = study.planned(arm.label)
        for level in study.spec["P"]:
            n = len(study.outcomes(arm.label, float(level)))
            total += planned
            done += min(n, planned)
            if n >= planned:
                complete += 1
            elif n == 0:
                empty += 1
            else:
                partial.append(f"{arm.label} @ P={level:g}: {n}/{planned}")
    cells = len(study.arms) * len(study.spec["P"])
    state = "complete" if complete == cells else "**incomplete**"
    lines = [
        f"- `{study.name}`: {done} of {total} planned episodes have an outcome ({state}); "
        f"{complete} of {cells} cells complete, {len(partial)} partly run, {empty} not started. "
        f"{_sizes(study)}"
    ]
    if partial:
        lines.append(f"  Partly run: {'; '.join(partial)}.")
    platforms = _platforms(study)
    if platforms:
        lines.append(platforms)
    return lines


def _span(inits: list[int]) -> str:
    return f"{min(inits)}–{max(inits)}" if inits == list(range(min(inits), max(inits) + 1)) else str(inits)


def _plan_line(study: Study) -> str:
    s = study.spec
    span = _span(s["inits"])
    return (
        f"Plan: tasks {s['tasks'] if len(s['tasks']) < 10 else 'all 10'}, init states {span}, seeds {s['seeds']}, "
        f"P ∈ {{{', '.join(f'{p:g}' for p in s['P'])}}} {study.move_unit}; {study.planned_per_cell} episodes per cell"
        + "".join(f"; {arm.label}: init states {_span(list(arm.inits))}, {study.planned(arm.label)} per cell"
                  for arm in study.arms if arm.inits is not None)
        + ". "
        f"Reproduce: `python -m eval_libero.reporting.report run {study.name}`, which runs "
        + _commands_text(s["commands"])
        + "."
    )


def _commands_text(commands: Sequence[Sequence[str]], shown: int = 8) -> str:
    """The study's ``sgac-eval`` commands; beyond ``shown`` of them the first two and how many follow."""
    text = [f"`sgac-eval {' '.join(args)}`" for args in commands]
    if len(text) <= shown:
        return "; ".join(text)
    return "; ".join(text[:2]) + f"; and {len(text) - 2} more of the same shape (in order, in study.json)"


def _words(verdicts: Mapping[str, Sequence[str]]) -> str:
    """``"better: a (+5); no detectable difference: b (-1)"``: each verdict with its arms, empty ones left out."""
    return "; ".join(f"{k}: {', '.join(v)}" for k, v in verdicts.items() if v)


def _findings(study: Study, family: Family, labels: Sequence[str], level: float) -> list[str]:
    """One generated line per reference: which of ``labels`` are better / worse than it at ``level`` (the paired
    95 % interval and the exact test agree), at the margin (they disagree) or show no detectable difference, each
    with its Holm-adjusted p; episodes paired as in the tables."""
    lines = []
    for ref in study.spec.get("references", []):
        verdicts: dict[str, list[str]] = {v: [] for v in VERDICTS}
        for label in labels:
            if label == ref:
                continue
            c, holm = family[(ref, label, level)]
            if c.n:
                verdicts[_verdict(c.interval, c.p_value)].append(f"{label} ({100 * c.delta:+.0f}, Holm {holm:.2g})")
        if any(verdicts.values()):
            lines.append(
                f"- P={level:g}, against {ref}: "
                + _words(verdicts)
                + "."
            )
    return lines


def _mean_cell(values: Sequence[float]) -> str:
    mean, low, high = mean_interval(list(values))
    if not values:
        return "–"
    if math.isnan(low):
        return f"{mean:.3f} (n={len(values)})"
    return f"{mean:.3f} [{low:.3f}, {high:.3f}] (n={len(values)})"


def _mean_diff(c: PairedMean, holm: float) -> str:
    if c.n == 0:
        return "–"
    lo, hi = c.interval
    if math.isnan(lo):
        return f"{c.delta:+.3f} (n={c.n})"
    return f"{c.delta:+.3f} [{lo:+.3f}, {hi:+.3f}] p={c.p_value:.2g}, Holm {holm:.2g} (n={c.n})"


def _metric_section(studies: Mapping[str, Study], study: Study, levels: Sequence[float]) -> list[str]:
    """A continuous outcome (``metric``): each arm's mean with its t interval, the published numbers quoted beside
    them (``published``: ``source`` and ``rows``, label → one value per P or null), and the paired differences to
    each reference with their t intervals."""
    metric = study.metric
    assert metric is not None
    name = metric.replace("_", " ")
    out = [f"Mean {name} (of each episode; Push-T's success is coverage ≥ 0.95), 95 % t interval, episodes:", ""]
    out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
    out.append("|---|" + "---|" * len(levels))
    for arm in study.arms:
        row = [_mean_cell(list(study.values(arm.label, p, metric).values())) for p in levels]
        out.append(f"| {arm.label} | " + " | ".join(row) + " |")
    published = study.spec.get("published")
    if published:
        for label, values in published["rows"].items():
            row = ["–" if v is None else f"{v:.3f}" for v in values]
            out.append(f"| *{label}* | " + " | ".join(row) + " |")
        out += ["", f"Rows in italics are quoted, not measured here: {published['source']}."]
    if metric == "max_coverage":  # what Diffusion Policy's and BID's runners print as the score
        out += ["", "The score Diffusion Policy's and BID's runners print, mean of min(1, max coverage / 0.95):", ""]
        out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
        out.append("|---|" + "---|" * len(levels))
        for arm in study.arms:
            row = []
            for p in levels:
                values = list(study.values(arm.label, p, metric).values())
                row.append(f"{sum(min(1.0, v / 0.95) for v in values) / len(values):.3f}" if values else "–")
            out.append(f"| {arm.label} | " + " | ".join(row) + " |")
        finals = {
            arm.label: [list(study.values(arm.label, p, "final_coverage").values()) for p in levels]
            for arm in study.arms
        }
        if any(v for rows in finals.values() for v in rows):  # where the block ended, not its best moment
            out += ["", "Mean final coverage (at the episode's last step: where the block ended), 95 % t interval:", ""]
            out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
            out.append("|---|" + "---|" * len(levels))
            for label, rows in finals.items():
                out.append(f"| {label} | " + " | ".join(_mean_cell(v) for v in rows) + " |")
    family = _family(studies, study, levels, metric)
    title = f"Paired difference in {name} to **{{ref}}** on the same episodes, 95 % t interval, paired t p"
    out += _paired_tables(study, family, levels, _mean_diff, title)
    lines = []
    for ref in study.spec.get("references", []):
        for p in levels:
            verdicts: dict[str, list[str]] = {v: [] for v in VERDICTS}
            for arm in study.arms:
                if arm.label == ref:
                    continue
                c, holm = family[(ref, arm.label, p)]
                if c.n < 2:
                    continue
                verdicts[_verdict(c.interval, c.p_value)].append(f"{arm.label} ({c.delta:+.3f}, Holm {holm:.2g})")
            if any(verdicts.values()):
                lines.append(f"- P={p:g}, against {ref}: " + _words(verdicts) + ".")
    if lines:
        out += ["", f"In words (generated from the paired differences in {name} above; " + WORDS + "):", ""] + lines
    return out + [""]


READING_BLOCK = 100
"""Init states per block reading (:func:`_block_readings`): the paper's unit, 100 episodes per seed."""


def _p_and_bonferroni(p_value: float, m: int) -> str:
    """``"p=0.014, p_B 0.57"``: a paired p and the same p multiplied by ``m`` comparisons, capped at 1."""
    return f"p={p_value:.2g}, p_B {min(1.0, m * p_value):.2g}"


def _block_readings(studies: Mapping[str, Study], study: Study, levels: Sequence[float]) -> list[str]:
    """Frozen readings of a continuous-outcome study: for each consecutive :data:`READING_BLOCK` of its planned
    init states and each P at which every arm (and each reference) has an outcome for every episode of that block,
    each arm's mean ``metric`` and success, and its paired differences to each reference on the block's episodes,
    each p also multiplied by ``m``, the number of comparisons of one outcome the complete study plans (each arm
    against each reference at each P): Bonferroni over the study's whole planned family, never smaller than Holm's
    adjustment over it would be for the same p values.

    Invariant: a reading, once shown, never changes as later blocks or levels are recorded — its episodes and its
    ``m`` are fixed by the plan — so a page may quote it; the study's main tables keep growing. A block with an
    episode that ended in an error is not read."""
    metric = study.metric
    inits = [int(i) for i in study.spec["inits"]]
    if metric is None or len(inits) < 2 * READING_BLOCK or any(a.inits is not None for a in study.arms):
        return []
    refs = list(study.spec.get("references", []))
    per_block = len(study.spec["tasks"]) * READING_BLOCK * len(study.spec["seeds"])
    planned = sum(1 for ref in refs for a in study.arms if a.label != ref) * len(levels)
    labels = [a.label for a in study.arms] + [r for r in refs if r not in {a.label for a in study.arms}]
    holder = {lab: reference_study_of(studies, study, lab) if lab in refs else study for lab in labels}
    # each arm's episodes at each P, read once: episode id (task, init, seed, P) → value / success
    all_values = {(lab, p): holder[lab].values(lab, p, metric) for lab in labels for p in levels}
    all_outcomes = {(lab, p): holder[lab].outcomes(lab, p) for lab in labels for p in levels}
    out: list[str] = []
    for start in range(0, len(inits) - READING_BLOCK + 1, READING_BLOCK):
        block = set(inits[start:start + READING_BLOCK])
        for p in levels:
            values = {lab: {k: v for k, v in all_values[(lab, p)].items() if k[1] in block} for lab in labels}
            outcomes = {lab: {k: v for k, v in all_outcomes[(lab, p)].items() if k[1] in block} for lab in labels}
            if any(len(values[lab]) < per_block or len(outcomes[lab]) < per_block for lab in labels):
                continue
            keys = [(ref, a.label) for ref in refs for a in study.arms if a.label != ref]
            mean_diff = {k: paired_mean_difference(values[k[1]], values[k[0]]) for k in keys}
            win_diff = {k: paired_comparison(outcomes[k[1]], outcomes[k[0]]) for k in keys}
            if not out:
                out += ["", f"Readings by block of {READING_BLOCK} init states (frozen: a block is read at a P once "
                        "every arm has all its episodes there, and its numbers never change as later blocks are "
                        f"recorded; p_B: the paired p × {planned}, the comparisons of one outcome the complete study "
                        "plans, capped at 1 — Bonferroni over its whole planned family, at least as strict as Holm "
                        "over it):"]
            lo_init, hi_init = min(block), max(block)
            out += ["", f"Init states {lo_init}–{hi_init}, P={p:g} (n={per_block} per arm):", ""]
            head = ["method", f"mean {metric.replace('_', ' ')}", "success"]
            head += [f"Δ {metric.replace('_', ' ')} to {ref}" for ref in refs]
            head += [f"Δ success to {ref} (points)" for ref in refs]
            out.append("| " + " | ".join(head) + " |")
            out.append("|---|" + "---|" * (len(head) - 1))
            for a in study.arms:
                mean, lo, hi = mean_interval(list(values[a.label].values()))
                wins_a = sum(outcomes[a.label].values())
                row = [a.label, f"{mean:.3f} [{lo:.3f}, {hi:.3f}]", _cell(wins_a, len(outcomes[a.label]))]
                for ref in refs:
                    if a.label == ref:
                        row.append("–")
                        continue
                    c = mean_diff[(ref, a.label)]
                    row.append(f"{c.delta:+.3f} [{c.interval[0]:+.3f}, {c.interval[1]:+.3f}] "
                               f"{_p_and_bonferroni(c.p_value, planned)}")
                for ref in refs:
                    if a.label == ref:
                        row.append("–")
                        continue
                    w = win_diff[(ref, a.label)]
                    row.append(f"{_delta(w)} {_p_and_bonferroni(w.p_value, planned)}")
                out.append("| " + " | ".join(row) + " |")
            out += _block_inside(studies, study, p, block)
    return out


def _block_inside(studies: Mapping[str, Study], study: Study, level: float, block: set[int]) -> list[str]:
    """A block reading's second table: per arm, where the block ended (mean final coverage) and, from the committed
    traces of the block's episodes (an imported arm's from its own study), replans per step, the executed actions'
    mean and largest age and the mean similarity its rule measured."""
    rows = []
    for arm in study.arms:
        records = [r for r in study.records if arm.matches(r) and float(r["P"]) == level and r.get("error") is None
                   and int(r["init"]) in block]
        finals = [float(r["final_coverage"]) for r in records if "final_coverage" in r]
        traces = []
        for r in records:
            source = studies.get(r[FROM_STUDY], study) if r.get(FROM_STUDY) else study
            trace = source.traces.get(record_identity(r))
            if trace is not None:
                traces.append(trace)
        rows.append(f"| {arm.label} | {_mean_cell(finals)} | {len(traces)} | {_num(_replan_rate(traces))} | "
                    f"{_age_similarity_cells(traces)} |")
    return ["", "| method | mean final coverage | traced | replans per step | mean age | largest age | "
            "mean similarity |", "|---|---|---|---|---|---|---|", *rows]


def _table_section(studies: Mapping[str, Study], study: Study) -> list[str]:
    levels = [float(p) for p in study.spec["P"]]
    out = [f"## {study.spec['title']}", "", study.spec.get("purpose", ""), "", _plan_line(study), "",
           order_line(study.folder), ""]
    out += _check_lines(studies, study)
    if study.metric is not None:
        out += _metric_section(studies, study, levels)
    out += ["Success rate, 95 % Wilson interval, successes/episodes:", ""]
    out.append("| method | " + " | ".join(f"P={p:g}" for p in levels) + " |")
    out.append("|---|" + "---|" * len(levels))
    for arm in study.arms:
        cells = []
        for p in levels:
            o = study.outcomes(arm.label, p)
            err = study.errors(arm.label, p)
            cells.append(_cell(sum(o.values()), len(o)) + (f", {err} err" if err else ""))
        out.append(f"| {arm.label} | " + " | ".join(cells) + " |")
    family = _family(studies, study, levels, None)
    out += _paired_tables(study, family, levels, _diff, "Paired difference to **{ref}** on the same episodes, "
                          "percentage points, 95 % Newcombe interval, exact McNemar p")
    found = [line for p in levels for line in _findings(study, family, [a.label for a in study.arms], p)]
    if found:
        out += ["", "In words (generated from the paired differences above; differences in percentage points; " + WORDS
                + "):", ""]
        out += found
    out += _block_readings(studies, study, levels)
    out.append("")
    return out


def _check_lines(studies: Mapping[str, Study], study: Study) -> list[str]:
    """``check_against``: this study's records selected by ``where`` beside the other study's records of the same
    method, params and episode; how many agree in outcome and in step count."""
    check = study.spec.get("check_against")
    if not check:
        return []
    other = studies.get(check["study"])
    if other is None:
        raise ValueError(f"{study.folder / 'study.json'}: check_against names no study {check['study']!r}")
    where = Arm("check", "", {}, dict(check.get("where", {})))

    def ident(r: Mapping[str, Any]) -> str:
        return json.dumps([r["method"], r.get("params") or {}, *episode_id(r)], sort_keys=True)

    theirs = {ident(r): r for r in other.records if r.get(FROM_STUDY) is None and r.get("error") is None}
    pairs = [
        (r, theirs[ident(r)])
        for r in study.records
        if r.get(FROM_STUDY) is None and r.get("error") is None
        and all(record_value(r, k) == v for k, v in where.where.items()) and ident(r) in theirs
    ]
    same = sum(a["success"] == b["success"] for a, b in pairs)
    steps = sum(a.get("steps") == b.get("steps") for a, b in pairs)
    text = check.get("text", f"records where {where.where} against `{other.name}`")
    if not pairs:
        return [f"Check — {text}: no episode is in both yet.", ""]
    return [f"Check — {text}: {len(pairs)} episodes are in both; {same} have the same outcome and {steps} the same "
            "number of control steps.", ""]


def _matrix_section(studies: Mapping[str, Study], study: Study) -> list[str]:
    """``matrix`` (``{"title", "rows", "columns", "reference", "text"}``): one table of arm ``"<row> <column>"``
    (e.g. ``"sg+ac L=100"``) per row and column at the study's first P, then each row's paired difference to
    ``"<reference> <column>"``, the reference *in the same column* (e.g. OL at the same latency), with generated
    lines per column."""
    spec = study.spec.get("matrix")
    if not spec:
        return []
    rows, columns, ref = list(spec["rows"]), list(spec["columns"]), spec["reference"]
    labels = {a.label for a in study.arms}
    missing = [f"{r} {c}" for r in [*rows, ref] for c in columns if f"{r} {c}" not in labels]
    if missing:
        raise ValueError(f"{study.folder / 'study.json'}: matrix names arms it does not have: {missing}")
    level = float(study.spec["P"][0])
    header = "| method | " + " | ".join(columns) + " |"
    rule = "|---|" + "---|" * len(columns)
    out = [f"### {spec['title']}", "", spec.get("text", ""), "", "Success rate, 95 % Wilson interval:", "", header,
           rule]
    for row in rows:
        cells = []
        for c in columns:
            o = study.outcomes(f"{row} {c}", level)
            cells.append(_cell(sum(o.values()), len(o)))
        out.append(f"| {row} | " + " | ".join(cells) + " |")
    pairs = [(row, c) for row in rows if row != ref for c in columns]
    comps = [
        paired_comparison(study.outcomes(f"{r} {c}", level), study.outcomes(f"{ref} {c}", level)) for r, c in pairs
    ]
    holm = dict(zip(pairs, holm_adjust([x.p_value if x.n else math.nan for x in comps]), strict=True))
    comp_of = dict(zip(pairs, comps, strict=True))
    m = sum(1 for x in comps if x.n)
    out += ["", f"Paired difference to **{ref} in the same column** on the same episodes, percentage points, 95 % "
            f"Newcombe interval, exact McNemar p (Holm: adjusted over the table's {m} comparisons):", "", header, rule]
    verdicts: dict[str, dict[str, list[str]]] = {c: {} for c in columns}
    for row in rows:
        if row == ref:
            continue
        cells = []
        for c in columns:
            comp = comp_of[(row, c)]
            cells.append(_diff(comp, holm[(row, c)]))
            if comp.n:
                verdicts[c].setdefault(_verdict(comp.interval, comp.p_value), []).append(
                    f"{row} ({100 * comp.delta:+.0f}, Holm {holm[(row, c)]:.2g})"
                )
        out.append(f"| {row} | " + " | ".join(cells) + " |")
    found = [
        f"- {c}, against {ref} {c}: {_words(found_c)}."
        for c, found_c in verdicts.items() if found_c
    ]
    if found:
        out += ["", "In words (generated; differences in percentage points; " + WORDS + "):", "", *found]
    return [*out, ""]


def _sweep_section(studies: Mapping[str, Study], study: Study, plots: list[str]) -> list[str]:
    out = [f"## {study.spec['title']}", "", study.spec.get("purpose", ""), "", _plan_line(study), "",
           order_line(study.folder), ""]
    out += _check_lines(studies, study)
    out += _matrix_section(studies, study)
    refs = study.spec.get("references", [])
    levels = [float(v) for v in study.spec["P"]]
    family = _family(studies, study, levels, None)
    if study.spec.get("groups"):
        out += [f"Δ: paired difference on the same episodes, percentage points, 95 % Newcombe interval, exact McNemar "
                f"p ({_holm_note(family)}).", ""]
    for group in study.spec.get("groups", []):
        out += [f"### {group['title']}", ""]
        out.append("| arm | P | success | " + " | ".join(f"Δ to {r}" for r in refs) + " |")
        out.append("|---|---|---|" + "---|" * len(refs))
        for label in group["arms"]:
            for p in levels:
                o = study.outcomes(label, p)
                diffs = ["–" if label == r else _diff(*family[(r, label, p)]) for r in refs]
                out.append(f"| {label} | {p:g} | {_cell(sum(o.values()), len(o))} | " + " | ".join(diffs) + " |")
        found = [line for p in levels for line in _findings(study, family, group["arms"], p)]
        out += ([""] + found) if found else []
        out.append("")
    if plots:
        out += [f"![{study.name}]({p})" for p in plots] + [""]
    return out


def _arm_traces(study: Study, label: str, level: float) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The committed traces of an arm's own episodes at ``level`` (imported records have theirs in their study):
    ``(successes, failures)``."""
    arm = study.arm(label)
    wins, losses = [], []
    for r in study.records:
        if r.get(FROM_STUDY) is None and arm.matches(r) and float(r["P"]) == level and r.get("error") is None:
            trace = study.traces.get(record_identity(r))
            if trace is not None:
                (wins if r["success"] else losses).append(trace)
    return wins, losses


def _num(x: float, digits: int = 2) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def _traces_section(study: Study, plots: bool, page_dir: Path) -> list[str]:
    """Per arm and P with committed traces: replans per step by outcome and by phase, the executed actions' mean
    age and AC's mean similarity by phase (:mod:`eval_libero.reporting.traces`), and the phase plot."""
    if not study.traces:
        return []
    if study.spec.get("benchmark", "libero_spatial") != "libero_spatial":
        return _plain_traces_section(study)
    rows, plotted = [], []
    for arm in study.arms:
        for level in (float(p) for p in study.spec["P"]):
            wins, losses = _arm_traces(study, arm.label, level)
            if not wins and not losses:
                continue
            both = phase_stats([*wins, *losses])
            rate = [phase_stats(t) for t in (wins, losses)]
            overall = [sum(st.replans.values()) / max(1, sum(st.steps.values())) if t else math.nan
                       for st, t in zip(rate, (wins, losses), strict=True)]
            rows.append(
                f"| {arm.label} | {level:g} | {len(wins)}/{len(losses)} | {_num(overall[0])} / {_num(overall[1])} | "
                + " / ".join(_num(both.replan_rate(p)) for p in PHASES) + " | "
                + " / ".join(_num(both.age(p), 1) for p in PHASES) + " | "
                + " / ".join(_num(both.similarity(p), 3) for p in PHASES) + " |"
            )
            if level == float(study.spec["P"][0]):
                plotted.append((arm.label, wins, losses))
    if not rows:
        return []
    name = "phases.png"
    if plots:
        plot_phases(plotted, study.folder / name, f"{study.name}: replans, age and similarity by phase, "
                    f"P={float(study.spec['P'][0]):g}")
    phase_names = " / ".join(PHASES)
    return [
        "### Inside the episodes: replans, freshness and similarity by phase",
        "",
        "From the committed per-step traces (`traces.jsonl.gz`). Phases: *reach* until the gripper first closes, "
        "*carry* while the bowl is held more than 8 cm from the plate, *place* after (`eval_libero/reporting/"
        "traces.py`). A replan with a similarity is the rule rejecting its plan; one without is its schedule. Age: "
        "control steps between the observation an executed action was predicted from and its execution.",
        "",
        f"| arm | P | traced successes/failures | replans per step (success / failure) | replans per step "
        f"({phase_names}) | age ({phase_names}) | similarity ({phase_names}) |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"![{study.name} phases]({os.path.relpath(study.folder / name, page_dir)})",
        "",
    ]


def _replan_rate(traces: Sequence[Mapping[str, Any]]) -> float:
    """Replans per control step over ``traces`` (NaN without steps)."""
    steps = sum(len(t["replanned"]) for t in traces)
    return sum(sum(t["replanned"]) for t in traces) / steps if steps else math.nan


def _age_similarity_cells(traces: Sequence[Mapping[str, Any]]) -> str:
    """``"mean age | largest age | mean similarity"`` of the executed actions over ``traces`` (control steps; the
    similarity its rule measured at its queries)."""
    ages = [a for t in traces for a in t["age"] if a is not None]
    sims = [v for t in traces for v in t["similarity"] if v is not None]
    return (f"{_num(sum(ages) / len(ages) if ages else math.nan, 1)} | {max(ages) if ages else '–'} | "
            f"{_num(sum(sims) / len(sims) if sims else math.nan, 3)}")


def _plain_traces_section(study: Study) -> list[str]:
    """For a benchmark without LIBERO's grasp phases: per arm and P, replans per step (by outcome), the executed
    actions' mean and largest age, and the mean similarity the rule measured, from the committed traces."""
    rows = []
    for arm in study.arms:
        for level in (float(p) for p in study.spec["P"]):
            wins, losses = _arm_traces(study, arm.label, level)
            traces = [*wins, *losses]
            if not traces:
                continue
            rows.append(
                f"| {arm.label} | {level:g} | {len(wins)}/{len(losses)} | {_num(_replan_rate(wins))} / "
                f"{_num(_replan_rate(losses))} | {_age_similarity_cells(traces)} |"
            )
    if not rows:
        return []
    return [
        "### Inside the episodes: replans, freshness and similarity",
        "",
        "From the committed per-step traces (`traces.jsonl.gz`). A replan with a similarity is the rule rejecting its "
        "plan; one without is its schedule. Age: control steps between the observation an executed action was "
        "predicted from and its execution.",
        "",
        "| arm | P | traced successes/failures | replans per step (success / failure) | mean age | largest age | "
        "mean similarity |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def _compute_section(study: Study) -> list[str]:
    """Per arm and P, the model compute per control step: denoiser evaluations (rows × denoising steps, counted by
    the harness, ``denoiser_evals``) over control steps, and its ratio to closed loop's (``cl`` of the study)."""
    levels = [float(p) for p in study.spec["P"]]
    per: dict[tuple[str, float], tuple[int, int, int]] = {}
    for arm in study.arms:
        for level in levels:
            counted = [
                r for r in study.records
                if arm.matches(r) and float(r["P"]) == level and r.get("error") is None and "denoiser_evals" in r
            ]
            if counted:
                evals = sum(int(r["denoiser_evals"]) for r in counted)
                per[(arm.label, level)] = (len(counted), evals, sum(int(r["steps"]) for r in counted))
    if not per:
        return []
    out = [
        "### Model compute per control step",
        "",
        "Denoiser evaluations (one per row and denoising step; a guided call's current and past rows count twice, "
        "BID's weak samples count) per control step, over the episodes that counted them; `× CL` is the ratio to "
        "closed loop's at the same P (10 per step for the built-in LIBERO policy's DDIM-10).",
        "",
        "| arm | P | episodes | evaluations per step | × CL |",
        "|---|---|---|---|---|",
    ]
    labels = {a.label for a in study.arms}
    for (label, level), (n, evals, steps) in per.items():
        rate = evals / max(1, steps)
        ref = per.get((COMPUTE_REFERENCE, level)) if COMPUTE_REFERENCE in labels else None
        ratio = "–" if ref is None else f"{rate / (ref[1] / max(1, ref[2])):.2f}"
        out.append(f"| {label} | {level:g} | {n} | {rate:.2f} | {ratio} |")
    return [*out, ""]


def _claims_table(main: Study, claims: Sequence[Claim], levels: Sequence[float]) -> list[str]:
    """A row per claim whose two arms the main study has: the verdict of the paired comparison at each P, with the
    difference and its interval (percentage points)."""
    labels = {a.label for a in main.arms}
    out = ["| claim | " + " | ".join(f"P={p:g}" for p in levels) + " |", "|---|" + "---|" * len(levels)]
    for claim in claims:
        a, r = claim.arm, claim.against
        if a not in labels or r not in labels:
            continue
        row = []
        for p in levels:
            c = paired_comparison(main.outcomes(a, p), main.outcomes(r, p))
            row.append(f"{_verdict(c.interval, c.p_value)} ({_delta(c)}, p={c.p_value:.2g})" if c.n else "not measured")
        out.append(f"| {claim.text} ({a} vs {r}) | " + " | ".join(row) + " |")
    return out


def _sensitivity_lines(studies: Mapping[str, Study]) -> list[str]:
    """The paper's sensitivity claim (EMA's λ matters, AC's τ does not), from every study with ``sensitivity``:
    per named set of arms, the spread of success over the arms and the paired difference of its two extremes."""
    out = []
    for study in studies.values():
        for entry in study.spec.get("sensitivity", []):
            for p in (float(v) for v in study.spec["P"]):
                rates = []
                for label in entry["arms"]:
                    o = study.outcomes(label, p)
                    if o:
                        rates.append((sum(o.values()) / len(o), label, len(o)))
                if len(rates) < 2:
                    out.append(f"- {entry['label']} at P={p:g}: fewer than two of its arms have records yet.")
                    continue
                lo, hi = min(rates), max(rates)
                c = paired_comparison(study.outcomes(hi[1], p), study.outcomes(lo[1], p))
                n_lo, n_hi = min(r[2] for r in rates), max(r[2] for r in rates)
                sizes = f"{n_lo}" if n_lo == n_hi else f"{n_lo}–{n_hi}"
                out.append(
                    f"- {entry['label']} at P={p:g} ({len(rates)} arms, n = {sizes} each): success spans "
                    f"{_pct(lo[0])} ({lo[1]}) to {_pct(hi[0])} "
                    f"({hi[1]}); best minus worst on the same episodes {_diff(c)} — the extremes are picked after "
                    "the fact, so this interval is optimistic."
                )
    return out


def _paper_section(studies: Mapping[str, Study]) -> list[str]:
    """Each of :data:`PAPER_TABLES`: its quoted numbers, then its claims (:data:`PAPER_CLAIMS`) checked on the main
    study (the table study with ``"main": true``); then the paper's sensitivity claim (:data:`PAPER_SENSITIVITY`)
    where a study measures it."""
    main = next((s for s in studies.values() if s.spec["kind"] == "table" and s.spec.get("main")), None)
    out = ["## Against the paper", ""]
    for i, table in enumerate(PAPER_TABLES):
        if i:
            out.append("")
        out += [table.paragraph(), ""]
        if main is None:
            return out + ["No main study has records yet.", ""]
        claims = [c for c in PAPER_CLAIMS if c.table == table.name]
        out += _claims_table(main, claims, [float(p) for p in main.spec["P"]])
    sens = _sensitivity_lines(studies)
    if sens:
        out += ["", PAPER_SENSITIVITY, "", *sens]
    return out + [""]


def render_page(studies: Mapping[str, Study], page_dir: Path = PAGE.parent, plots: bool = True) -> str:
    """The whole of docs/RESULTS.md for ``studies``; plots are (re)written when ``plots`` and linked relative to
    ``page_dir`` (the page's folder). The text does not depend on ``plots``."""
    out = [
        "# Results",
        "",
        "<!-- Generated by `python -m eval_libero.reporting.report` from docs/results/*/results.jsonl; "
        "do not edit by hand. -->",
        "",
        "Every number below is computed from the committed records under `docs/results/` by "
        "`python -m eval_libero.reporting.report`; `tests/test_eval_report.py` fails when this page and the records "
        "disagree. "
        "Init states 0–9 are the development set (tuning, sweeps, debugging); the studies here report init states "
        "10–19, on which no setting was chosen. Methods run on the same (task, init state, seed, P) episodes and are "
        "compared pair by pair (`eval_libero/reporting/stats.py`: Newcombe's interval of the paired difference, exact "
        "McNemar "
        "test), next to each method's own Wilson interval. Records that ended in an error are counted apart, never "
        "as failures.",
        "",
        "## Completeness",
        "",
    ]
    if not studies:
        out += ["No study has committed records yet.", ""]
    for study in studies.values():
        out += _completeness(study)
    total = sum(_kb(s.folder / "results.jsonl") + _kb(s.folder / TRACE_FILE) for s in studies.values())
    if studies:
        out.append(f"- All committed records and traces: {total / 1000:.2f} MB.")
    out.append("")
    for study in studies.values():
        if study.spec["kind"] == "table":
            out += _table_section(studies, study)
            if study.records:
                if plots:
                    plot_table(study, page_dir)
                out += [f"![{study.name}]({os.path.relpath(study.folder / 'success_vs_P.png', page_dir)})", ""]
                if study.metric == "max_coverage" and any(t.get("coverage") for t in study.traces.values()):
                    if plots:
                        plot_coverage(study, page_dir)
                    curve = os.path.relpath(study.folder / "coverage_curves.png", page_dir)
                    out += ["Mean coverage over the control steps (each arm's episodes with a committed trace; an "
                            "episode that succeeded keeps its final coverage):", "",
                            f"![{study.name} coverage]({curve})", ""]
        else:
            if plots and study.records:
                plot_sweep(study, page_dir, studies)
            links = [os.path.relpath(study.folder / "sweeps.png", page_dir)] if study.records else []
            out += _sweep_section(studies, study, links)
        out += _compute_section(study)
        out += _traces_section(study, plots, page_dir)
    out += _paper_section(studies)
    return "\n".join(out).rstrip() + "\n"
