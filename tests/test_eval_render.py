"""Camera render settings (``env.render``): applied after every reset, recorded in the run setup only when they
differ from LIBERO's scene, and checked in the config before any episode runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from eval_libero.config import load_config, render_settings
from eval_libero.run.planning import EnvSettings
from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.render import FAST, PARITY, RenderSettings
from eval_libero.sim.tasks import NOOP_ACTION


def test_fast_rendering_switches_the_passes_off_after_every_reset_and_keeps_the_scene_visible() -> None:
    with LiberoSpatialEnv(0, "camera", 32, max_steps=3, render=FAST) as env:
        first = env.reset(0, seed=0)
        model = env.sim.model
        assert float(np.abs(model.mat_reflectance).max()) == 0.0
        assert model.vis.quality.shadowsize == 0 and model.vis.quality.offsamples == 0
        env.reset(1, seed=1)  # a hard reset rebuilds the model: the settings are applied again
        assert float(np.abs(env.sim.model.mat_reflectance).max()) == 0.0
        image = env.step(NOOP_ACTION).obs["observation.images.agentview"]
        assert image.shape == (32, 32, 3) and float(np.asarray(image).std()) > 5, "the scene is still drawn"
        assert first["observation.images.agentview"].shape == (32, 32, 3)
    with LiberoSpatialEnv(0, "camera", 32, max_steps=3) as env:
        env.reset(0, seed=0)
        assert float(np.abs(env.sim.model.mat_reflectance).max()) > 0.0, "parity keeps LIBERO's reflections"


def test_render_settings_enter_the_setup_only_when_they_differ_and_bad_values_are_refused(tmp_path: Path) -> None:
    assert "render" not in EnvSettings().outcome_fields(), "parity keeps the setups recorded before render existed"
    assert EnvSettings(render=FAST).outcome_fields()["render"] == {"reflections": False, "shadows": False,
                                                                   "msaa": False}
    assert render_settings("parity") is PARITY and render_settings({"reflections": False}) == RenderSettings(False)
    with pytest.raises(ValueError, match="env.render.shadows must be true or false"):
        RenderSettings(shadows="no")  # type: ignore[arg-type]
    bad = tmp_path / "bad.yaml"
    bad.write_text("env:\n  render: fastest\n")
    with pytest.raises(ValueError, match=r"bad\.yaml.*env\.render.*fastest"):
        load_config(bad)
    bad.write_text("env:\n  render: {reflection: false}\n")
    with pytest.raises(ValueError, match="env.render"):
        load_config(bad)
