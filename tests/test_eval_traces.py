"""Every record carries a compact per-step trace: executed actions' ages, replans, AC's similarity, the
gripper command and the hand–bowl / bowl–plate distances, with per-episode summaries."""

from __future__ import annotations

from eval_libero.methods import method_spec
from eval_libero.policies import ScriptedSource
from eval_libero.run.loop import EpisodeLoop
from eval_libero.run.planning import EnvSettings, plan_episodes
from eval_libero.run.schema import check_record

STEPS = 24


def test_records_of_every_method_carry_a_trace_of_ages_replans_gripper_and_distances() -> None:
    episodes = plan_episodes([method_spec(m) for m in ("ol", "cl", "ac")], [1.0], [0], 1, [7])
    loop = EpisodeLoop(ScriptedSource(), EnvSettings(max_steps=STEPS))
    try:
        records = {e.method.name: loop.run_one(e) for e in episodes}
    finally:
        loop.close()
    for name, record in records.items():
        assert record["error"] is None, record.get("traceback")
        check_record(record)  # the schema knows every trace field
        trace = record["trace"]
        assert {len(v) for v in trace.values()} == {record["steps"]} == {STEPS}, name
        assert set(trace["gripper"]) <= {-1, 0, 1}
        assert all(d > 0 for d in trace["hand_bowl_mm"] + trace["bowl_plate_mm"])
        assert record["replan_rate"] == round(record["replans"] / record["steps"], 4)
        assert record["age_max"] == max(trace["age"]) and record["age_mean"] is not None
    h = records["ol"]["params"]["h"]
    assert records["ol"]["trace"]["age"] == [t % h for t in range(STEPS)]  # OL runs h actions of each chunk
    assert set(records["cl"]["trace"]["age"]) == {0}
    assert all(s is None for s in records["cl"]["trace"]["similarity"])
    assert any(s is not None for s in records["ac"]["trace"]["similarity"])  # AC measured its similarity
    hand = records["cl"]["trace"]["hand_bowl_mm"]
    assert hand[-1] < hand[0]  # the scripted expert moves towards the bowl
