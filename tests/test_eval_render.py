"""Camera render settings (``env.render``): applied after every reset, recorded in the run setup only when they
differ from LIBERO's scene, and checked in the config before any episode runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from eval_libero.config import load_config, render_settings
from eval_libero.run.planning import EnvSettings
from eval_libero.sim.env import LiberoSpatialEnv
from eval_libero.sim.render import FAST, LOWPOLY, PARITY, RenderSettings, simplify_faces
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


def _grid_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat (n+1)×(n+1) vertex grid of 2·n² triangles over the unit square."""
    xs, ys = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    vertices = np.stack([xs.ravel() / n, ys.ravel() / n, np.zeros(xs.size)], axis=1)
    index = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return vertices, faces


def test_vertex_clustering_keeps_the_original_vertices_drops_collapsed_triangles_and_is_deterministic() -> None:
    vertices, faces = _grid_mesh(40)
    new, keep = simplify_faces(vertices, faces, cells=8)
    assert 0 < len(new) < len(faces) // 10, "a 40-cell grid on an 8-cell clustering loses most triangles"
    assert new.shape == (len(keep), 3) and np.all(np.diff(keep) > 0), "kept triangles stay in their order"
    assert (new[:, 0] != new[:, 1]).all() and (new[:, 1] != new[:, 2]).all() and (new[:, 0] != new[:, 2]).all()
    assert len(np.unique(np.sort(new, axis=1), axis=0)) == len(new), "no triangle twice"
    assert set(np.unique(new)) <= set(range(len(vertices))), "corners are original vertices"
    again, keep_again = simplify_faces(vertices, faces, cells=8)
    assert np.array_equal(again, new) and np.array_equal(keep_again, keep)
    coarse_v, coarse_f = _grid_mesh(3)
    same, kept = simplify_faces(coarse_v, coarse_f, cells=64)
    assert np.array_equal(same, coarse_f) and np.array_equal(kept, np.arange(len(coarse_f))), (
        "a mesh coarser than the grid is kept whole")
    with pytest.raises(ValueError, match="env.render.mesh_cells must be null or an int >= 4"):
        RenderSettings(mesh_cells=2)


def test_lowpoly_simplifies_only_the_renderer_so_physics_and_low_dim_observations_are_bit_identical() -> None:
    runs = {}
    for name, settings in (("parity", PARITY), ("lowpoly", LOWPOLY)):
        with LiberoSpatialEnv(0, "camera", 32, max_steps=4, render=settings) as env:
            env.reset(0, seed=0)
            model = env.sim.model._model
            faces, count = model.mesh_face.copy(), model.mesh_facenum.copy()
            if name == "lowpoly":
                drawn = settings.apply_to_renderer(model, env.sim._render_context_offscreen.con)
                assert 0 < drawn < int(count.sum()) // 3, "at 32 cells the meshes keep well under a third"
                assert np.array_equal(model.mesh_face, faces) and np.array_equal(model.mesh_facenum, count), (
                    "the model is restored after the upload")
            obs = [env.step(np.array([0.3, -0.2, 0.1, 0, 0, 0, -1.0])).obs for _ in range(3)]
            runs[name] = obs
    for a, b in zip(runs["parity"], runs["lowpoly"], strict=True):
        for key in ("observation.state", "observation.environment_state"):
            assert np.array_equal(a[key], b[key]), key
    image = runs["lowpoly"][-1]["observation.images.agentview"]
    assert float(np.asarray(image).std()) > 5, "the simplified scene is still drawn"
    assert EnvSettings(render=LOWPOLY).outcome_fields()["render"]["mesh_cells"] == 32
    assert "mesh_cells" not in FAST.to_dict(), "setups recorded before mesh_cells keep their ids"
    assert render_settings("lowpoly") is LOWPOLY
    assert render_settings({"mesh_cells": 16}) == RenderSettings(mesh_cells=16)
