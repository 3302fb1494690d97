"""The results page's figures (matplotlib, imported only when a figure is drawn), written beside each study's records.

* :func:`plot_table` — ``success_vs_P.png``: a table study's success rate per arm against P, Wilson intervals;
* :func:`plot_coverage` — ``coverage_curves.png``: per P, each arm's mean coverage over the control steps
  (:func:`coverage_curves`, from the committed traces);
* :func:`plot_sweep` — ``sweeps.png``: a panel per group of a sweep (or one overlay panel), optionally with the
  study's references drawn over the sweep's own episodes.

Each returns the paths it wrote relative to the page's folder; what the page says does not depend on them
(:mod:`eval_libero.reporting.render`), and the phase plot of the traces (:func:`plot_phases`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from eval_libero.reporting.merge import record_identity, reference_study_of
from eval_libero.reporting.study import Study
from eval_libero.reporting.summary import _pyplot, _save, _success_axes, wilson_interval
from eval_libero.reporting.traces import PHASES, phase_stats

__all__ = ["coverage_curves", "plot_coverage", "plot_phases", "plot_sweep", "plot_table"]


def plot_table(study: Study, page_dir: Path) -> list[str]:
    """``success_vs_P.png`` in the study folder: each arm's success rate against P with its Wilson interval; returns
    its path relative to ``page_dir``."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
    levels = [float(p) for p in study.spec["P"]]
    for arm in study.arms:
        xs, ys, lo, hi = [], [], [], []
        for p in levels:
            o = study.outcomes(arm.label, p)
            if not o:
                continue
            k, n = sum(o.values()), len(o)
            a, b = wilson_interval(k, n)
            xs.append(p), ys.append(k / n), lo.append(k / n - a), hi.append(b - k / n)
        if xs:
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=arm.label)
    ax.set_xlabel("P (plate speed, cm/s)")
    _success_axes(ax)
    return [os.path.relpath(_save(plt, fig, study.folder / "success_vs_P.png"), page_dir)]


def coverage_curves(study: Study, label: str, level: float) -> tuple[list[float], int]:
    """The arm's mean coverage after each control step at P, over its episodes with a committed ``coverage`` trace
    (an episode that ended early — success — keeps its last coverage to the longest episode's end); and how many
    episodes that is."""
    arm = study.arm(label)
    curves = []
    for r in study.records:
        if arm.matches(r) and float(r["P"]) == float(level) and r.get("error") is None:
            trace = study.traces.get(record_identity(r)) or {}
            if trace.get("coverage"):
                curves.append([float(v) for v in trace["coverage"]])
    if not curves:
        return [], 0
    length = max(len(c) for c in curves)
    padded = [c + [c[-1]] * (length - len(c)) for c in curves]
    return [sum(col) / len(padded) for col in zip(*padded, strict=True)], len(curves)


def plot_coverage(study: Study, page_dir: Path) -> list[str]:
    """One panel per P: each arm's mean coverage curve over the control steps (from the committed traces)."""
    levels = [float(p) for p in study.spec["P"]]
    panels = [(p, [(a.label, *coverage_curves(study, a.label, p)) for a in study.arms]) for p in levels]
    panels = [(p, [c for c in curves if c[2]]) for p, curves in panels]
    panels = [(p, curves) for p, curves in panels if curves]
    if not panels:
        return []
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), dpi=110, squeeze=False)
    for ax, (p, curves) in zip(axes[0], panels, strict=True):
        for label, curve, n in curves:
            ax.plot(range(len(curve)), curve, label=f"{label} (n={n})", linewidth=1.2)
        ax.set_title(f"P = {p:g} {study.move_unit}", fontsize=9)
        ax.set_xlabel("control step")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean coverage of the goal")
    axes[0][-1].legend(fontsize=6, loc="lower right")
    return [os.path.relpath(_save(plt, fig, study.folder / "coverage_curves.png"), page_dir)]


def _reference_bands(studies: Mapping[str, Study], study: Study) -> list[tuple[str, float, float, float, str]]:
    """(label, rate, Wilson low, Wilson high, colour) of each of the study's ``references`` at each P, over the
    episodes the study's arms ran only (a reference from another study, e.g. main's OL, is cut to those episodes)."""
    levels = [float(v) for v in study.spec["P"]]
    bands = []
    for p in levels:
        ran = {e for arm in study.arms for e in study.outcomes(arm.label, p)}
        for j, ref in enumerate(study.spec.get("references", [])):
            o = [v for e, v in reference_study_of(studies, study, ref).outcomes(ref, p).items() if e in ran]
            if o:
                k, n = sum(o), len(o)
                name = f"{ref}{f' P={p:g}' if len(levels) > 1 else ''}, same episodes (n={n})"
                bands.append((name, k / n, *wilson_interval(k, n), f"C{j + 1}"))
    return bands


