"""The method registry: one typed class per method, one default per parameter, the record format's legacy values,
no branch on a method's name outside the registry, and a new method added in one file."""

from __future__ import annotations

import ast
import json
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

from eval_libero.config import DEFAULT_CONFIG
from eval_libero.methods import METHODS, RECORD_FORMAT, default_params, from_record, method_spec
from eval_libero.methods.base import Method
from sgac_vla.execution import DEFAULT_AC, PAPER_AC
from sgac_vla.executors import executor_defaults
from sgac_vla.guidance import DEFAULT_W

REPO = Path(__file__).resolve().parents[1]
TOY = REPO / "docs" / "examples" / "repeat_method.py"


def _committed_records() -> list[tuple[Path, dict]]:
    out = []
    for file in sorted((REPO / "docs" / "results").glob("*/results.jsonl")):
        out += [(file, json.loads(line)) for line in file.read_text(encoding="utf-8").splitlines() if line.strip()]
    return out


def test_every_committed_record_decodes_to_its_method_and_encodes_back_to_its_own_params_and_key() -> None:
    records = _committed_records()
    assert len(records) > 10_000
    for file, record in records:
        method = from_record(record["method"], record["params"])
        assert method.params == record["params"], (file, record["key"])
        assert method.label == json.loads(record["key"])[0], (file, record["key"])


def test_a_missing_parameter_means_its_legacy_value_never_its_default() -> None:
    shipped = method_spec("ac")
    assert (shipped.tau, shipped.blend, shipped.period) == tuple(DEFAULT_AC[k] for k in ("tau", "blend", "period"))
    old = from_record("ac", {"metric": "cos", "tau": 0.97})  # a record written before blend / period existed
    assert (old.tau, old.blend, old.period) == (PAPER_AC["tau"], PAPER_AC["blend"], PAPER_AC["period"])
    assert old == method_spec("ac", dict(PAPER_AC))
    assert old.label == 'ac{"metric": "cos", "tau": 0.97}'
    with pytest.raises(ValueError, match="lacks parameter 'lam'"):
        from_record("ema", {})  # lam has no legacy value: every ema record stores it
    with pytest.raises(ValueError, match="parameters it lacks: \\['warp'\\]"):
        from_record("cl", {"warp": 1})
    with pytest.raises(ValueError, match="record format 2"):
        from_record("cl", {}, version=RECORD_FORMAT + 1)


def test_one_default_per_parameter_for_api_yaml_and_cli() -> None:
    assert DEFAULT_CONFIG["methods"] == default_params()
    ac = METHODS["ac"].parameters()
    for key, value in executor_defaults("ac").items():
        if key != "stats":  # the method names the space ("raw"), the rule takes the statistics object (None)
            assert ac[key] == value, key
    assert METHODS["ema"].parameters()["lam"] == executor_defaults("ema")["lam"]
    bid = METHODS["bid"].parameters()
    assert all(bid[k] == v for k, v in executor_defaults("bid").items())
    assert METHODS["sg"].parameters()["w"] == METHODS["sg+ac"].parameters()["w"] == DEFAULT_W
    for name, cls in METHODS.items():
        built = method_spec(name, n_action_steps=8) if name != "ag" else method_spec(name)
        assert isinstance(built, cls) and isinstance(built, Method)
        values = built.values()
        assert set(values) == set(cls.parameters()), name


def test_unknown_names_parameters_and_values_are_refused_naming_them() -> None:
    listing = re.escape("unknown method 'warp'; choose from ol, cl, ema, bid, sg, ac, sg+ac, ag, rtc")
    with pytest.raises(ValueError, match=listing):
        method_spec("warp")
    with pytest.raises(ValueError, match="method 'ema' has no parameter 'tau'"):
        method_spec("ema", {"tau": 0.5})
    with pytest.raises(ValueError, match="methods.ac.stats must be one of raw, checkpoint, got 'warp'"):
        method_spec("ac", {"stats": "warp"})
    with pytest.raises(ValueError, match="methods.ol.prefetch must be true or false"):
        method_spec("ol", {"prefetch": "yes"})
    with pytest.raises(ValueError, match="methods.rtc.schedule must be one of"):
        method_spec("rtc", {"schedule": "warp"})


def _string_compares(tree: ast.AST, names: set[str]) -> list[str]:
    def constants(node: ast.AST) -> set[str]:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return {node.value}
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            return set().union(*(constants(e) for e in node.elts)) if node.elts else set()
        return set()

    hits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(constants(n) & names for n in (node.left, *node.comparators)):
            hits.append(f"{node.lineno}: {ast.unparse(node)}")
    return hits


def test_no_branch_on_a_method_name_outside_the_registry() -> None:
    names = set(METHODS)
    found = []
    for file in sorted((REPO / "eval_libero").rglob("*.py")):
        if "methods" in file.relative_to(REPO / "eval_libero").parts:
            continue
        found += [f"{file.relative_to(REPO)}:{hit}" for hit in _string_compares(ast.parse(file.read_text()), names)]
    assert found == []


def test_a_method_added_in_one_file_runs_through_sgac_eval(tmp_path: Path) -> None:
    """The docs' example (docs/examples/repeat_method.py): a new rule with one parameter, registered by its own
    module alone (as a module dropped into ``eval_libero/methods/`` is), is listed, configured from YAML, validated
    and run by ``sgac-eval`` like a built-in method, and its records decode through the record format."""
    config = tmp_path / "toy.yaml"
    config.write_text("run: {benchmark: pusht, tasks: [0]}\nenv: {max_steps: 24}\nmethods: {repeat: {k: 3}}\n")
    out = tmp_path / "out"
    script = (
        "import runpy, sys; runpy.run_path(sys.argv[1]); from eval_libero.cli import main; "
        "sys.exit(main(sys.argv[2:]))"
    )
    argv = ["--methods", "repeat", "--P", "1", "--episodes", "1", "--config", str(config), "--out", str(out),
            "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", script, str(TOY), *argv], capture_output=True, text=True, env=env,
                          timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    records = {r["method"]: r for r in map(json.loads, (out / "results.jsonl").read_text().splitlines())}
    assert records["repeat"]["error"] is None and records["repeat"]["params"] == {"k": 3}
    assert records["repeat"]["steps"] == 24 and records["repeat"]["model_calls"] == 8  # a call every k = 3 steps
    assert json.loads(records["repeat"]["key"])[0] == 'repeat{"k": 3}'
    runpy.run_path(str(TOY))  # registered in this process too: its values are refused like a built-in's
    try:
        with pytest.raises(ValueError, match="methods.repeat.k must be an int >= 1, got 0"):
            method_spec("repeat", {"k": 0})
        assert from_record("repeat", {"k": 3}) == method_spec("repeat", {"k": 3})
    finally:
        METHODS.pop("repeat", None)
