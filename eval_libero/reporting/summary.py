"""Summaries of a run: success rate ± 95 % Wilson interval per method × P, and plots.

:func:`summarize` groups records by method label and P; :func:`markdown_table` renders that table;
:func:`plot_success_vs_level` draws success against P per method, :func:`plot_sweeps` success against a swept
parameter (one panel per sweep, one line per P) and :func:`plot_ac_trace` one AC episode's per-step replan flags
and similarity. Every count is over distinct episodes (one record per key: the current one), and an episode that
ended in an error is counted apart from the failures (``err`` in the table), never as a trial.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "Cell",
    "markdown_table",
    "plot_ac_trace",
    "plot_success_vs_level",
    "plot_sweeps",
    "summarize",
    "task_table",
    "sweep_points",
    "wilson_interval",
]

_Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (default 95 %): ``(low, high)`` in [0, 1]."""
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got successes={successes}, trials={trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # at 0 (or all) successes the bound is exactly 0 (or 1); rounding must not move it inside the rate
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


@dataclass(frozen=True)
class Cell:
    """One method × P cell of the summary."""

    method: str
    P: float
    successes: int
    trials: int
    errors: int
    mean_steps: float
    mean_model_calls: float
    mean_replans: float
    mean_max_coverage: float | None = None
    """Push-T: the mean over trials of the episode's maximum coverage (``None`` for a benchmark without one)."""

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.trials)


def _method_name(record: Mapping[str, Any], labels: Mapping[str, int]) -> str:
    """``name`` when one parameter set of that name is present, else ``name{params}``."""
    name = str(record["method"])
    noise = f" noise={float(record['noise']):g}" if record.get("noise") else ""
    if labels.get(name, 0) <= 1:
        return name + noise
    params = ",".join(f"{k}={v}" for k, v in sorted(record["params"].items()))
    return f"{name}({params}){noise}"


