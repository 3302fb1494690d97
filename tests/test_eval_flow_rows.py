"""π0-family rows stacked into one call (``eval_libero.run.loop._FlowRows``): N environments of a SmolVLA / π0
checkpoint share one ``predict_action_chunk`` per step, guided or not.

Each stacked row's chunk must be the chunk that row gets alone from the same noise (its language tokens padded to
the checkpoint's ``tokenizer_max_length``, the pads masked), and velocity guidance over the stacked rows must be
each row guided alone; a refilled row starts unguided while the others keep their past. Real LeRobot classes with
tiny random weights; the shipped camera policy runs the harness end to end.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from eval_libero.methods import method_spec
from eval_libero.run.loop import _FlowRows, _Slot
from sgac_vla.testing import lerobot_policies as tp

TOKENS, MASK = "observation.language.tokens", "observation.language.attention_mask"


class _Preprocessed:
    """A bound policy whose ``preprocess`` hands back the row the test put in ``obs``."""

    def preprocess(self, obs: dict[str, Any]) -> dict[str, Any]:
        return obs["row"]


def _rows_of(policy: Any, lengths: tuple[int, ...], seed: int) -> list[dict[str, Any]]:
    """One-row batches of different language lengths (different tasks), each with a task string."""
    out = []
    for i, length in enumerate(lengths):
        row = tp.make_batch(policy, 1, seed=seed + 10 * i, num_tokens=length)
        row[MASK] = torch.ones_like(row[MASK])
        out.append({**row, "task": [f"task {i}"]})
    return out


def _slots(n: int, seed: int = 3) -> list[_Slot]:
    return [_Slot(index=i, policy=_Preprocessed(), generator=torch.Generator().manual_seed(seed + i))  # type: ignore[arg-type]
            for i in range(n)]


def _step(rows: _FlowRows, slots: list[_Slot], batch: list[dict[str, Any]]) -> list[torch.Tensor]:
    for slot, row in zip(slots, batch, strict=True):
        slot.obs = {"row": row}
        rows.observe(slot)
    rows.commit(slots)
    return rows.chunks(slots, 0, {})


def _alone(policy: Any, row: dict[str, Any], generator: torch.Generator) -> torch.Tensor:
    config = policy.config
    noise = torch.randn((1, int(config.chunk_size), int(config.max_action_dim)), generator=generator)
    inputs = {k: v for k, v in row.items() if isinstance(v, torch.Tensor)}
    with torch.no_grad():
        return policy.predict_action_chunk(inputs, noise=noise)


@pytest.fixture(scope="module", params=["smolvla", "pi0"])
def policy(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Any:
    if request.param == "smolvla":
        return tp.make_tiny_smolvla(Path(tmp_path_factory.mktemp("smolvla")), tokenizer_max_length=12).eval()
    return tp.make_tiny_pi0(tokenizer_max_length=12).eval()


def test_a_stacked_row_gets_the_chunk_it_gets_alone(policy: Any) -> None:
    rows = _FlowRows((policy, None, lambda chunk: chunk), n=3)
    slots = _slots(3)
    for slot in slots:
        rows.start(slot)
    batch = _rows_of(policy, (4, 7, 12), seed=1)
    chunks = _step(rows, slots, batch)
    assert rows._batch is not None and rows._batch[TOKENS].shape == (3, 12), "padded to tokenizer_max_length"
    assert rows._batch["task"] == ["task 0", "task 1", "task 2"]
    for i, chunk in enumerate(chunks):
        expected = _alone(policy, batch[i], torch.Generator().manual_seed(3 + i))
        assert chunk.shape == expected.shape == (1, policy.config.chunk_size, policy.config.action_feature.shape[0])
        torch.testing.assert_close(chunk, expected, atol=1e-5, rtol=1e-4)
    # only the asking rows come back, from a call over all three (the others' noise is zeros)
    assert len(rows.chunks(slots[1:2], 0, {})) == 1
    with pytest.raises(ValueError, match=r"more than the checkpoint's tokenizer_max_length=12"):
        _step(rows, slots, _rows_of(policy, (4, 13, 2), seed=2))
    with pytest.raises(ValueError, match="take no sampler arguments"):
        rows.chunks(slots[:1], 0, {"inference_delay": 2})


def test_stacked_rows_are_guided_each_as_alone_and_a_refilled_row_starts_unguided(policy: Any) -> None:
    spec = method_spec("sg", {"w": 1.0})
    steps = [_rows_of(policy, (5, 9), seed=s) for s in (20, 30, 40)]

    handle = spec.config().guidance.apply(policy)
    try:
        rows = _FlowRows((policy, None, lambda chunk: chunk), n=2)
        rows.attach(handle, [])
        slots = _slots(2)
        for slot in slots:
            rows.start(slot)
        stacked = [_step(rows, slots, batch) for batch in steps[:2]]
        rows.start(slots[1])  # row 1's episode ends; its next one starts at the third step
        stacked.append(_step(rows, slots, steps[2]))
    finally:
        handle.remove()

    for i in range(2):
        alone = []
        generator = torch.Generator().manual_seed(3 + i)
        handle = spec.config().guidance.apply(policy)
        try:
            for k, batch in enumerate(steps):
                if k == 2 and i == 1:
                    handle.reset()
                row = batch[i]
                handle.observe({key: v for key, v in row.items()})
                with handle.querying():
                    alone.append(_alone(policy, row, generator))
        finally:
            handle.remove()
        for k in range(3):
            torch.testing.assert_close(stacked[k][i], alone[k], atol=1e-5, rtol=1e-4)
    # the guidance acts (the second step is not the unguided chunk) and a fresh row is exactly unguided
    plain = _alone(policy, steps[1][0], _replayed(3, 1, policy))
    assert not torch.allclose(stacked[1][0], plain, atol=1e-4)
    torch.testing.assert_close(stacked[2][1], _alone(policy, steps[2][1], _replayed(4, 2, policy)), atol=1e-5,
                               rtol=1e-4)


def _replayed(seed: int, draws_before: int, policy: Any) -> torch.Generator:
    """A row's generator after ``draws_before`` chunk draws."""
    config = policy.config
    generator = torch.Generator().manual_seed(seed)
    for _ in range(draws_before):
        torch.randn((1, int(config.chunk_size), int(config.max_action_dim)), generator=generator)
    return generator


