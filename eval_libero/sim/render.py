"""Render settings of the offscreen cameras: what the MuJoCo scene draws, and what it costs on this CPU.

MuJoCo renders LIBERO's cameras through OpenGL; on a machine without a GPU that is Mesa's llvmpipe (software
rasterisation), where a control step with both 128 px cameras costs ~0.37 s against ~0.03 s without cameras
(``benchmarks/bench_camera_render.py``). The cost is per triangle, not per pixel, so the resolution hardly matters;
the reflection pass draws the scene a second time, and the visual meshes hold ~293 000 triangles (the two bowls
43 000 each, the robot's links 12 000–21 000 each, the pedestal 33 000).

=================  ======================  ==========================================================  ===========
setting            MuJoCo                  effect                                                      measured
=================  ======================  ==========================================================  ===========
``reflections``    ``mat_reflectance``     the floor and table mirror the scene (a second pass)         1.65× off
``shadows``        ``vis.quality.shadowsize``  shadow maps of the lights                                    ~1.0× off
``msaa``           ``vis.quality.offsamples``  multisample anti-aliasing of the offscreen buffer            ~1.0× off
``mesh_cells``     the renderer's meshes   visual meshes simplified by vertex clustering (below)        ~2.7× at 32
=================  ======================  ==========================================================  ===========

Mesh simplification (``mesh_cells = n``) changes only what the GPU (here llvmpipe) was given: every visual mesh
(geom group 1) with at least :data:`MIN_FACES` triangles is re-uploaded to the render context with its vertices
snapped to a grid of ``n`` cells along the mesh's bounding-box diagonal — each cell's first vertex stands for the
cell, triangles that collapse are dropped, duplicates kept once, and each kept triangle keeps its own normals and
texture coordinates. The MuJoCo model is restored right after the upload, so physics, contacts and every low-dim
observation are bit-identical to LIBERO's; at n = 32 the scene keeps ~17 % of the triangles (293 104 → ~49 000)
and the objects keep their silhouettes at 128 px.

:data:`PARITY` (all on) is LIBERO's scene exactly, what LeRobot's and OFT's checkpoints were trained on (their
convention's default); :data:`FAST` (all off) is the cheapest scene in which the task stays visible (same objects,
same lights, flat shading of reflections), for policies trained on it. Settings are applied after every reset
(a hard reset rebuilds the MuJoCo model and its render context), before the first observation is rendered.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["FAST", "LOWPOLY", "MIN_FACES", "PARITY", "RENDER_PRESETS", "RenderSettings", "simplify_faces"]

MIN_FACES = 500
"""Visual meshes with fewer triangles than this are uploaded as they are (cabinet boards, buttons, fingers)."""

VISUAL_GROUP = 1
"""robosuite's geom group of visual-only geoms (``contype = conaffinity = 0``; collision geoms are group 0)."""


