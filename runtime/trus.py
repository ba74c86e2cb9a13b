"""TRUS synthesis of the deformed tissue (thesis 4.4-4.7).

The acquired transverse slices show the tissue at rest (the nominal mesh).  To show it deformed, each
pixel X* of the imaging plane (scene frame, z = the probe's stepper position) is mapped back to the
nominal position X whose material the deformation carried onto X* (Alg. 4.3, the *inverted*
approach of 4.5): find the deformed element containing X*, take its barycentric weights N_i and
X = sum N_i P_i (P_i the nominal corners; the same as X* - sum N_i u_i).  The intensity at X is then
interpolated from the acquired slices (nearest, linear or cubic), which are a regular grid.

Finding the deformed element uses the thesis's suggested accelerations, vectorised over all pixels:
the voxel tags give each pixel's nominal element, which is the right deformed element for almost
every pixel (the deformation is small next to the elements); the few that fall outside it walk
across the face of their most negative weight to the neighbour (element connectivity), a few steps.

The *direct* approach (4.4, :func:`direct_image`) moves every tagged voxel of the acquired slices
forward with the deformation and splats the ones landing near the plane; it is kept as the
comparison the thesis made (speed and error, ``benchmarks/bench_trus.py``).

Needle overlay (4.7): where the needle crosses the plane a bright ellipse (the "bean") of the
shaft, its long axis perpendicular to the line from the probe axis, plus an optional comet tail
of fading stripes along that line, away from the probe.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Iterable
from typing import Any

import numpy as np
from scipy import ndimage

from brachyprep.runtime.bundle import Bundle
from brachyprep.runtime.errors import BundleFormatError, ConfigError
from brachyprep.runtime.fem import subdivide_tet10, tet10_shape
from brachyprep.runtime.geometry import face_neighbours, jacobians
from brachyprep.runtime.tolerances import tol

__all__ = ["TrusSynthesizer", "face_neighbours"]

log = logging.getLogger(__name__)

_ORDERS = {"nearest": 0, "linear": 1, "cubic": 3}
#: of a 10-node tet's 8 sub-tets (runtime.fem.subdivide_tet10), one of the inner four: a walk's start
_INNER_SUBTET = 4


def _subtet_inverses() -> np.ndarray:
    """(8, 4, 4): maps a point's barycentric weights in a 10-node tet to its weights in each sub-tet."""
    from brachyprep.runtime.fem import TET10_EDGES, subdivide_tet10

    node = np.zeros((10, 4))  # the 10 nodes' barycentric coordinates in the tet
    node[np.arange(4), np.arange(4)] = 1.0
    for j, (a, b) in enumerate(TET10_EDGES):
        node[4 + j, [a, b]] = 0.5
    sub = subdivide_tet10(np.arange(10)[None, :])
    return np.linalg.inv(np.transpose(node[sub], (0, 2, 1)))  # columns: the sub-tet's corners


_SUBTET_INV = _subtet_inverses()