def plot_sweep(study: Study, page_dir: Path, studies: Mapping[str, Study]) -> list[str]:
    """One panel per group (x: the group's param as text, a line per P), or with ``overlay`` one panel with a line
    per group against the numeric param (e.g. success against latency, one line per method). With
    ``reference_lines`` in study.json each panel also draws the study's references (e.g. OL and CL) as dashed lines
    with their Wilson bands, over the same episodes."""
    groups = study.spec.get("groups", [])
    if not groups:
        return []
    overlay = bool(study.spec.get("overlay"))
    plt = _pyplot()
    panels = 1 if overlay else len(groups)
    fig, axes = plt.subplots(1, panels, figsize=(6.4 if overlay else 4.2 * panels, 3.8), dpi=110, squeeze=False)
    ticks: set[float] = set()
    dodge = float(study.spec.get("overlay_dodge", 0.0))
    bands = _reference_bands(studies, study) if study.spec.get("reference_lines") and not overlay else []
    for g, group in enumerate(groups):
        ax = axes[0][0 if overlay else g]
        values = []  # each arm's x: its explicit ``x``, else its value of the group's param
        for label in group["arms"]:
            arm, param = study.arm(label), group["param"]
            values.append(arm.x if arm.x is not None else arm.params.get(param, arm.where.get(param, label)))
        drawn = False
        for p in (float(v) for v in study.spec["P"]):
            xs, ys, lo, hi = [], [], [], []
            for i, label in enumerate(group["arms"]):
                o = study.outcomes(label, p)
                if not o:
                    continue
                k, n = sum(o.values()), len(o)
                a, b = wilson_interval(k, n)
                xs.append(values[i] if overlay else i)  # a panel: one tick per planned arm, in the group's order
                ys.append(k / n), lo.append(k / n - a), hi.append(b - k / n)
            if xs:
                name = group.get("label", group["title"]) if overlay else f"P={p:g}"
                if overlay:  # dodge the lines sideways so their intervals stay apart; ticks at the true values
                    ticks.update(xs)
                    xs = [x + dodge * (g - (len(groups) - 1) / 2) for x in xs]
                ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=name)
                drawn = True
        for name, rate, a, b, color in bands:  # the same references in every panel
            ax.axhline(rate, color=color, linestyle="--", linewidth=1, label=name)
            ax.axhspan(a, b, color=color, alpha=0.08, linewidth=0)
        if not overlay:
            ax.set_xticks(range(len(values)), [str(v) for v in values])  # arms without records keep their tick
            ax.set_xlim(-0.5, len(values) - 0.5)
            if not drawn:
                ax.text(0.5, 0.5, "no records yet", transform=ax.transAxes, ha="center", va="center", color="gray")
            ax.set_xlabel(group["title"])
            _success_axes(ax)
    if overlay:
        axes[0][0].set_xlabel(study.spec.get("overlay_xlabel", groups[0]["param"]))
        axes[0][0].set_xticks(sorted(ticks))
        _success_axes(axes[0][0])
    return [os.path.relpath(_save(plt, fig, study.folder / "sweeps.png"), page_dir)]


def plot_phases(
    arms: Sequence[tuple[str, Sequence[Mapping[str, Any]], Sequence[Mapping[str, Any]]]],
    path: str | os.PathLike[str],
    title: str = "",
) -> Path:
    """PNG in the manner of the paper's Fig. 4: per phase, each arm's replans per step and mean executed-action age,
    split by outcome; ``arms`` holds ``(label, traces of its successes, traces of its failures)``."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 3.8), dpi=110)
    slots = 2 * max(1, len(arms))  # per phase, each arm's successes then its failures
    width = 0.8 / slots
    for j, (label, wins, losses) in enumerate(arms):
        for ax, metric in ((axes[0], "replan_rate"), (axes[1], "age")):
            for k, (traces, hatch, alpha) in enumerate(((wins, "", 0.9), (losses, "//", 0.45))):
                stats = phase_stats(traces)
                values = [getattr(stats, metric)(p) for p in PHASES]
                offset = (2 * j + k - (slots - 1) / 2) * width
                ax.bar(
                    [x + offset for x in range(len(PHASES))],
                    values,
                    width=width * 0.95,
                    color=f"C{j}",
                    alpha=alpha,
                    hatch=hatch,
                    label=f"{label} ({'success' if not hatch else 'failure'})",
                )
        stats = phase_stats([*wins, *losses])
        sims = [stats.similarity(p) for p in PHASES]
        if not all(math.isnan(s) for s in sims):
            axes[2].plot(range(len(PHASES)), sims, marker="o", color=f"C{j}", label=label)
    for ax, ylabel in zip(axes, ("replans per control step", "executed action's age (steps)",
                                 "mean AC similarity"), strict=True):
        ax.set_xticks(range(len(PHASES)), list(PHASES))
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:  # no arm with traces: nothing to name
        axes[0].legend(fontsize=6, ncol=2)
    if axes[2].get_legend_handles_labels()[0]:  # no AC arm: no similarity to draw
        axes[2].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(plt, fig, path)
