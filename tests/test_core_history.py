import pytest
import torch

from sgac_vla import ObservationHistory


def _obs(v: float, b: int = 2) -> dict[str, torch.Tensor]:
    return {"observation.state": torch.full((b, 3), v), "observation.image": torch.full((b, 1, 2, 2), v)}


def test_first_step_past_equals_current():
    h = ObservationHistory(n_obs_steps=1, delta_t=1)
    h.push(_obs(0.0))
    assert not h.has_past()
    assert torch.equal(h.past()["observation.state"], h.frame(0)["observation.state"])


def test_past_is_delta_t_steps_back():
    h = ObservationHistory(n_obs_steps=1, delta_t=2)
    for v in range(5):
        h.push(_obs(float(v)))
    assert h.has_past()
    assert torch.all(h.past()["observation.state"] == 2.0)
    assert torch.all(h.frame(0)["observation.state"] == 4.0)


def test_window_is_one_step_older_for_dp():
    h = ObservationHistory(n_obs_steps=2, delta_t=1)
    assert h.capacity == 3
    h.push(_obs(0.0))
    cur, past = h.window(0), h.window(1)
    assert cur["observation.state"].shape == (2, 2, 3)
    assert torch.equal(cur["observation.state"], past["observation.state"])  # warm-up: past == current
    h.push(_obs(1.0))
    assert h.window(0)["observation.state"][0, :, 0].tolist() == [0.0, 1.0]
    assert h.window(1)["observation.state"][0, :, 0].tolist() == [0.0, 0.0]
    h.push(_obs(2.0))
    h.push(_obs(3.0))
    assert h.window(0)["observation.state"][0, :, 0].tolist() == [2.0, 3.0]
    assert h.window(1)["observation.state"][0, :, 0].tolist() == [1.0, 2.0]


def test_rows_reset_independently():
    h = ObservationHistory(n_obs_steps=1, delta_t=1)
    h.push(_obs(0.0))
    h.push(_obs(1.0))
    h.reset(rows=[1])
    h.push({k: torch.stack([torch.full_like(v[0], 2.0), torch.full_like(v[0], 9.0)]) for k, v in _obs(0.0).items()})
    past = h.past()["observation.state"]
    assert past[0, 0].item() == 1.0  # row 0 keeps its history
    assert past[1, 0].item() == 9.0  # row 1 restarted: past == its current
    assert not h.has_past()


def test_reset_clears_everything_and_bare_tensors_work():
    h = ObservationHistory()
    h.push(torch.zeros(1, 4))
    h.push(torch.ones(1, 4))
    assert torch.equal(h.past(), torch.zeros(1, 4))
    h.reset()
    assert len(h) == 0
    with pytest.raises(RuntimeError, match="empty"):
        h.past()


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="delta_t"):
        ObservationHistory(delta_t=0)
    with pytest.raises(ValueError, match="n_obs_steps"):
        ObservationHistory(n_obs_steps=0)
    h = ObservationHistory()
    h.push(_obs(0.0))
    with pytest.raises(ValueError, match="observation.state"):
        h.push({"observation.state": torch.zeros(2, 4), "observation.image": torch.zeros(2, 1, 2, 2)})
    with pytest.raises(ValueError, match="missing"):
        h.push({"observation.state": torch.zeros(2, 3)})


def test_non_tensor_entries_are_kept():
    h = ObservationHistory()
    h.push({"observation.state": torch.zeros(1, 2), "task": ["a"]})
    h.push({"observation.state": torch.ones(1, 2), "task": ["b"]})
    assert h.past()["task"] == ["a"]
