"""Stage ``tag``: voxel-element tagging of the reference image slices (thesis 4.4, Alg. 4.1).

For every ``tag.stride``-th pixel (in both directions) of every acquired slice,
the containing tetrahedron (-1 outside the mesh) and its barycentric
coordinates in that right-handed element, so the runtime can move voxels with
the mesh (x* = x + sum_i N_i u_i) and start point location from a good guess.
Point location uses VTK's static cell locator (through pyvista), not a loop
over elements; a pixel on a face shared by two tets gets the one the locator
returns, and its weights are recomputed exactly in that tet.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.contours import ContourSet
from brachyprep.pipeline.dag import register_stage
from brachyprep.pipeline.fem import shape_gradients
from brachyprep.pipeline.renumber import TetMesh
from brachyprep.pipeline.scene import Scene
from brachyprep.runtime.tolerances import tol

__all__ = ["TagConfig", "VoxelTags", "tag", "configure", "pixel_positions", "barycentric", "locate"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TagConfig:
    stride: int = 1


def configure(scene: Scene) -> TagConfig:
    return TagConfig(stride=int(scene.get("tag.stride")))


@dataclass(frozen=True)
class VoxelTags:
    """element : (k, r, c) int32, tet index or -1; weights : (k, r, c, 4) float64 barycentric coordinates.

    Pixel (row i, column j) of slice s is at scene (offset_x + j*stride*dc, offset_y + i*stride*dr, z_s).
    """

    element: np.ndarray
    weights: np.ndarray
    stride: int
    seconds: float
    checks: dict
    warnings: tuple[str, ...] = ()

    def summary(self) -> dict:
        inside = int(np.sum(self.element >= 0))
        return {"voxels": int(self.element.size), "inside": inside, "outside": int(self.element.size - inside),
                "stride": self.stride, "seconds": self.seconds, **self.checks}


def pixel_positions(contours: ContourSet, stride: int) -> np.ndarray:
    """(k, r, c, 3) scene positions (mm) of the tagged pixels of every slice."""
    g = contours.images.geometry
    rows = np.arange(0, g.rows, stride) * g.pixel_spacing[0]
    cols = np.arange(0, g.columns, stride) * g.pixel_spacing[1]
    Y, X = np.meshgrid(rows, cols, indexing="ij")
    out = np.empty((len(g.slice_z), len(rows), len(cols), 3))
    for s, z in enumerate(g.slice_z):
        out[s, ..., 0] = X + g.slice_offset[s, 0]
        out[s, ..., 1] = Y + g.slice_offset[s, 1]
        out[s, ..., 2] = z
    return out


def barycentric(points: np.ndarray, tets: np.ndarray, elem: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(m, 4) barycentric coordinates of x (m, 3) in tets[elem] (m,)."""
    grads, _ = shape_gradients(points, tets[elem])
    p0 = points[tets[elem, 0]]
    w = np.empty((len(x), 4))
    w[:, 1:] = np.einsum("mij,mj->mi", grads[:, 1:], x - p0)
    w[:, 0] = 1.0 - w[:, 1:].sum(axis=1)
    return w


def locate(points: np.ndarray, tets: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(m,) index of the tet containing each point of x (m, 3), -1 outside (VTK static cell locator)."""
    import pyvista as pv

    grid = pv.UnstructuredGrid({pv.CellType.TETRA: np.asarray(tets)}, np.asarray(points, float))
    return np.asarray(grid.find_containing_cell(np.asarray(x, float)), dtype=np.int64)


@register_stage("tag", inputs=("renumber", "extract"), configure=configure, version="1")
def tag(m: TetMesh, contours: ContourSet, cfg: TagConfig) -> VoxelTags:
    """Containing element and barycentric weights of every tagged pixel of the reference slices."""
    t0 = time.perf_counter()
    if contours.images is None:
        return VoxelTags(element=np.zeros((0, 0, 0), np.int32), weights=np.zeros((0, 0, 0, 4)), stride=cfg.stride,
                         seconds=0.0, checks={}, warnings=("no image series: there are no voxels to tag",))
    pos = pixel_positions(contours, cfg.stride)
    flat = pos.reshape(-1, 3)
    elem = locate(m.points, m.tets, flat)
    inside = elem >= 0
    w = np.zeros((len(flat), 4))
    w[inside] = barycentric(m.points, m.tets, elem[inside], flat[inside])
    # VTK's locator has a tolerance: a point just across a face may come back in the neighbour.
    # Re-home those few to a tet around the same nodes in which all weights are >= -tol.
    indptr, around = m.node_elements
    for i in np.nonzero(inside & (w.min(axis=1) < -tol.tag_weight))[0]:
        cand = np.unique(np.concatenate([around[indptr[v]:indptr[v + 1]] for v in m.tets[elem[i]]]))
        wc = barycentric(m.points, m.tets, cand, np.repeat(flat[i][None], len(cand), axis=0))
        best = int(np.argmax(wc.min(axis=1)))
        if wc[best].min() >= -tol.tag_weight:
            elem[i], w[i] = cand[best], wc[best]
    # Reconstruct the positions from the element's nodes and weights (the runtime relies on it).
    recon = np.einsum("mi,mij->mj", w[inside], m.points[m.tets[elem[inside]]])
    err = float(np.abs(recon - flat[inside]).max()) if inside.any() else 0.0
    wmin = float(w[inside].min()) if inside.any() else 0.0
    wmax = float(w[inside].max()) if inside.any() else 1.0
    warnings = []
    if err > tol.tag_reconstruction or wmin < -tol.tag_weight or wmax > 1 + tol.tag_weight:
        warnings.append(f"voxel tags: reconstruction error {err:.2e} mm, weights in [{wmin:.2e}, {wmax:.6f}]")
    seconds = time.perf_counter() - t0
    log.info("tag: %d of %d voxels inside the mesh, %.2f s", int(inside.sum()), len(flat), seconds)
    shape = pos.shape[:3]
    return VoxelTags(element=elem.reshape(shape).astype(np.int32), weights=w.reshape(*shape, 4), stride=cfg.stride,
                     seconds=seconds, checks={"reconstruction_error_mm": err, "weight_min": wmin, "weight_max": wmax},
                     warnings=tuple(warnings))