@dataclass(frozen=True)
class RenderSettings:
    """Which optional render passes the offscreen cameras draw (all on: LIBERO's own scene).

    Attributes:
        reflections: keep the materials' reflectance (``False``: every ``mat_reflectance`` set to 0).
        shadows: keep the lights' shadow maps (``False``: ``vis.quality.shadowsize = 0``).
        msaa: keep multisample anti-aliasing (``False``: ``vis.quality.offsamples = 0``).
        mesh_cells: ``None`` draws the visual meshes whole; an int n ≥ 4 draws them simplified on a grid of n cells
            along each mesh's bounding-box diagonal (:func:`simplify_faces`; only the renderer's copy changes).
    """

    reflections: bool = True
    shadows: bool = True
    msaa: bool = True
    mesh_cells: int | None = None

    def __post_init__(self) -> None:
        for name in ("reflections", "shadows", "msaa"):
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise ValueError(f"env.render.{name} must be true or false, got {value!r}")
        cells = self.mesh_cells
        if cells is not None and (isinstance(cells, bool) or not isinstance(cells, int) or cells < 4):
            raise ValueError(f"env.render.mesh_cells must be null or an int >= 4 (grid cells), got {cells!r}")

    @property
    def is_parity(self) -> bool:
        """All passes on: LIBERO's scene as its checkpoints saw it."""
        return self == PARITY

    def apply(self, model: Any) -> None:
        """Switch the passes off on a MuJoCo model (``sim.model``) where this says so; on is left as loaded."""
        if not self.reflections:
            model.mat_reflectance[:] = 0.0
        if not self.shadows:
            model.vis.quality.shadowsize = 0
        if not self.msaa:
            model.vis.quality.offsamples = 0

    def apply_to_renderer(self, model: Any, context: Any) -> int:
        """Upload simplified visual meshes to an offscreen render ``context`` (``mujoco.MjrContext``) of the raw
        ``mujoco.MjModel`` ``model``; returns the triangles now drawn for the meshes it touched (0 when
        ``mesh_cells`` is ``None``). The model's arrays are restored before this returns."""
        if self.mesh_cells is None:
            return 0
        import mujoco

        drawn = 0
        mesh_geoms = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
        for mesh in range(model.nmesh):
            users = np.flatnonzero(mesh_geoms & (model.geom_dataid == mesh))
            count = int(model.mesh_facenum[mesh])
            if len(users) == 0 or count < MIN_FACES or (model.geom_group[users] != VISUAL_GROUP).any():
                continue
            first, nvert = int(model.mesh_faceadr[mesh]), int(model.mesh_vertnum[mesh])
            vadr = int(model.mesh_vertadr[mesh])
            rows = slice(first, first + count)
            saved = (model.mesh_face[rows].copy(), model.mesh_facenormal[rows].copy(),
                     model.mesh_facetexcoord[rows].copy())
            faces, keep = _simplified(model.mesh_vert[vadr:vadr + nvert], saved[0], self.mesh_cells)
            kept = slice(first, first + len(keep))
            try:
                model.mesh_face[kept] = faces
                model.mesh_facenormal[kept] = saved[1][keep]
                model.mesh_facetexcoord[kept] = saved[2][keep]
                model.mesh_facenum[mesh] = len(keep)
                mujoco.mjr_uploadMesh(model, context, mesh)
            finally:
                model.mesh_facenum[mesh] = count
                model.mesh_face[rows], model.mesh_facenormal[rows], model.mesh_facetexcoord[rows] = saved
            drawn += len(keep)
        return drawn

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for the run setup; ``mesh_cells`` only when set, so older setups keep their ids)."""
        data: dict[str, Any] = asdict(self)
        if self.mesh_cells is None:
            del data["mesh_cells"]
        return data


_CACHE: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = {}
_CACHE_SIZE = 256


def _simplified(vertices: np.ndarray, faces: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`simplify_faces`, memoised by the mesh's bytes (every reset rebuilds the same meshes)."""
    import hashlib

    digest = hashlib.blake2b(np.ascontiguousarray(vertices).tobytes(), digest_size=16)
    digest.update(np.ascontiguousarray(faces).tobytes())
    key = (cells, digest.hexdigest())
    if key not in _CACHE:
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.clear()
        _CACHE[key] = simplify_faces(vertices, faces, cells)
    return _CACHE[key]


def simplify_faces(vertices: np.ndarray, faces: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering of one triangle mesh on a grid of ``cells`` cells along its bounding-box diagonal.

    Args:
        vertices: (V, 3) vertex positions (any unit).
        faces: (F, 3) vertex indices of the triangles.
        cells: grid cells along the diagonal (≥ 1); the cell edge is diagonal / cells.

    Returns:
        ``(new_faces, keep)``: (K, 3) triangles over the same vertex indices, each corner replaced by the first
        vertex (lowest index) of its cell, and (K,) the indices of the original triangles they come from, in their
        original order. Triangles whose corners share a cell are dropped, and of triangles with the same three
        representatives only the first is kept. Deterministic; a mesh already coarser than the grid keeps all.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    low = vertices.min(axis=0)
    edge = float(np.linalg.norm(vertices.max(axis=0) - low)) / cells
    if edge <= 0.0:
        return faces[:0], np.zeros(0, dtype=np.int64)
    grid = np.floor((vertices - low) / edge).astype(np.int64)
    _, first, inverse = np.unique(grid, axis=0, return_index=True, return_inverse=True)
    mapped = first[inverse.reshape(-1)][faces]
    alive = np.flatnonzero(
        (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    )
    _, unique = np.unique(np.sort(mapped[alive], axis=1), axis=0, return_index=True)
    keep = alive[np.sort(unique)]
    return mapped[keep], keep


PARITY = RenderSettings()
FAST = RenderSettings(reflections=False, shadows=False, msaa=False)
LOWPOLY = RenderSettings(reflections=False, shadows=False, msaa=False, mesh_cells=32)
RENDER_PRESETS: dict[str, RenderSettings] = {"parity": PARITY, "fast": FAST, "lowpoly": LOWPOLY}
"""Named settings (``env.render: lowpoly``)."""