class TrusSynthesizer:
    """B-mode images of the deformed tissue from a bundle's acquired slices and voxel tags.

    threads : image bands synthesised at once (default: the cores, at most ``tol.trus_threads``).

    The image grid is the acquired one: pixel (row i, column j) at scene (offset_x + j dc,
    offset_y + i dr) on the plane z (mm).
    """

    def __init__(self, bundle: Bundle, *, threads: int | None = None):
        if "/images/pixels" not in bundle or "/tags/element" not in bundle:
            raise BundleFormatError(
                f"{bundle.path}: the bundle has no image series or voxel tags",
                hint="build it from a patient directory with an image series (tag stage)",
            )
        self.bundle = bundle
        self.points = bundle.points
        self.tets = bundle.tets
        self._tets10 = bundle.tets10
        self._sub = 1  # sub-tets per mesh tet
        if self._tets10 is not None:
            # A 10-node model deforms its tets quadratically; pixels are mapped through the 8 linear
            # sub-tets of each (its 10 nodes' displacements interpolated linearly between them), so
            # every map stays affine per (sub-)element.  The error against the quadratic field is
            # measured by benchmarks/bench_trus.py.
            self.points = bundle.fe_points
            self.tets = subdivide_tet10(self._tets10)
            self._sub = 8
        self.volume = np.asarray(bundle.read("/images/pixels"))
        self.slice_z = np.asarray(bundle.read("/images/slice_z"), float)
        self.offset = np.asarray(bundle.read("/images/slice_offset"), float)
        self.spacing = np.asarray(bundle.read("/images/pixel_spacing"), float)  # (row, column) mm
        self.stride = int(bundle.attrs("/tags")["stride"])
        self.tag_element = bundle.dataset("/tags/element")  # read per slice on demand
        if "/tags/weights" in bundle:  # stored (format 1.x): read per slice; checked whole now, before any frame
            bundle.dataset("/tags/weights")
        ta = bundle.attrs("/template")
        self.probe_xy = np.asarray(ta["probe_xy"], float) if "probe_xy" in ta else None
        self.neighbours = face_neighbours(self.tets)
        self._vol_float: np.ndarray | None = None
        self._coeffs: np.ndarray | None = None
        self._tags: dict[Any, Any] = {}  # slice -> start elements; (kind, slice) -> derived tables
        s, R, C = self.volume.shape
        self.shape = (R, C)
        self._rows = np.arange(R, dtype=float)
        self._cols = np.arange(C, dtype=float)
        self.threads = max(1, int(threads if threads is not None else min(os.cpu_count() or 1, tol.trus_threads)))
        self._executor = None
        # Uniformly spaced slices with one origin: volume index coordinates are affine in the scene
        # coordinates, and the per-element tables can give them directly (no conversion per pixel).
        dz = np.diff(self.slice_z)
        self._grid: tuple[float, float, float, float, float, float] | None = None
        if (
            len(dz)
            and np.ptp(dz) <= tol.uniform_spacing * abs(dz.mean())
            and np.ptp(self.offset, axis=0).max() <= tol.pixel_spacing_match
        ):
            self._grid = (
                float(self.slice_z[0]),
                float(dz.mean()),
                float(self.offset[0, 0]),
                float(self.offset[0, 1]),
                float(self.spacing[0]),
                float(self.spacing[1]),
            )

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(self.threads, thread_name_prefix="trus")
        return self._executor

    def close(self) -> None:
        """Stop the worker threads (if any)."""
        if self._executor is not None:
            self._executor.shutdown()
            self._executor = None

    # ------------------------------------------------------------------ geometry
    def slice_index(self, z: float) -> int:
        """The acquired slice nearest to plane z (mm)."""
        return int(np.argmin(np.abs(self.slice_z - z)))

    def plane_behind(self, z: float) -> float:
        """The acquired slice plane at or behind z (towards the entry), e.g. the tip's: the needle crosses it."""
        behind = self.slice_z[self.slice_z <= z + tol.trus_inside]
        return float(behind.max() if len(behind) else self.slice_z.min())

    def pixel_xy(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, C) scene x and y (mm) of the pixels of slice s's grid."""
        x = self.offset[s, 0] + self._cols * self.spacing[1]
        y = self.offset[s, 1] + self._rows * self.spacing[0]
        return np.broadcast_to(x[None, :], self.shape), np.broadcast_to(y[:, None], self.shape)

    def warm(self, planes: Iterable[float] | None = None) -> float:
        """Make now what the first frame of each of these planes (mm; default every acquired plane) would
        make: each pixel's start element (the voxel tags, and with a 10-node model the sub-tet their
        weights name) and the elements the plane's tags start in.  On the sample that is ~0.3 s a plane,
        the difference between a first frame at a plane and a later one (~35 ms).  A loop that calls it
        for the planes it will visit (``brachyprep simulate``, ``brachyprep view``) does not stall at each
        new plane.  Returns the seconds it took."""
        t0 = time.perf_counter()
        zs = self.slice_z if planes is None else planes
        for s in sorted({self.slice_index(float(z)) for z in zs}):
            self._slice_elements(s)
        return time.perf_counter() - t0

    def _start_elements(self, s: int) -> np.ndarray:
        """(R, C) each pixel's nominal element on slice s (tags upsampled by the stride)."""
        if s not in self._tags:
            el = np.asarray(self.tag_element[s], np.int64)
            if self.stride > 1:
                el = np.repeat(np.repeat(el, self.stride, 0), self.stride, 1)[: self.shape[0], : self.shape[1]]
            if self._sub > 1:  # a 10-node model: start in the sub-tet holding the pixel, where the weights say
                el = np.where(el >= 0, self._sub * el + self._subtet_of(s)[0], -1)
            self._tags[s] = el
        return self._tags[s]

    def nominal_positions(
        self,
        z: float,
        displacements: np.ndarray | None,
        rows: slice = slice(None),
        *,
        stride: int = 1,
        dtype=np.float32,
    ) -> tuple[np.ndarray, dict]:
        """(r, C, 3) nominal positions X (mm) of the plane-z pixels (image rows ``rows``) under node
        displacements (n, 3) mm.

        stride : > 1 maps every stride-th pixel and interpolates bilinearly between (the speed option
            whose error ``benchmarks/bench_trus.py`` reports).
        dtype : float32 (the images' own) or float64 (the reference the float32 map is measured against).

        Also returns stats: pixels that walked from their tagged element, walk steps, pixels left
        outside the deformed mesh (they keep their own position).
        """
        return self._map_rows(self._tables(z, displacements, dtype=dtype), rows, stride)

    def _tables(
        self, z: float, displacements: np.ndarray | None, dtype=np.float32, nominal: np.ndarray | None = None
    ) -> dict:
        """Per element, the affine maps of the deformed tet restricted to plane z, in float32 about the
        image centre (pixel gathers are memory-bound; 1e-5 mm resolution):
        weights w = Tx x + Ty y + Tc and nominal X = Ax x + Ay y + Ac.  Element k (one past the last)
        is a virtual identity for pixels outside the mesh, so every pixel runs the same code.
        dtype float64 gives the reference map the benchmark measures the float32 one against."""
        s = self.slice_index(z)
        X, Y = self.pixel_xy(s)
        origin = np.array([X.mean(), Y.mean(), float(z)])
        tb: dict[str, Any] = {
            "s": s,
            "z": float(z),
            "origin": origin,
            "identity": displacements is None or not np.any(displacements),
        }
        if tb["identity"]:
            return tb
        k = len(self.tets)
        P = self.points if nominal is None else np.asarray(nominal, float)
        tb.update(
            k=k,
            P=P - origin,
            D=P + np.asarray(displacements, float) - origin,
            lock=threading.Lock(),
            have=np.zeros(k + 1, bool),
            Ax=np.zeros((k + 1, 3), dtype),
            Ay=np.zeros((k + 1, 3), dtype),
            Ac=np.zeros((k + 1, 3), dtype),
            Tx=np.zeros((k + 1, 4), dtype),
            Ty=np.zeros((k + 1, 4), dtype),
            Tc=np.zeros((k + 1, 4), dtype),
            bound=np.full(k + 1, -np.inf, np.float32),
        )
        tb["Ax"][k, 0] = tb["Ay"][k, 1] = 1.0
        tb["Ac"][k] = origin
        tb["Tc"][k, 0] = 1.0
        if self._grid is not None:  # I[q] = (kx, ky, kc): volume index q (slice, row, column) = kx x + ky y + kc
            tb["I"] = np.zeros((3, 3, k + 1), np.float32)
            self._index_rows(tb, np.array([k]))
        tb["have"][k] = True
        self._ensure(tb, self._slice_elements(s))
        return tb

    def _slice_elements(self, s: int) -> np.ndarray:
        """The elements the tags of slice s start pixels in (cached)."""
        key = ("elements", s)
        if key not in self._tags:
            el = np.unique(self._start_elements(s))
            el = el[el >= 0]
            if self._sub > 1:  # all sub-tets of the tagged tets
                el = ((el // self._sub)[:, None] * self._sub + np.arange(self._sub)).ravel()
            self._tags[key] = el
        return self._tags[key]

    def _ensure(self, tb: dict, elements: np.ndarray) -> None:
        """Fill the tables of these elements if not done yet this frame (only elements pixels visit are
        computed: a plane cuts a tenth of the mesh)."""
        need = elements[~tb["have"][elements]]
        if len(need) == 0:
            return
        with tb["lock"]:
            need = np.unique(need[~tb["have"][need]])
            if len(need) == 0:
                return
            t = self.tets[need]
            pd, pn = tb["D"][t], tb["P"][t]
            # A deformed tet squashed flat (or inverted through flat) holds no pixel: its Jacobian is singular
            # (np.linalg.inv raised LinAlgError on it).  It gets tables that place every pixel outside it, so
            # pixels walk on to a neighbour; the rest are inverted as usual.
            J = jacobians(pd)
            scale = np.einsum("kij,kij->k", J, J) ** 1.5  # ~ edge length^3
            flat = ~(np.abs(np.linalg.det(J)) > tol.trus_flat_volume * scale)
            if flat.any():
                J[flat] = np.eye(3)
                log.debug("TRUS: %d deformed tets are flat this frame; no pixel maps through them", int(flat.sum()))
            Jinv = np.linalg.inv(J)
            Jn = np.stack([pn[:, 1] - pn[:, 0], pn[:, 2] - pn[:, 0], pn[:, 3] - pn[:, 0]], axis=2)
            l = -np.einsum("kij,kj->ki", Jinv, pd[:, 0])
            A = np.einsum("kij,kjl->kil", Jn, Jinv[:, :, :2])
            tb["Ax"][need], tb["Ay"][need] = A[:, :, 0], A[:, :, 1]
            tb["Ac"][need] = pn[:, 0] + np.einsum("kij,kj->ki", Jn, l) + tb["origin"]
            Tx, Ty, Tc = np.empty((len(need), 4)), np.empty((len(need), 4)), np.empty((len(need), 4))
            Tx[:, 1:], Ty[:, 1:], Tc[:, 1:] = Jinv[:, :, 0], Jinv[:, :, 1], l
            Tx[:, 0], Ty[:, 0] = -Tx[:, 1:].sum(axis=1), -Ty[:, 1:].sum(axis=1)
            Tc[:, 0] = 1.0 - Tc[:, 1:].sum(axis=1)
            tb["Tx"][need], tb["Ty"][need], tb["Tc"][need] = Tx, Ty, Tc
            # How far the deformation moves any point's weights in its element: the weights' change is
            # affine, so its largest value over the tet is at a corner (the deformed weights of the nominal
            # corners minus the identity).  A pixel whose nominal weights all exceed it is surely inside.
            lam_c = np.einsum("kij,kaj->kai", Jinv, pn - pd[:, :1])
            wc = np.concatenate([1 - lam_c.sum(axis=2, keepdims=True), lam_c], axis=2) - np.eye(4)
            tb["bound"][need] = np.abs(wc).max(axis=(1, 2))
            if flat.any():
                Tx[flat], Ty[flat], Tc[flat] = 0.0, 0.0, np.array([-1.0, 1.0, 1.0, 0.0])  # weights < 0: outside
                tb["Tx"][need], tb["Ty"][need], tb["Tc"][need] = Tx, Ty, Tc
                tb["bound"][need[flat]] = np.inf  # never "surely inside"
            if "I" in tb:
                self._index_rows(tb, need)
            tb["have"][need] = True

    def _index_rows(self, tb: dict, els: np.ndarray) -> None:
        """Index-coordinate tables of these elements from their millimetre ones (only with a volume grid)."""
        assert self._grid is not None  # tb["I"] exists only when the slices form a grid
        z0, dz, ox, oy, dr, dc = self._grid
        for q, (m, off, h) in enumerate(((2, z0, dz), (1, oy, dr), (0, ox, dc))):
            tb["I"][q, 0, els] = tb["Ax"][els, m] / h
            tb["I"][q, 1, els] = tb["Ay"][els, m] / h
            tb["I"][q, 2, els] = (tb["Ac"][els, m] - off) / h

    def _map_rows(self, tb: dict, rows: slice, stride: int = 1) -> tuple[np.ndarray, dict]:
        """Nominal positions of the pixels of ``rows``.  With stride > 1 the map is computed on every
        stride-th pixel (and the band's last row and column) and interpolated bilinearly between:
        the map is affine inside each element (>= ~20 pixels across), so the error is confined to
        pixels next to element faces and is small (``benchmarks/bench_trus.py`` reports it)."""
        if stride > 1:
            return self._map_rows_strided(tb, rows, stride)
        # (Filling in between a coarser exact grid where the four neighbours share an element was tried:
        # on the slice planes, which pass through the contour nodes, half the pixels have neighbours in
        # different elements, and it was slower than mapping every pixel.)
        return self._map_pixels(tb, *self._band(tb, rows))

    def _band(self, tb: dict, rows, cols=slice(None)):
        """Pixel x, y, start elements and margins of a block of slice tb["s"]."""
        s = tb["s"]
        X, Y = self.pixel_xy(s)
        start = self._start_elements(s)
        margin = self._margins(s) if abs(tb["z"] - self.slice_z[s]) <= tol.trus_on_slice else None
        idx = (rows, cols) if isinstance(rows, slice) else np.ix_(rows, cols)
        return X[idx], Y[idx], start[idx], None if margin is None else margin[idx]

    @staticmethod
    def _interpolate(sub: np.ndarray, r: np.ndarray, c: np.ndarray, rs: np.ndarray, cs: np.ndarray):
        """Separable bilinear interpolation of a map given on the grid rs x cs onto r x c."""
        ci = np.minimum(np.searchsorted(cs, c, side="right") - 1, len(cs) - 2)
        ct = ((c - cs[ci]) / (cs[ci + 1] - cs[ci])).astype(np.float32)[None, :, None]
        tmp = sub[:, ci] * (1 - ct) + sub[:, ci + 1] * ct
        ri = np.minimum(np.searchsorted(rs, r, side="right") - 1, len(rs) - 2)
        rt = ((r - rs[ri]) / (rs[ri + 1] - rs[ri])).astype(np.float32)[:, None, None]
        return tmp[ri] * (1 - rt) + tmp[ri + 1] * rt

    def _map_rows_strided(self, tb: dict, rows: slice, m: int) -> tuple[np.ndarray, dict]:
        r = np.arange(self.shape[0])[rows]
        c = np.arange(self.shape[1])
        rs = np.unique(np.append(r[::m], r[-1]))
        cs = np.unique(np.append(c[::m], c[-1]))
        sub, stats = self._map_pixels(tb, *self._band(tb, rs, cs))
        out = self._interpolate(sub, r, c, rs, cs)
        stats["pixels_mapped"] = stats.pop("pixels")
        stats["pixels"] = out.shape[0] * out.shape[1]
        return out, stats

    def _subtet_of(self, s: int) -> tuple[np.ndarray, np.ndarray | None]:
        """10-node model: (R, C) which of its tagged tet's 8 sub-tets holds each pixel of slice s, and the
        pixel's smallest weight in it (from the tag weights, stride 1; else the inner sub-tet and None)."""
        key = ("subtet", s)
        if key not in self._tags:
            if self.stride != 1:
                self._tags[key] = (np.full(self.shape, _INNER_SUBTET), None)
            else:
                lam = self.bundle.tag_weights(s)
                mu = np.einsum("iab,rcb->rcia", _SUBTET_INV, lam)  # weights in each sub-tet
                low = mu.min(axis=-1)
                best = low.argmax(axis=-1)
                self._tags[key] = (best, np.take_along_axis(low, best[..., None], axis=-1)[..., 0].astype(np.float32))
        return self._tags[key]

    def _margins(self, s: int) -> np.ndarray | None:
        """(R, C) float32 smallest nominal weight of each pixel of slice s in its tagged element (or, in a
        10-node model, sub-tet) (cached; None unless the tags cover every pixel, stride 1)."""
        if self.stride != 1:
            return None
        if self._sub > 1:
            return self._subtet_of(s)[1]
        key = ("margin", s)
        if key not in self._tags:
            self._tags[key] = self.bundle.tag_weights(s).min(axis=-1).astype(np.float32)
        return self._tags[key]

    def _map_pixels(
        self,
        tb: dict,
        X: np.ndarray,
        Y: np.ndarray,
        start: np.ndarray,
        margin: np.ndarray | None = None,
        elements: bool = False,
    ):
        """Map pixels (any shape) directly: (nominal positions (..., 3), stats[, final elements (...)])."""
        shape = X.shape
        stats = {"pixels": X.size, "walked": 0, "walk_steps": 0, "outside": 0}
        if tb["identity"]:
            out = np.stack([X, Y, np.full(shape, tb["z"])], axis=-1).astype(np.float32)
            return (out, stats, np.full(shape, -1)) if elements else (out, stats)
        e, x, y = self._walk(tb, X, Y, start, margin, stats)
        out = tb["Ax"][e] * x[:, None]
        out += tb["Ay"][e] * y[:, None]
        out += tb["Ac"][e]
        if elements:
            return out.reshape(*shape, 3), stats, e.reshape(shape)
        return out.reshape(*shape, 3), stats

    def _walk(
        self, tb: dict, X: np.ndarray, Y: np.ndarray, start: np.ndarray, margin: np.ndarray | None, stats: dict
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each pixel's deformed element (flat; k = outside), and its x, y about the image centre."""
        k, Tx, Ty, Tc = tb["k"], tb["Tx"], tb["Ty"], tb["Tc"]
        origin = tb["origin"]
        e = np.array(start, np.int64).reshape(-1)
        e[e < 0] = k
        self._ensure(tb, e[~tb["have"][e]])
        x = (X.reshape(-1) - origin[0]).astype(tb["Tx"].dtype)
        y = (Y.reshape(-1) - origin[1]).astype(tb["Tx"].dtype)
        active: slice | np.ndarray = slice(None)
        if margin is not None:  # pixels deep inside their element need no test at all
            active = np.flatnonzero(~(margin.reshape(-1) > tb["bound"][e] - tol.trus_inside))
            stats["tested"] = int(len(active))
        bad = np.zeros(0, bool)
        for step in range(tol.trus_walk_steps + 1):
            ea = e[active]
            xa, ya = x[active, None], y[active, None]
            wa = Tx[ea] * xa
            wa += Ty[ea] * ya
            wa += Tc[ea]
            worst = wa.argmin(axis=1)
            bad = np.take_along_axis(wa, worst[:, None], axis=1)[:, 0] < -tol.trus_inside
            if not bad.any() or step == tol.trus_walk_steps:
                break
            nxt = self.neighbours[ea[bad], worst[bad]]
            stats["walk_steps"] += int(bad.sum())
            if step == 0:
                stats["walked"] = int(bad.sum())
            idx = np.flatnonzero(bad) if isinstance(active, slice) else active[bad]
            nxt[nxt < 0] = k  # walked out of the deformed mesh: the pixel keeps its own position
            self._ensure(tb, nxt)
            e[idx] = nxt
            active = idx[nxt < k]
        if bad.any():
            e[np.flatnonzero(bad) if isinstance(active, slice) else active[bad]] = k
        stats["outside"] = int(np.sum(e == k))
        return e, x, y

    def _sample_rows(self, tb: dict, rows: slice, order: str) -> np.ndarray | None:
        """Intensities of a band straight from the index tables (None where they do not apply)."""
        if tb["identity"] or "I" not in tb or order not in _ORDERS:
            return None
        X, Y, start, margin = self._band(tb, rows)
        stats: dict = {"walked": 0, "walk_steps": 0}
        e, x, y = self._walk(tb, X, Y, start, margin, stats)
        I = tb["I"]
        coords = np.empty((3, len(e)), np.float32)
        for q in range(3):
            np.multiply(I[q, 0][e], x, out=coords[q])
            coords[q] += I[q, 1][e] * y
            coords[q] += I[q, 2][e]
        return self._interp(coords, order).reshape(X.shape)

    # ------------------------------------------------------------------ intensities
    def _float_volume(self) -> np.ndarray:
        if self._vol_float is None:
            self._vol_float = self.volume.astype(np.float32)
        return self._vol_float

    def sample(self, X: np.ndarray, order: str = "linear") -> np.ndarray:
        """Intensities of the acquired volume at nominal positions X (..., 3) mm (float32)."""
        if order not in _ORDERS:
            raise ConfigError(f"interpolation must be one of {', '.join(_ORDERS)} (got {order!r})")
        shp = X.shape[:-1]
        X = X.reshape(-1, 3)
        zi = np.interp(X[:, 2], self.slice_z, np.arange(len(self.slice_z), dtype=float))
        s0 = np.clip(np.rint(zi).astype(int), 0, len(self.slice_z) - 1)
        ri = (X[:, 1] - self.offset[s0, 1]) / self.spacing[0]
        ci = (X[:, 0] - self.offset[s0, 0]) / self.spacing[1]
        return self._interp(np.stack([zi, ri, ci]), order).reshape(shp)

    def _interp(self, coords: np.ndarray, order: str) -> np.ndarray:
        """The acquired volume at index coordinates (3, m): slice, row, column (float32); beyond the
        volume the edge value continues (``mode="nearest"``)."""
        k = _ORDERS[order]
        if k == 3:
            if self._coeffs is None:
                self._coeffs = ndimage.spline_filter(self._float_volume(), order=3, mode="nearest", output=np.float32)
            return ndimage.map_coordinates(self._coeffs, coords, order=3, mode="nearest", prefilter=False)
        # Nearest and trilinear by hand: scipy's map_coordinates holds the GIL, these numpy gathers and
        # lerps do not, so the image bands run in parallel (measured: 10 ms vs 14 ms on one core for
        # 640 x 480, 5.7 ms on two; equal to map_coordinates within 3e-5 grey levels).
        S, R, C = self.volume.shape
        vf = self._float_volume().reshape(-1)
        if k == 0:
            z = np.clip(np.rint(coords[0]), 0, S - 1).astype(np.int32)
            r = np.clip(np.rint(coords[1]), 0, R - 1).astype(np.int32)
            c = np.clip(np.rint(coords[2]), 0, C - 1).astype(np.int32)
            return vf[(z * R + r) * C + c]
        z = np.clip(coords[0], 0, S - 1)
        r = np.clip(coords[1], 0, R - 1)
        c = np.clip(coords[2], 0, C - 1)
        z0 = np.minimum(z.astype(np.int32), max(S - 2, 0))
        r0 = np.minimum(r.astype(np.int32), R - 2)
        c0 = np.minimum(c.astype(np.int32), C - 2)
        fz, fr, fc = (z - z0).astype(np.float32), (r - r0).astype(np.float32), (c - c0).astype(np.float32)
        b = (z0 * R + r0) * C + c0
        lo = vf[b]
        lo += (vf[b + 1] - lo) * fc
        t = vf[b + C]
        t += (vf[b + C + 1] - t) * fc
        lo += (t - lo) * fr
        if S == 1:
            return lo
        b += R * C
        hi = vf[b]
        hi += (vf[b + 1] - hi) * fc
        t = vf[b + C]
        t += (vf[b + C + 1] - t) * fc
        hi += (t - hi) * fr
        lo += (hi - lo) * fz
        return lo

    def image(
        self,
        z: float,
        displacements: np.ndarray | None = None,
        *,
        order: str = "linear",
        needle: np.ndarray | None = None,
        needle_diameter: float = 1.27,
        comet_tail: bool = True,
        map_stride: int = 1,
        nominal: np.ndarray | None = None,
    ) -> np.ndarray:
        """(R, C) uint8 B-mode image of plane z (mm) with the tissue deformed by ``displacements`` (n, 3) mm.

        order : "nearest", "linear" or "cubic" interpolation of the acquired slices.
        needle : (m, 3) knot positions (scene frame, base first) to overlay where they cross the plane.
        map_stride : compute the deformed-to-nominal map on every map_stride-th pixel and interpolate
            it between (1 = every pixel, exact).
        nominal : (n, 3) the nominal mesh the displacements refer to, if not the bundle's
            (``Simulator.nominal_points()``: relocated or remeshed contact nodes).
        """
        tb = self._tables(z, displacements, nominal=nominal)
        img = np.empty(self.shape, np.float32)
        bands = np.array_split(np.arange(self.shape[0]), self.threads)  # (smaller bands measured slower)

        if order not in _ORDERS:
            raise ConfigError(f"interpolation must be one of {', '.join(_ORDERS)} (got {order!r})")

        def band(r: np.ndarray) -> None:
            rows = slice(int(r[0]), int(r[-1]) + 1)
            v = self._sample_rows(tb, rows, order) if map_stride == 1 else None
            if v is None:
                X, _ = self._map_rows(tb, rows, map_stride)
                v = self.sample(X, order)
            img[rows] = v

        if self.threads > 1:  # numpy and ndimage release the GIL: bands run on separate cores
            list(self._pool().map(band, bands))
        else:
            for r in bands:
                band(r)
        if needle is not None:
            self.overlay_needle(img, z, np.asarray(needle, float), needle_diameter, comet_tail)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    # ------------------------------------------------------------------ needle overlay
    def needle_crossing(self, z: float, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Where the knot polyline crosses plane z: (point (3,), unit tangent (3,)), or None."""
        dz = knots[:, 2] - z
        cross = np.flatnonzero((dz[:-1] <= 0) & (dz[1:] >= 0) & (dz[1:] != dz[:-1]))
        if len(cross) == 0:
            return None
        i = int(cross[0])
        t = -dz[i] / (dz[i + 1] - dz[i])
        seg = knots[i + 1] - knots[i]
        return knots[i] + t * seg, seg / np.linalg.norm(seg)

    def overlay_needle(self, img: np.ndarray, z: float, knots: np.ndarray, diameter: float, comet_tail: bool) -> None:
        """Draw the shaft's bright ellipse (and comet tail) into img (float, modified in place)."""
        hit = self.needle_crossing(z, knots)
        if hit is None:
            return
        c, t = hit
        s = self.slice_index(z)
        X, Y = self.pixel_xy(s)
        probe = (
            self.probe_xy
            if self.probe_xy is not None
            else np.array([c[0], self.offset[s, 1] + self.shape[0] * self.spacing[0] + tol.probe_below_image])
        )
        radial = c[:2] - probe
        dist = float(np.linalg.norm(radial))
        radial = radial / dist if dist > 0 else np.array([0.0, -1.0])
        along = np.array([-radial[1], radial[0]])  # perpendicular to the line from the probe
        r = 0.5 * diameter
        cos_tilt = max(abs(float(t[2])), tol.trus_min_cos)
        # the bean: long axis across the beam (orbital elongation grows with depth), the short one
        # along it; a tilted shaft is cut obliquely, stretching the spot along its in-plane direction
        a = r * tol.trus_spot_elongation * (1 + dist / tol.trus_spot_depth) / cos_tilt
        b = r * tol.trus_spot_thickness
        reach = max(a, b) + (tol.trus_tail_length if comet_tail else 0.0) + 2 * float(self.spacing.max())
        rows = np.flatnonzero(np.abs(Y[:, 0] - c[1]) <= reach)
        cols = np.flatnonzero(np.abs(X[0] - c[0]) <= reach)
        if len(rows) == 0 or len(cols) == 0:
            return
        win = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        img, X, Y = img[win], X[win], Y[win]
        dx, dy = X - c[0], Y - c[1]
        pa = dx * along[0] + dy * along[1]
        pr = dx * radial[0] + dy * radial[1]
        q = (pa / a) ** 2 + (pr / b) ** 2
        spot = np.clip(1.5 - q, 0.0, 1.0)
        np.maximum(img, 255.0 * spot, out=img)
        if comet_tail:
            # stripes every ~diameter (steel's faster sound shortens them), fading away from the probe
            depth = pr - b
            lateral = np.abs(pa) < a * tol.trus_tail_width
            behind = (depth > 0) & (depth < tol.trus_tail_length) & lateral
            stripes = 0.5 * (1 + np.cos(2 * math.pi * depth / (tol.trus_tail_period * diameter)))
            fade = np.exp(-depth / (0.3 * tol.trus_tail_length))
            tail = np.where(behind, tol.trus_tail_brightness * 255.0 * stripes * fade, 0.0)
            np.maximum(img, tail, out=img)

    # ------------------------------------------------------------------ the direct approach (4.4)
    def direct_image(self, z: float, displacements: np.ndarray, *, band: float | None = None) -> np.ndarray:
        """(R, C) float image of plane z by moving tagged voxels forward (Alg. 4.1): every acquired
        voxel within ``band`` (mm, default half the slice spacing) of the plane after deformation is
        splatted to its nearest pixel (mean where several land; holes keep the nominal image)."""
        band = band if band is not None else 0.5 * float(np.median(np.diff(self.slice_z)))
        s_near = self.slice_index(z)
        base = self.volume[s_near].astype(np.float32).copy()
        acc = np.zeros(self.shape)
        cnt = np.zeros(self.shape)
        u = np.asarray(displacements, float)
        for s in range(len(self.slice_z)):
            if abs(self.slice_z[s] - z) > band + np.abs(u[:, 2]).max():
                continue
            el = self._start_elements(s)
            inside = el >= 0
            X, Y = self.pixel_xy(s)
            xs = np.stack([X[inside], Y[inside], np.full(int(inside.sum()), self.slice_z[s])], axis=1)
            e = el[inside] // self._sub  # the tagged mesh tet
            tets = self.bundle.tets
            p = self.bundle.points[tets[e]]
            J = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)
            lam = np.linalg.solve(J, (xs - p[:, 0])[..., None])[..., 0]
            w = np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)
            if self._tets10 is not None:  # the quadratic field itself, at each voxel
                moved = xs + np.einsum("ki,kij->kj", tet10_shape(w)[0], u[self._tets10[e]])
            else:
                moved = xs + np.einsum("ki,kij->kj", w, u[tets[e]])
            near = np.abs(moved[:, 2] - z) <= band
            ci = np.rint((moved[near, 0] - self.offset[s_near, 0]) / self.spacing[1]).astype(int)
            ri = np.rint((moved[near, 1] - self.offset[s_near, 1]) / self.spacing[0]).astype(int)
            ok = (ri >= 0) & (ri < self.shape[0]) & (ci >= 0) & (ci < self.shape[1])
            vals = self.volume[s][inside][near][ok].astype(float)
            np.add.at(acc, (ri[ok], ci[ok]), vals)
            np.add.at(cnt, (ri[ok], ci[ok]), 1.0)
        hit = cnt > 0
        base[hit] = acc[hit] / cnt[hit]
        return base