@pytest.mark.slow
def test_the_camera_policy_runs_both_guidances_on_stacked_rows(tmp_path: Path) -> None:
    """The shipped SmolVLA at 2 envs per worker: velocity SG and activation steering run without errors, and the
    run setup says the rows were stacked."""
    from eval_libero.policies import CAMERA_POLICY_DIR, LeRobotSource
    from eval_libero.run.loop import run_loop
    from eval_libero.run.planning import EnvSettings, plan_episodes
    from eval_libero.run.records import run_setup
    from eval_libero.sim.render import LOWPOLY

    source = LeRobotSource(str(CAMERA_POLICY_DIR), device="cpu")
    settings = EnvSettings(max_steps=3, image_size=64, render=LOWPOLY, convention=source.convention)  # type: ignore[arg-type]
    # block -2: steering the last block changes nothing (the expert reads keys and values from a block's input)
    specs = [method_spec("sg"), method_spec("sg", {"kind": "activation", "layers": [-2]})]
    episodes = plan_episodes(specs, [1.0], [0], 2, [0])
    records = list(run_loop(episodes, source, settings, n=2))
    assert len(records) == 4 and all(r["error"] is None for r in records), [r.get("traceback") for r in records]
    assert all(r["steps"] == 3 for r in records)
    assert run_setup(source, settings, episodes, envs_per_worker=2)["run"] == {"envs_per_worker": 2, "rows": "stacked"}
    assert "rows" not in run_setup(source, settings, episodes, envs_per_worker=1).get("run", {})


def test_several_envs_per_worker_with_guidance_need_a_stacking_checkpoint() -> None:
    from eval_libero.cli import _check_batchable
    from eval_libero.policies import CAMERA_POLICY_DIR, LeRobotSource, ScriptedSource

    camera = LeRobotSource(str(CAMERA_POLICY_DIR), device="cpu")
    assert camera.row_family == "velocity"
    _check_batchable(camera, [method_spec("sg"), method_spec("ag"), method_spec("cl")], "camera")  # accepted
    with pytest.raises(ValueError, match=r"guided methods \['sg'\] needs a LeRobot DiffusionPolicy or π0 / π0.5 / "
                                         r"SmolVLA checkpoint; policy 'scripted' is not one"):
        _check_batchable(ScriptedSource(), [method_spec("sg"), method_spec("cl")], "scripted")
    with pytest.raises(ValueError, match="method rtc"):
        _check_batchable(camera, [method_spec("rtc")], "camera")
