"""Stage ``tag``: voxel-element tagging of the reference image slices (thesis 4.4, Alg. 4.1).

For every ``tag.stride``-th pixel (in both directions) of every acquired slice
the mesh box covers (``tag.crop``), the containing tetrahedron (-1 outside the
mesh), so the runtime can move voxels with the mesh (x* = x + sum_i N_i u_i) and
start point location from a good guess.  The pixel's barycentric coordinates in
that right-handed element are affine per tet and slice: the runtime derives them
(``Bundle.tag_weights``) with the function the rasteriser compares them with
(:func:`~brachyprep.runtime.geometry.slice_weights`), so they are not stored.

Two point locators, both vectorised (no Python loop over elements or pixels):

* ``method = "raster"`` (default): the pixels are on planes, so each tet that
  crosses a slice plane is rasterised over its pixel bounding box and every
  candidate pixel's barycentric weights are evaluated in one numpy expression;
  a pixel takes the tet in which its smallest weight is largest.  That makes
  ownership on shared faces exact and deterministic (the larger min-weight
  wins, ties go to the lower tet index) and needs no locator tolerance.  It is
  written by hand because VTK's locator answers arbitrary 3D points one at a
  time (~2.3 us per point here) while this exploits the planar grid.
* ``method = "vtk"``: VTK's static cell locator through pyvista, then weights
  recomputed in the returned tet, and locator-tolerance misses (a point just
  across a face, weights < -tol) re-homed among the tets around the same nodes.
  Kept as the independent cross-check (tests and ``benchmarks/bench_tag.py``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry.contours import ContourSet, ImageWindow, ReferenceImages
from brachyprep.pipeline.stages.renumber import TetMesh
from brachyprep.runtime.fem import shape_gradients
from brachyprep.runtime.geometry import barycentric, plane_affine, slice_weights, smallest_int_type
from brachyprep.runtime.tolerances import tol

__all__ = [
    "TagConfig",
    "VoxelTags",
    "tag",
    "tag_weights",
    "tagged_images",
    "image_window",
    "configure",
    "pixel_positions",
    "barycentric",
    "locate",
    "locate_planes",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TagConfig:
    stride: int = 1
    method: str = "raster"
    crop: str = "box"


def configure(scene: Scene) -> TagConfig:
    return TagConfig(
        stride=int(scene.get("tag.stride")), method=str(scene.get("tag.method")), crop=str(scene.get("tag.crop"))
    )


def image_window(points: np.ndarray, images: ReferenceImages, margin: int = tol.crop_margin) -> ImageWindow:
    """The slices, rows and columns of ``images`` that the mesh's bounding box covers, plus ``margin``
    of each beyond it (interpolation at the box's faces reads them).  points : (n, 3) mm, scene frame.
    A series the box misses altogether is kept whole (there is nothing to crop it to)."""
    g = images.geometry
    shape = (len(g.slice_z), g.rows, g.columns)
    lo, hi = points.min(axis=0), points.max(axis=0)
    z = np.asarray(g.slice_z, float)
    hit = np.flatnonzero((z >= lo[2]) & (z <= hi[2]))
    if len(hit) == 0:
        return ImageWindow((0, shape[0]), (0, shape[1]), (0, shape[2]), shape)
    s0, s1 = max(0, int(hit[0]) - margin), min(shape[0], int(hit[-1]) + 1 + margin)
    off = np.asarray(g.slice_offset[s0:s1], float)
    dr, dc = g.pixel_spacing

    def span(a: int, step: float, n: int) -> tuple[int, int]:
        first = int(np.floor(((lo[a] - off[:, a]) / step).min())) - margin
        last = int(np.ceil(((hi[a] - off[:, a]) / step).max())) + margin
        return max(0, first), max(max(0, first), min(n, last + 1))

    return ImageWindow((s0, s1), span(1, dr, g.rows), span(0, dc, g.columns), shape)


def tagged_images(contours: ContourSet, tags: VoxelTags) -> ReferenceImages:
    """The images the tags cover (the series cropped to the tags' window): what the bundle stores."""
    assert contours.images is not None
    return contours.images if tags.window is None else contours.images.cropped(tags.window)


@dataclass(frozen=True)
class VoxelTags:
    """element : (k, r, c) tet index or -1 outside, in the smallest signed integer type that holds the tet
    count (int16 for up to 32,767 tets); the barycentric weights are not kept: they are affine per tet and
    slice, and :func:`tag_weights` (the runtime: ``Bundle.tag_weights``) derives them bit for bit.

    Pixel (row i, column j) of slice s is at scene (offset_x + j*stride*dc, offset_y + i*stride*dr, z_s).
    """

    element: np.ndarray
    stride: int
    seconds: float
    checks: dict
    warnings: tuple[str, ...] = ()
    window: ImageWindow | None = None  # the part of the series tagged (and stored); None: all of it

    def summary(self) -> dict:
        inside = int(np.sum(self.element >= 0))
        win = {}
        if self.window is not None:
            win = {"window_start": list(self.window.start), "series_shape": list(self.window.source_shape)}
        return {
            **win,
            "voxels": int(self.element.size),
            "inside": inside,
            "outside": int(self.element.size - inside),
            "stride": self.stride,
            "dtype": str(self.element.dtype),
            "seconds": self.seconds,
            **self.checks,
        }


def _tag_step(images: ReferenceImages, stride: int) -> tuple[float, float]:
    g = images.geometry
    return (g.pixel_spacing[0] * stride, g.pixel_spacing[1] * stride)


def tag_weights(m: TetMesh, contours: ContourSet, tags: VoxelTags, slices=None) -> np.ndarray:
    """(s, r, c, 4) float64 barycentric weights of the tagged pixels in their tets (0 outside), for the
    slices ``slices`` (default all): what the tag stage measured them with, bit for bit."""
    images = tagged_images(contours, tags)
    g = images.geometry
    grads, _ = shape_gradients(m.points, m.tets)
    idx = range(len(g.slice_z)) if slices is None else slices
    step = _tag_step(images, tags.stride)
    return np.stack(
        [slice_weights(m.points, m.tets, grads, tags.element[s], g.slice_z[s], g.slice_offset[s], step) for s in idx]
    )


def pixel_positions(contours: ContourSet, stride: int, slices=None) -> np.ndarray:
    """(k, r, c, 3) scene positions (mm) of the tagged pixels of every slice (or of ``slices``)."""
    g = contours.images.geometry
    rows = np.arange(0, g.rows, stride) * g.pixel_spacing[0]
    cols = np.arange(0, g.columns, stride) * g.pixel_spacing[1]
    Y, X = np.meshgrid(rows, cols, indexing="ij")
    idx = list(range(len(g.slice_z)) if slices is None else slices)
    out = np.empty((len(idx), len(rows), len(cols), 3))
    for k, s in enumerate(idx):
        out[k, ..., 0] = X + g.slice_offset[s, 0]
        out[k, ..., 1] = Y + g.slice_offset[s, 1]
        out[k, ..., 2] = g.slice_z[s]
    return out


def locate_planes(
    points: np.ndarray,
    tets: np.ndarray,
    z: np.ndarray,
    origin: np.ndarray,
    spacing: tuple[float, float],
    shape: tuple[int, int],
    chunk: int = tol.tag_chunk,
    grads: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Containing tet and weights of every pixel of planar grids, by rasterising the tets per plane.

    points : (n, 3) float64, mm, scene frame; tets : (k, 4) right-handed.
    z : (s,) plane heights, mm; origin : (s, 2) scene x-y of pixel (0, 0), mm;
    spacing : (row step dy, column step dx), mm; shape : (rows, columns).
    grads : the tets' shape-function gradients if the caller has them (one call per slice need not
    recompute them).
    Returns element (s, rows, columns) int64 (-1 outside) and weights (s, rows, columns, 4).
    """
    if grads is None:
        grads, _ = shape_gradients(points, tets)
    p = points[tets]
    zlo, zhi = p[:, :, 2].min(axis=1), p[:, :, 2].max(axis=1)
    edges = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    dy, dx = spacing
    R, C = shape
    elem = np.full((len(z), R * C), -1, dtype=np.int64)
    best = np.full((len(z), R * C), -np.inf)
    w = np.zeros((len(z), R * C, 4))
    for s, zs in enumerate(z):
        ox, oy = origin[s]
        cross = np.nonzero((zlo <= zs) & (zhi >= zs))[0]
        # x-y bounding box of each tet's cross-section with the plane (edge intersections)
        pa, pb = p[cross][:, edges[:, 0]], p[cross][:, edges[:, 1]]
        dz = pb[..., 2] - pa[..., 2]
        f = np.where(dz != 0, (zs - pa[..., 2]) / np.where(dz != 0, dz, 1.0), 0.0)
        hit = (f >= 0) & (f <= 1) & ((dz != 0) | (pa[..., 2] == zs))
        q = pa[..., :2] + f[..., None] * (pb[..., :2] - pa[..., :2])
        lo = np.where(hit[..., None], q, np.inf).min(axis=1)
        hi = np.where(hit[..., None], q, -np.inf).max(axis=1)
        j0 = np.clip(np.ceil((lo[:, 0] - ox) / dx - tol.tag_bbox_pad), 0, C).astype(np.int64)
        j1 = np.clip(np.floor((hi[:, 0] - ox) / dx + tol.tag_bbox_pad), -1, C - 1).astype(np.int64)
        i0 = np.clip(np.ceil((lo[:, 1] - oy) / dy - tol.tag_bbox_pad), 0, R).astype(np.int64)
        i1 = np.clip(np.floor((hi[:, 1] - oy) / dy + tol.tag_bbox_pad), -1, R - 1).astype(np.int64)
        nc, nr = np.maximum(j1 - j0 + 1, 0), np.maximum(i1 - i0 + 1, 0)
        count = nc * nr
        keep = count > 0
        cross, j0, i0, nc, count = cross[keep], j0[keep], i0[keep], nc[keep], count[keep]
        # On this plane each tet's weights are affine in the pixel indices: w = a + b i + c j.
        a, bi, cj = plane_affine(grads[cross], p[cross, 0], ox, oy, zs, dy, dx)
        cum = np.cumsum(count)
        start = 0
        while start < len(cross):  # chunks of tets with about `chunk` candidate pixels together
            stop = max(start + 1, int(np.searchsorted(cum, cum[start] - count[start] + chunk, side="right")))
            sl = slice(start, stop)
            start = stop
            cnt = count[sl]
            t = np.repeat(np.arange(sl.start, sl.stop), cnt)  # index into `cross`
            local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            ncr = nc[t]
            ii = i0[t] + local // ncr
            jj = j0[t] + local % ncr
            W = a[t] + bi[t] * ii[:, None] + cj[t] * jj[:, None]
            wmin = W.min(axis=1)
            ok = np.nonzero(wmin >= -tol.tag_weight)[0]
            pix, wmin = ii[ok] * C + jj[ok], wmin[ok]
            # per pixel the largest min-weight; equal keys keep tet order (stable sort): lowest tet wins
            order = np.argsort(pix + (0.5 - wmin), kind="stable")
            pix, wmin, ok = pix[order], wmin[order], ok[order]
            first = np.ones(len(pix), bool)
            first[1:] = pix[1:] != pix[:-1]
            pix, wmin, ok = pix[first], wmin[first], ok[first]
            tt = cross[t[ok]]
            better = (wmin > best[s, pix]) | ((wmin == best[s, pix]) & (tt < elem[s, pix]))
            pix = pix[better]
            best[s, pix] = wmin[better]
            elem[s, pix] = tt[better]
            w[s, pix] = W[ok[better]]
    return elem.reshape(len(z), R, C), w.reshape(len(z), R, C, 4)


def locate(points: np.ndarray, tets: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(m,) index of the tet containing each point of x (m, 3), -1 outside (VTK static cell locator)."""
    import pyvista as pv

    grid = pv.UnstructuredGrid({pv.CellType.TETRA: np.asarray(tets)}, np.asarray(points, float))
    return np.asarray(grid.find_containing_cell(np.asarray(x, float)), dtype=np.int64)


def _locate_vtk(m: TetMesh, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """VTK locator, weights recomputed in the returned tet, tolerance misses re-homed (see module doc)."""
    elem = locate(m.points, m.tets, flat)
    inside = elem >= 0
    w = np.zeros((len(flat), 4))
    w[inside] = barycentric(m.points, m.tets, elem[inside], flat[inside])
    # VTK's locator has a tolerance: a point just across a face may come back in the neighbour.
    # Re-home those few to a tet around the same nodes in which all weights are >= -tol.
    indptr, around = m.node_elements
    for i in np.nonzero(inside & (w.min(axis=1) < -tol.tag_weight))[0]:
        cand = np.unique(np.concatenate([around[indptr[v] : indptr[v + 1]] for v in m.tets[elem[i]]]))
        wc = barycentric(m.points, m.tets, cand, np.repeat(flat[i][None], len(cand), axis=0))
        best = int(np.argmax(wc.min(axis=1)))
        if wc[best].min() >= -tol.tag_weight:
            elem[i], w[i] = cand[best], wc[best]
    return elem, w, inside


@register_stage("tag", inputs=("renumber", "extract"), configure=configure, version="4")
def tag(m: TetMesh, contours: ContourSet, cfg: TagConfig) -> VoxelTags:
    """Containing element of every tagged pixel of the reference slices; the weights are derived at load.

    Slice by slice: a slice's weights are checked, then dropped, so memory is one slice's, not the series'."""
    t0 = time.perf_counter()
    dtype = smallest_int_type(-1, len(m.tets) - 1)
    if contours.images is None:
        return VoxelTags(
            element=np.zeros((0, 0, 0), dtype),
            stride=cfg.stride,
            seconds=0.0,
            checks={},
            warnings=("no image series: there are no voxels to tag",),
        )
    window = image_window(m.points, contours.images) if cfg.crop == "box" else None
    if window is not None and not window.whole:
        contours = dataclasses.replace(contours, images=contours.images.cropped(window))
        log.info(
            "tag: the mesh box covers slices %d-%d, rows %d-%d, columns %d-%d of the %s series (tag.crop = 'box')",
            *(window.slices[0], window.slices[1] - 1, window.rows[0], window.rows[1] - 1),
            *(window.columns[0], window.columns[1] - 1, "x".join(map(str, window.source_shape))),
        )
    assert contours.images is not None
    g = contours.images.geometry
    step = _tag_step(contours.images, cfg.stride)
    shape = (len(range(0, g.rows, cfg.stride)), len(range(0, g.columns, cfg.stride)))
    element = np.full((len(g.slice_z),) + shape, -1, dtype)
    grads, _ = shape_gradients(m.points, m.tets)
    err, wmin, wmax = 0.0, np.inf, -np.inf
    for s, z in enumerate(np.asarray(g.slice_z, float)):
        origin = np.asarray(g.slice_offset[s], float)
        pos = pixel_positions(contours, cfg.stride, slices=[s])[0]
        if cfg.method == "raster":
            # its weights are the ones the runtime derives, bit for bit (tests/test_tag.py)
            el_w = locate_planes(m.points, m.tets, np.array([z]), origin[None], step, shape, grads=grads)
            el, w = el_w[0][0], el_w[1][0]
        else:
            el = _locate_vtk(m, pos.reshape(-1, 3))[0].reshape(shape)
            w = slice_weights(m.points, m.tets, grads, el, z, origin, step)  # the runtime's, for VTK's picks
        element[s] = el
        inside = el >= 0
        if not inside.any():
            continue
        # The weights the runtime will derive, and the positions they reconstruct from the tet's nodes.
        w, pos = w[inside], pos[inside]
        recon = np.einsum("mi,mij->mj", w, m.points[m.tets[el[inside]]])
        err = max(err, float(np.abs(recon - pos).max()))
        wmin, wmax = min(wmin, float(w.min())), max(wmax, float(w.max()))
    if not np.isfinite(wmin):
        wmin, wmax = 0.0, 1.0
    warnings = []
    if err > tol.tag_reconstruction or wmin < -tol.tag_weight or wmax > 1 + tol.tag_weight:
        warnings.append(f"voxel tags: reconstruction error {err:.2e} mm, weights in [{wmin:.2e}, {wmax:.6f}]")
    seconds = time.perf_counter() - t0
    n_in = int(np.count_nonzero(element >= 0))
    log.info("tag (%s): %d of %d voxels inside the mesh, %.2f s", cfg.method, n_in, element.size, seconds)
    return VoxelTags(
        element=element,
        stride=cfg.stride,
        seconds=seconds,
        checks={"method": cfg.method, "reconstruction_error_mm": err, "weight_min": wmin, "weight_max": wmax},
        warnings=tuple(warnings),
        window=window,
    )
