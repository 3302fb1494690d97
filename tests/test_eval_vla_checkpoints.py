"""LeRobot π0 / π0.5 / SmolVLA checkpoints in LeRobot's LIBERO layout run in ``sgac-eval --policy DIR`` unchanged.

Each tiny checkpoint (real LeRobot classes, random weights, saved with its processors; its tokenizer named by hub
id and served from a temporary HF cache) runs camera episodes under the ``lerobot`` convention with ol, cl, sg
(velocity), sg (activation steering of two VLM layers) and sg+ac at P = 0 and 2 cm/s: every episode must end
without an error. Camera episodes cost ~0.1–0.25 s per step here, so episodes are 3 steps long.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from vla_checkpoints import KINDS, build_libero_checkpoint, loading, offline_hub_cache, write_hub_cache

from eval_libero.cli import main
from eval_libero.run.records import RESULTS_FILE, read_results

pytestmark = pytest.mark.slow

STEPS = 3
ACTIVATION_LAYERS = {"pi0": [0, 1], "pi05": [0, 1], "smolvla": [-2, -1]}


@pytest.fixture(scope="module")
def hub_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_hub_cache(tmp_path_factory.mktemp("hub"))


def _run(kind: str, checkpoint: Path, cache: Path, out: Path, methods: list[str], config: str) -> list[dict]:
    config_file = out.parent / f"{out.name}.yaml"
    config_file.write_text(config)
    argv = [
        "--policy", str(checkpoint), "--methods", *methods, "--P", "0", "2", "--tasks", "0", "--episodes", "1",
        "--config", str(config_file), "--out", str(out), "--no-progress",
    ]
    with offline_hub_cache(cache), loading(kind):
        assert main(argv) == 0
    return read_results(out / RESULTS_FILE)


@pytest.mark.parametrize("kind", KINDS)
def test_lerobot_libero_checkpoint_runs_every_method(kind: str, hub_cache: Path, tmp_path: Path) -> None:
    checkpoint = build_libero_checkpoint(kind, tmp_path / kind, hub_cache)
    env = f"env: {{max_steps: {STEPS}, num_wait_steps: 1, image_size: 32}}\n"
    records = _run(kind, checkpoint, hub_cache, tmp_path / "velocity", ["ol", "cl", "sg", "sg+ac"], env)
    layers = ACTIVATION_LAYERS[kind]
    steering = env + f"methods: {{sg: {{kind: activation, layers: {layers}}}}}\n"
    records += _run(kind, checkpoint, hub_cache, tmp_path / "activation", ["sg"], steering)

    assert len(records) == 10  # 4 methods + activation SG, at P = 0 and 2
    for record in records:
        assert record["error"] is None, (record["method"], record["P"], record.get("traceback"))
        assert record["steps"] == STEPS
    by_method = {(r["method"], r["params"].get("kind"), r["P"]) for r in records}
    assert ("sg", "activation", 2.0) in by_method and ("sg", "activation", 0.0) in by_method
    ol = next(r for r in records if r["method"] == "ol")
    assert ol["params"]["h"] == 5  # the checkpoint's n_action_steps, as the config leaves methods.ol.h unset
    assert ol["model_calls"] == 1
    cl = next(r for r in records if r["method"] == "cl")
    assert cl["model_calls"] == STEPS
    run_config = json.loads((tmp_path / "velocity" / "run_config.json").read_text())
    assert run_config["settings"]["convention"] == "lerobot"
    assert run_config["settings"]["max_steps"] == STEPS
