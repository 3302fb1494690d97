import math
import subprocess
import sys

import pytest
import torch
from torch import nn

from sgac_vla import NEGATIVES, apply_self_guidance, guide, resolve_negative
from sgac_vla.guidance import NoisedObservation, TimestepShift, check_weight
from sgac_vla.patching import PatchSet


def test_guide_formula_and_exactness():
    cond, neg = torch.randn(3, 4), torch.randn(3, 4)
    torch.testing.assert_close(guide(cond, neg, 1.5), 2.5 * cond - 1.5 * neg)
    assert torch.equal(guide(cond, neg, 0.0), cond)
    assert torch.equal(guide(cond, cond.clone(), 3.0), cond)  # neg == cond -> bit-exact cond


@pytest.mark.parametrize("w", [-0.1, math.nan, math.inf, "1", True])
def test_bad_weight(w):
    with pytest.raises(ValueError, match="w must be"):
        check_weight(w)


def test_registry_and_unknown_negative():
    assert set(NEGATIVES) >= {"past", "noised", "timestep", "weak"}
    assert resolve_negative("past", delta_t=2).delta_t == 2
    with pytest.raises(ValueError, match=r"registered: \['noised', 'past', 'timestep', 'weak'\]"):
        resolve_negative("future")
    with pytest.raises(ValueError, match="weak model"):
        resolve_negative("weak")


def test_noised_leaves_global_rng_alone():
    torch.manual_seed(0)
    a = torch.randn(3)
    torch.manual_seed(0)
    noised = NoisedObservation(scale=0.1, seed=3)
    out = noised.perturb({"observation.state": torch.zeros(2, 5), "observation.images.top": torch.zeros(2, 3)})
    b = torch.randn(3)
    assert torch.equal(a, b)
    assert out["observation.state"].abs().max() > 0
    assert torch.equal(out["observation.images.top"], torch.zeros(2, 3))
    assert 0.02 < out["observation.state"].std().item() < 0.3


def test_timestep_shift():
    ts = TimestepShift(scale=2.0, alpha=1.0)
    torch.testing.assert_close(ts.shift(torch.tensor([0.1, 0.5]), 1.0), torch.tensor([0.3, 1.0]))
    assert ts.shift(torch.tensor([10, 400]), 999).tolist() == [30, 999]


def test_unsupported_model_type_error_and_bad_w():
    with pytest.raises(TypeError, match="supported kinds"):
        apply_self_guidance(object(), w=1.0)
    with pytest.raises(ValueError, match="w must be"):
        apply_self_guidance(nn.Linear(2, 2), w=-1.0)
    with pytest.raises(ValueError, match="unknown guidance method"):
        apply_self_guidance(nn.Linear(2, 2), w=1.0, method="magic")


def test_patchset_restores_in_reverse_and_on_error():
    class Obj:
        x = 1

    o = Obj()
    p = PatchSet("t")
    with pytest.raises(RuntimeError), p.installing():
        p.setattr(o, "x", 2)
        p.setattr(o, "y", 3)
        raise RuntimeError("boom")
    assert o.x == 1 and not hasattr(o, "y") and "x" not in o.__dict__
    p.setattr(o, "x", 5)
    p.restore()
    p.restore()
    assert o.x == 1


def test_import_without_lerobot_transformers():
    code = (
        "import sys; sys.modules['lerobot'] = None; sys.modules['transformers'] = None; "
        "sys.modules['libero'] = None; import sgac_vla, sgac_vla.executors; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.strip() == "ok"
