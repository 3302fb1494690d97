"""AC's decisions and executed actions against a frozen table, for every kind of option combination.

``tests/data/ac_decisions.npz`` was written once by :func:`record` from the rule as it stood before it was composed
of parts (a comparison, a keep policy, a schedule), on seeded chunk streams; it is never rewritten to make a test
pass. Each case is a set of :class:`~sgac_vla.execution.rules.AdaptiveChunkingRule` options — every comparison
(metric, statistics space, centring, window, gripper split) crossed with every keep policy (append, keep m, blend λ,
none) and every schedule (period, confirm, probe), plus the shipped default and the paper's rule — with ``chunk``
and a 2-step latency spread over them. Per case and control step the table holds the executed action, whether the
row merged a chunk and replaced its plan, the similarity, and the action's age; per case the calibrated τ and the
rule's ``describe()``. Every value must match bit for bit.

The streams (:func:`stream`) are drawn from NumPy's PCG64 with a fixed seed per case; the table stores their
SHA-256, so a changed stream is reported as such instead of as a changed rule.

Write the table (only from a reference rule): ``.venv/bin/python tests/test_ac_decisions.py --write``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from sgac_vla.execution import (
    DEFAULT_AC_RULE,
    ActionStats,
    AdaptiveChunkingRule,
    Comparison,
    KeepPolicy,
    Latency,
    Probe,
    Schedule,
)
from sgac_vla.executors import AdaptiveChunking

TABLE = Path(__file__).parent / "data" / "ac_decisions.npz"
H, D, STEPS = 8, 3, 14
"""Chunk length, action dimensions (the last one a gripper command) and control steps per case."""
LATENCY_MS = 100.0
"""The latency of the cases run with one: 2 control steps of 50 ms."""

COMPARISONS: list[dict[str, Any]] = [
    {"tau": 0.9},
    {"tau": math.inf},
    {"tau": -1.0},
    {"tau": 0.3, "metric": "l1"},
    {"tau": 0.5, "metric": "l2", "stats": "zscore"},
    {"tau": 0.8, "stats": "minmax", "center": False},
    {"tau": 0.9, "window": 3},
    {"tau": 0.9, "gripper": 2, "stats": "minmax"},
    {"tau": 0.4, "metric": "l2", "gripper": 0, "window": 2, "stats": "zscore", "center": False},
]
KEEPS: list[dict[str, Any]] = [
    {"blend": None},
    {"blend": None, "keep": 0},
    {"blend": None, "keep": 2},
    {"blend": 0.3},
    {"blend": 1.0},
    {"blend": None, "append": False},
]
SCHEDULES: list[dict[str, Any]] = [
    {"period": 1},
    {"period": 3},
    {"period": 1, "confirm": 3},
    {"period": 2, "confirm": 2},
    {"period": 1, "probe": 2},
]
STATS = {
    "zscore": {"mean": [0.1, -0.2, 0.0], "std": [0.5, 2.0, 1.0]},
    "minmax": {"min": [-2.0, -1.0, -1.0], "max": [2.0, 3.0, 1.0]},
}


def cases() -> list[dict[str, Any]]:
    """The option sets, in the table's order: the shipped default, the paper's rule, then the product."""
    out: list[dict[str, Any]] = [{}, {"tau": 0.97, "blend": None, "period": 1}]
    for compare in COMPARISONS:
        for keep in KEEPS:
            for schedule in SCHEDULES:
                i = len(out)
                options = {**compare, **keep, **schedule}
                if i % 2:
                    options["chunk"] = 5
                if i % 3 == 1 and "probe" not in options:
                    options["latency_ms"] = LATENCY_MS
                out.append(options)
    return out


def stream(case: int, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Case ``case``'s chunks ``(STEPS, samples, H, D)`` (one per control step, whether asked for or not) and the
    probe's early predictions ``(STEPS, H, D)``: a smooth random walk of the arm with a gripper command that
    flips, and per step a noise level of 0.02, 0.3 or 1.5 (so chunks agree, disagree a little, or a lot)."""
    rng = np.random.default_rng(1000 + case)
    walk = np.cumsum(0.3 * rng.standard_normal((STEPS + H, D)), axis=0)
    walk[:, 2] = np.where(np.cumsum(rng.random(STEPS + H) < 0.15) % 2 == 0, 1.0, -1.0)
    noise = rng.choice([0.02, 0.3, 1.5], size=STEPS)
    chunks = np.stack([walk[t : t + H] + noise[t] * rng.standard_normal((samples, H, D)) for t in range(STEPS)])
    early = chunks[:, 0] + 0.1 * rng.standard_normal((STEPS, H, D))
    return chunks.astype(np.float32), early.astype(np.float32)


def rule_options(options: dict[str, Any]) -> dict[str, Any]:
    """The rule's keyword options of a case (statistics by name resolved, the latency left out)."""
    out = {k: v for k, v in options.items() if k != "latency_ms"}
    if isinstance(out.get("stats"), str):
        out["stats"] = ActionStats.from_mapping(STATS[out["stats"]])
    return out


class Source:
    """A chunk policy over a case's stream: the chunk of the observed step; with a probe, the early prediction
    when the probe agrees with it (what :func:`sgac_vla.diffusion.probe.probed_generate_actions` returns)."""

    def __init__(self, chunks: np.ndarray, early: np.ndarray, sampled: bool) -> None:
        self.chunks, self.early, self.sampled = torch.from_numpy(chunks), torch.from_numpy(early), sampled

    def __call__(self, t: int, probe: Probe | None = None) -> torch.Tensor:
        if probe is not None and probe.agrees(self.early[t][None]):
            return self.early[t][None]
        chunk = self.chunks[t]  # (samples, H, D)
        return chunk[None] if self.sampled else chunk[:1]