def _distinct(records: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """One record per episode key (the last one: an episode's current record), keyless records kept as given."""
    by_key: dict[Any, Mapping[str, Any]] = {}
    for index, r in enumerate(records):
        by_key[r.get("key", ("#", index))] = r
    return list(by_key.values())


def _ran(record: Mapping[str, Any]) -> bool:
    """The episode reached an outcome (success or failure), as opposed to ending in an error."""
    return record.get("error") is None


def summarize(records: Iterable[Mapping[str, Any]]) -> list[Cell]:
    """Cells for every (method + parameters, P) in ``records``, sorted by method then P.

    One record counts per episode key (the last). ``trials`` counts the episodes that reached an outcome; an
    episode that ended in an error is not a failure: it is counted in ``errors`` only, and the step/call means
    are over the trials.
    """
    rows = _distinct(records)
    variants: dict[str, set[str]] = {}
    for r in rows:
        variants.setdefault(str(r["method"]), set()).add(repr(sorted(r["params"].items())))
    counts = {name: len(v) for name, v in variants.items()}
    groups: dict[tuple[str, float], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((_method_name(r, counts), float(r["P"])), []).append(r)
    cells = []
    for (method, level), group in groups.items():
        ran = [r for r in group if _ran(r)]
        n = len(ran)
        covered = [float(r["max_coverage"]) for r in ran if "max_coverage" in r]
        cells.append(
            Cell(
                method=method,
                P=level,
                successes=sum(bool(r["success"]) for r in ran),
                trials=n,
                errors=len(group) - n,
                mean_steps=sum(r["steps"] for r in ran) / n if n else math.nan,
                mean_model_calls=sum(r["model_calls"] for r in ran) / n if n else math.nan,
                mean_replans=sum(r["replans"] for r in ran) / n if n else math.nan,
                mean_max_coverage=sum(covered) / len(covered) if covered else None,
            )
        )
    order = {name: i for i, name in enumerate(dict.fromkeys(c.method for c in cells))}
    return sorted(cells, key=lambda c: (order[c.method], c.P))


def markdown_table(cells: Sequence[Cell], unit: str = "cm/s") -> str:
    """Markdown table: one row per method, one column per P (in ``unit``), ``rate % [low, high] (n)`` in each,
    and the mean max coverage where the records have one (Push-T)."""
    methods = list(dict.fromkeys(c.method for c in cells))
    levels = sorted({c.P for c in cells})
    by = {(c.method, c.P): c for c in cells}
    short = "px/step" if unit == "px per control step" else unit
    head = "| method | " + " | ".join(f"P={p:g} {short}" for p in levels) + " |"
    rule = "|---|" + "---|" * len(levels)
    lines = [head, rule]
    for m in methods:
        row = []
        for p in levels:
            c = by.get((m, p))
            if c is None:
                row.append("–")
                continue
            err = f", {c.errors} err" if c.errors else ""
            if c.trials == 0:
                row.append(f"– (n=0{err})")
                continue
            lo, hi = c.interval
            cover = "" if c.mean_max_coverage is None else f"; coverage {c.mean_max_coverage:.3f}"
            row.append(f"{100 * c.rate:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] (n={c.trials}{err}{cover})")
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    lines.append("")
    lines.append(
        "Success rate with its 95 % Wilson interval over n episodes that reached an outcome; episodes that ended "
        "in an error (err) are not counted as failures. "
        + ("P is the plate speed." if unit == "cm/s" else f"P is the move level in {unit}; coverage is the mean over "
           "episodes of the maximum coverage of the goal.")
    )
    return "\n".join(lines)


def task_table(records: Iterable[Mapping[str, Any]]) -> str:
    """Markdown table of successes per task: one row per task, one column per (method, P), plus a pooled row
    (episodes that ended in an error are left out, as in :func:`summarize`)."""
    rows = [r for r in _distinct(records) if _ran(r)]
    variants: dict[str, set[str]] = {}
    for r in rows:
        variants.setdefault(str(r["method"]), set()).add(repr(sorted(r["params"].items())))
    counts = {name: len(v) for name, v in variants.items()}
    columns = list(dict.fromkeys((_method_name(r, counts), float(r["P"])) for r in rows))
    columns.sort(key=lambda c: c[1])
    tasks = sorted({int(r["task"]) for r in rows})
    tally: dict[tuple[int, str, float], list[bool]] = {}
    for r in rows:
        tally.setdefault((int(r["task"]), _method_name(r, counts), float(r["P"])), []).append(bool(r["success"]))
    head = "| task | " + " | ".join(f"{m} P={p:g}" for m, p in columns) + " |"
    lines = [head, "|---|" + "---|" * len(columns)]
    for task in tasks:
        cells = []
        for m, p in columns:
            got = tally.get((task, m, p), [])
            cells.append(f"{sum(got)}/{len(got)}" if got else "–")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    pooled = []
    for m, p in columns:
        got = [ok for task in tasks for ok in tally.get((task, m, p), [])]
        lo, hi = wilson_interval(sum(got), len(got))
        pooled.append(f"**{sum(got)}/{len(got)}** [{100 * lo:.0f}, {100 * hi:.0f}] %")
    lines.append("| all | " + " | ".join(pooled) + " |")
    return "\n".join(lines)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _success_axes(ax: Any) -> None:
    """y axis of a success-rate plot: [0, 1] with a little margin, grid and legend."""
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # an empty panel gets no empty legend box
        ax.legend(fontsize=8)


def _save(plt: Any, fig: Any, path: str | os.PathLike[str]) -> Path:
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_success_vs_level(cells: Sequence[Cell], path: str | os.PathLike[str]) -> Path:
    """PNG of success rate (with Wilson error bars) against P, one line per method (dodged slightly in x)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    methods = list(dict.fromkeys(c.method for c in cells))
    levels = [c.P for c in cells]
    span = (max(levels) - min(levels)) or 1.0
    for index, method in enumerate(methods):
        mine = sorted((c for c in cells if c.method == method), key=lambda c: c.P)
        dodge = (index - (len(methods) - 1) / 2) * 0.012 * span  # keep overlapping lines visible
        xs = [c.P + dodge for c in mine]
        ys = [c.rate for c in mine]
        lows = [max(0.0, c.rate - c.interval[0]) for c in mine]
        highs = [max(0.0, c.interval[1] - c.rate) for c in mine]
        ax.errorbar(xs, ys, yerr=[lows, highs], marker="o", capsize=3, label=method)
    ax.set_xlabel("P: plate speed (cm/s)")
    ax.set_title("LIBERO-Spatial moving target")
    _success_axes(ax)
    return _save(plt, fig, path)


PHASE_COLOURS = {"reach": "#e8f1fb", "carry": "#fdf1e0", "place": "#e9f6e9"}
"""The background of each task phase in the AC trace plot (:func:`eval_libero.reporting.traces.phases`)."""


def _phase_spans(phases: Sequence[str]) -> list[tuple[str, int, int]]:
    """``(phase, first step, last step + 1)`` of each run of one phase."""
    spans: list[tuple[str, int, int]] = []
    for i, phase in enumerate(phases):
        if spans and spans[-1][0] == phase:
            spans[-1] = (phase, spans[-1][1], i + 1)
        else:
            spans.append((phase, i, i + 1))
    return spans


def plot_ac_trace(record: Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """PNG of one AC episode: similarity per step (τ dashed), the steps where the plan was replaced and, for a
    trace with the world arrays (LIBERO's gripper and distances), the task phase of every step as the background
    (reach, carry, place)."""
    from eval_libero.reporting.traces import phases
    trace = record.get("trace")
    if not trace:
        raise ValueError(f"record {record.get('key')} has no AC trace")
    plt = _pyplot()
    sims = [math.nan if s is None else s for s in trace["similarity"]]
    steps = range(len(sims))
    fig, ax = plt.subplots(figsize=(7, 3), dpi=110)
    if trace.get("gripper"):
        shown: set[str] = set()
        for phase, first, end in _phase_spans(phases(trace)):
            ax.axvspan(first - 0.5, end - 0.5, color=PHASE_COLOURS[phase], lw=0,
                       label=None if phase in shown else phase)
            shown.add(phase)
    measured = [(i, v) for i, v in zip(steps, sims, strict=True) if not math.isnan(v)]  # queried steps only
    ax.plot([i for i, _ in measured], [v for _, v in measured], lw=1, marker=".", ms=3, label="similarity")
    tau = record["params"].get("tau")
    if tau is not None and math.isfinite(float(tau)):
        ax.axhline(float(tau), ls="--", color="gray", lw=1, label=f"τ = {tau}")
    replans = [i for i, flag in enumerate(trace["replanned"]) if flag]
    finite = [s for s in sims if not math.isnan(s)]
    floor = min(finite) if finite else 0.0
    ax.scatter(replans, [floor] * len(replans), marker="|", color="red", s=80, label="replanned")
    ax.set_xlabel("control step")
    ax.set_ylabel("cos(queue head, new head)")
    outcome = "success" if record["success"] else "failure"
    ax.set_title(f"{record['method']} P={record['P']:g} task {record['task']} init {record['init']}: {outcome}")
    ax.legend(fontsize=8, loc="lower right")
    return _save(plt, fig, path)


def sweep_points(
    records: Iterable[Mapping[str, Any]], method: str, param: str
) -> dict[float, list[tuple[Any, int, int]]]:
    """Per P, ``(value, successes, trials)`` of ``method``'s records grouped by ``params[param]`` (sorted;
    errors left out). A record without ``param`` ran it at its default (AC's ``stats`` / ``chunk`` are left out
    of the params there): value ``None``."""
    groups: dict[tuple[float, Any], list[bool]] = {}
    for r in _distinct(records):
        if not _ran(r) or r["method"] != method:
            continue
        groups.setdefault((float(r["P"]), r["params"].get(param)), []).append(bool(r["success"]))
    out: dict[float, list[tuple[Any, int, int]]] = {}
    for (level, value), outcomes in groups.items():
        out.setdefault(level, []).append((value, sum(outcomes), len(outcomes)))
    for points in out.values():
        points.sort(key=lambda p: (p[0] is not None, not _numeric(p[0]), p[0] if _numeric(p[0]) else str(p[0])))
    return dict(sorted(out.items()))


def _numeric(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def plot_sweeps(
    records: Sequence[Mapping[str, Any]], sweeps: Sequence[tuple[str, str]], path: str | os.PathLike[str]
) -> Path:
    """PNG with one panel per ``(method, param)`` sweep: success (Wilson bars) against the value, a line per P."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(sweeps), figsize=(4.5 * len(sweeps), 3.6), dpi=110, squeeze=False)
    for ax, (method, param) in zip(axes[0], sweeps, strict=True):
        by_level = sweep_points(records, method, param)
        values = list(dict.fromkeys(v for points in by_level.values() for v, _, _ in points))
        categorical = not all(_numeric(v) for v in values)  # e.g. metric cos / l2, stats raw / checkpoint
        if categorical:
            ax.set_xticks(range(len(values)), ["default" if v is None else str(v) for v in values])
        for level, points in by_level.items():
            xs = [values.index(v) if categorical else float(v) for v, _, _ in points]
            rates = [s / n for _, s, n in points]
            bounds = [wilson_interval(s, n) for _, s, n in points]
            yerr = [[max(0.0, r - lo) for r, (lo, _) in zip(rates, bounds, strict=True)],
                    [max(0.0, hi - r) for r, (_, hi) in zip(rates, bounds, strict=True)]]
            ax.errorbar(xs, rates, yerr=yerr, marker="o", capsize=3, label=f"P={level:g} cm/s")
        ax.set_xlabel(f"{method}: {param}")
        _success_axes(ax)
    return _save(plt, fig, path)