def run(executor: AdaptiveChunking) -> dict[str, np.ndarray]:
    """Step ``executor`` over its stream: per step the action ``(D,)``, queried, replanned, similarity and age."""
    actions = np.stack([executor.step(t)[0].numpy() for t in range(STEPS)])
    trace = executor.trace
    return {
        "actions": actions.astype(np.float32),
        "queried": np.array([bool(s.queried[0]) for s in trace]),
        "replanned": np.array([bool(s.replanned[0]) for s in trace]),
        "similarity": np.array([float(s.similarity[0]) for s in trace], dtype=np.float32),
        "age": np.array([float(s.age[0]) for s in trace], dtype=np.float32),  # type: ignore[index]
    }


def calibration_samples() -> tuple[torch.Tensor, torch.Tensor]:
    """Two chunk sets ``(64, H, D)`` sampled at the same 64 observations (for :meth:`calibrated`)."""
    rng = np.random.default_rng(7)
    base = rng.standard_normal((64, 1, D))
    first, second = (base + 0.3 * rng.standard_normal((64, H, D)) for _ in range(2))
    return torch.from_numpy(first.astype(np.float32)), torch.from_numpy(second.astype(np.float32))


def record(build: Any) -> dict[str, np.ndarray]:
    """The table for ``build(source, options, latency) -> AdaptiveChunking`` over every case (stacked per field)."""
    per_case: dict[str, list[np.ndarray]] = {}
    taus, describes, digest = [], [], hashlib.sha256()
    first, second = calibration_samples()
    for i, options in enumerate(cases()):
        samples = options.get("confirm", 1)
        chunks, early = stream(i, samples)
        digest.update(chunks.tobytes())
        digest.update(early.tobytes())
        source = Source(chunks, early, sampled=samples > 1)
        executor = build(source, rule_options(options), Latency(options.get("latency_ms", 0.0)))
        for key, value in run(executor).items():
            per_case.setdefault(key, []).append(value)
        taus.append(executor.rule.calibrated(first, second, quantile=0.1).tau)
        describes.append(executor.describe())
    return {
        **{key: np.stack(values) for key, values in per_case.items()},
        "calibrated_tau": np.array(taus, dtype=np.float64),
        "describe": np.array(json.dumps(describes)),
        "streams_sha256": np.array(digest.hexdigest()),
        "cases": np.array(json.dumps(cases())),
    }


def _from_options(source: Source, options: dict[str, Any], latency: Latency) -> AdaptiveChunking:
    return AdaptiveChunking(source, latency=latency, **options)


def _from_parts(source: Source, options: dict[str, Any], latency: Latency) -> AdaptiveChunking:
    """The case's rule composed by hand: each part from its own defaults and the case's fields of it (every case
    but the shipped default sets ``tau``, ``blend`` and ``period``, where the shipped parts differ from those)."""
    if not options:
        return AdaptiveChunking.from_rule(source, DEFAULT_AC_RULE, latency=latency)
    assert {"tau", "blend", "period"} <= set(options)
    parts = [cls(**{f.name: options[f.name] for f in dataclasses.fields(cls) if f.name in options})
             for cls in (Comparison, KeepPolicy, Schedule)]
    rule = AdaptiveChunkingRule(*parts, chunk=options.get("chunk"))
    return AdaptiveChunking(source, rule, latency=latency)


def _check(got: dict[str, np.ndarray], want: Any) -> None:
    assert str(got["cases"]) == str(want["cases"]), "the cases changed: the table no longer describes them"
    assert str(got["streams_sha256"]) == str(want["streams_sha256"]), "the chunk streams changed (NumPy's PCG64?)"
    assert json.loads(str(got["describe"])) == json.loads(str(want["describe"]))
    for key in ("queried", "replanned", "actions", "similarity", "age", "calibrated_tau"):
        a, b = got[key], want[key]
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():  # bit for bit (NaN, -0.0)
            bad = [i for i in range(len(b)) if i >= len(a) or a[i].tobytes() != b[i].tobytes()]
            raise AssertionError(f"{key} differs from the table in {len(bad)} cases, first {cases()[bad[0]]}")


@pytest.fixture(scope="module")
def table() -> Any:
    return np.load(TABLE)


def test_the_table_is_small_and_its_cases_both_keep_and_replace(table: Any) -> None:
    assert TABLE.stat().st_size < 100_000
    replanned = table["replanned"][:, 1:][table["queried"][:, 1:]]  # every merge after the first
    assert 0.2 < replanned.mean() < 0.8, "the streams exercise both decisions"


def test_every_option_combination_decides_and_acts_as_the_table_says(table: Any) -> None:
    _check(record(_from_options), table)


def test_the_rule_composed_of_its_parts_decides_and_acts_as_the_table_says(table: Any) -> None:
    _check(record(_from_parts), table)


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit(f"usage: {sys.argv[0]} --write (writes {TABLE} from the rule as it is now)")
    TABLE.parent.mkdir(exist_ok=True)
    np.savez_compressed(TABLE, **record(_from_options))
    print(f"wrote {TABLE} ({TABLE.stat().st_size} bytes)")
