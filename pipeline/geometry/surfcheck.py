"""Surface checks and booleans: the trimesh / manifold3d adapter, plus a self-intersection test.

Everything takes and returns plain arrays: ``vertices`` (n, 3) float64 mm,
``faces`` (m, 3) int64, counter-clockwise seen from outside.

The self-intersection test is written here because neither trimesh (needs the
optional python-fcl, and tests mesh pairs) nor manifold3d (assumes its input is
already free of self-intersections) answers "does this one mesh cross itself".
It is vectorised: candidate pairs from a KD-tree over triangle centroids, then a
segment-triangle test of every edge of one triangle against the other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from brachyprep.runtime.tolerances import tol

__all__ = [
    "SurfaceCheck",
    "check_surface",
    "self_intersections",
    "to_manifold",
    "from_manifold",
    "triangle_min_angles",
    "boolean",
    "volume",
    "clearance_inside",
]

_EPS = 1e-9  # relative parameter tolerance for "strictly inside" in the edge-triangle test


@dataclass(frozen=True)
class SurfaceCheck:
    watertight: bool
    winding_consistent: bool
    volume: float  # mm^3, > 0 for outward orientation
    euler: int
    n_bodies: int
    self_intersecting_pairs: int

    @property
    def ok(self) -> bool:
        return self.watertight and self.winding_consistent and self.volume > 0 and self.self_intersecting_pairs == 0

    def problems(self) -> list[str]:
        out = []
        if not self.watertight:
            out.append("not watertight (open or non-manifold edges)")
        if not self.winding_consistent:
            out.append("inconsistent winding")
        if self.volume <= 0:
            out.append(f"volume {self.volume:.1f} mm^3 is not positive (inward orientation)")
        if self.self_intersecting_pairs:
            out.append(f"{self.self_intersecting_pairs} self-intersecting triangle pairs")
        return out


def _trimesh(vertices: np.ndarray, faces: np.ndarray):
    import trimesh

    return trimesh.Trimesh(
        vertices=np.asarray(vertices, float), faces=np.asarray(faces, np.int64), process=False, validate=False
    )


def volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume, mm^3 (divergence theorem)."""
    v = np.asarray(vertices, float)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def check_surface(vertices: np.ndarray, faces: np.ndarray) -> SurfaceCheck:
    """Watertightness, winding, volume, Euler characteristic, bodies and self-intersections."""
    m = _trimesh(vertices, faces)
    return SurfaceCheck(
        watertight=bool(m.is_watertight),
        winding_consistent=bool(m.is_winding_consistent),
        volume=volume(vertices, faces),
        euler=int(m.euler_number),
        n_bodies=int(len(m.split(only_watertight=False))) if len(faces) else 0,
        self_intersecting_pairs=int(len(self_intersections(vertices, faces))),
    )


def _segment_hits(p0: np.ndarray, p1: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Does segment p0-p1 (k, 3) cross triangle tri (k, 3, 3) strictly inside both? (Moeller-Trumbore).

    "Strictly": both segment ends lie more than ``tol.self_intersection`` (mm) off
    the triangle's plane on opposite sides, so touching and near-coplanar
    configurations (which rounding makes ambiguous) do not count.
    """
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nlen = np.linalg.norm(nrm, axis=1)
    nrm = nrm / np.maximum(nlen, 1e-300)[:, None]
    d0 = np.einsum("ij,ij->i", p0 - tri[:, 0], nrm)
    d1 = np.einsum("ij,ij->i", p1 - tri[:, 0], nrm)
    apart = (d0 * d1 < 0) & (np.minimum(np.abs(d0), np.abs(d1)) > tol.self_intersection) & (nlen > 0)
    d = p1 - p0
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    a = np.einsum("ij,ij->i", e1, h)
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(d, axis=1)
    ok = np.abs(a) > 1e-12 * np.maximum(scale, 1e-300)
    a = np.where(ok, a, 1.0)
    s = p0 - tri[:, 0]
    u = np.einsum("ij,ij->i", s, h) / a
    q = np.cross(s, e1)
    v = np.einsum("ij,ij->i", d, q) / a
    t = np.einsum("ij,ij->i", e2, q) / a
    return apart & ok & (u > _EPS) & (v > _EPS) & (u + v < 1 - _EPS) & (t > _EPS) & (t < 1 - _EPS)


def _candidate_pairs(cen: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """Face pairs whose bounding spheres overlap, without a quadratic blow-up.

    Most faces are small: they are paired through a KD-tree at twice the 99th
    percentile radius.  The few large ones are paired one by one with a ball
    query of their own radius plus that percentile.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(cen)
    r_small = float(np.percentile(rad, 99.0)) if len(rad) > 100 else float(rad.max())
    small = rad <= r_small
    pairs = [tree.query_pairs(2.0 * r_small, output_type="ndarray")]
    for i in np.nonzero(~small)[0]:
        js = np.asarray(
            tree.query_ball_point(cen[i], float(rad[i]) + float(rad.max() if not small.all() else r_small)),
            dtype=np.int64,
        )
        js = js[js != i]
        pairs.append(np.c_[np.full(len(js), i), js])
    p = np.concatenate([q for q in pairs if len(q)]) if any(len(q) for q in pairs) else np.zeros((0, 2), np.int64)
    p = np.sort(p, axis=1)
    return np.unique(p, axis=0) if len(p) else p


def self_intersections(vertices: np.ndarray, faces: np.ndarray, chunk: int = 500_000) -> np.ndarray:
    """(k, 2) indices of face pairs that cross each other (sharing a vertex does not count)."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    if len(f) < 2:
        return np.zeros((0, 2), np.int64)
    tri = v[f]
    cen = tri.mean(axis=1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max(axis=1)
    pairs = _candidate_pairs(cen, rad)
    found = []
    for start in range(0, len(pairs), chunk):
        i, j = pairs[start : start + chunk, 0], pairs[start : start + chunk, 1]
        near = np.linalg.norm(cen[i] - cen[j], axis=1) <= rad[i] + rad[j]
        i, j = i[near], j[near]
        shared = (f[i][:, :, None] == f[j][:, None, :]).any(axis=2).sum(axis=1)
        keep = shared < 2  # pairs sharing an edge cannot cross except by folding, which the edge test misses anyway
        i, j = i[keep], j[keep]
        hit = np.zeros(len(i), dtype=bool)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            hit |= _segment_hits(tri[i, a], tri[i, b], tri[j])
            hit |= _segment_hits(tri[j, a], tri[j, b], tri[i])
        found.append(np.stack([i[hit], j[hit]], axis=1))
    return np.concatenate(found) if found else np.zeros((0, 2), np.int64)


def triangle_min_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smallest interior angle of each triangle, degrees."""
    t = np.asarray(vertices, float)[np.asarray(faces)]
    angles = []
    for k in range(3):
        a = t[:, (k + 1) % 3] - t[:, k]
        b = t[:, (k + 2) % 3] - t[:, k]
        c = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        angles.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return np.min(angles, axis=0)


def clearance_inside(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed distance of points (k, 3) to a closed surface, mm: > 0 inside it (VTK implicit distance)."""
    import pyvista as pv

    surf = pv.PolyData(np.asarray(vertices, float), np.c_[np.full(len(faces), 3), np.asarray(faces)].ravel())
    probe = pv.PolyData(np.asarray(points, float))
    return -np.asarray(probe.compute_implicit_distance(surf)["implicit_distance"], dtype=np.float64)


def to_manifold(vertices: np.ndarray, faces: np.ndarray):
    import manifold3d as m3

    # float64 throughout: float32 rounding at patient coordinates (~600 mm) is ~6e-5 mm,
    # enough to fold the near-degenerate triangles booleans produce.
    mesh = m3.Mesh64(
        vert_properties=np.array(vertices, dtype=np.float64, order="C"),
        tri_verts=np.array(faces, dtype=np.uint64, order="C"),
    )
    return m3.Manifold(mesh)


def from_manifold(man) -> tuple[np.ndarray, np.ndarray]:
    mesh = man.to_mesh64()
    return np.array(mesh.vert_properties[:, :3], dtype=np.float64, order="C"), np.array(mesh.tri_verts, dtype=np.int64)


def boolean(
    a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], op: str
) -> tuple[np.ndarray, np.ndarray]:
    """``op`` in {"union", "difference", "intersection"} of two closed surfaces."""
    ma, mb = to_manifold(*a), to_manifold(*b)
    out = {"union": ma + mb, "difference": ma - mb, "intersection": ma ^ mb}[op]
    return from_manifold(out)


def closest_points(x: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n, 3): for each point x[i], the closest point of its candidate triangles tri[i] (n, k, 3, 3), mm: the
    triangles' planes' feet where those lie inside them, else the closest point of their edges (a degenerate
    triangle counts by its edges).  Vectorised for many points with a few dozen candidates each."""
    a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    xx = x[:, None, :]
    n = np.cross(b - a, c - a)
    nn = np.maximum(np.einsum("nki,nki->nk", n, n), 1e-300)
    foot = xx - (np.einsum("nki,nki->nk", xx - a, n) / nn)[..., None] * n
    inside = np.ones(a.shape[:2], bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("nki,nki->nk", np.cross(v - u, foot - u), n) >= 0.0
    cands = [np.where(inside[..., None], foot, np.inf)]
    for u, v in ((a, b), (b, c), (c, a)):
        d = v - u
        t = np.clip(np.einsum("nki,nki->nk", xx - u, d) / np.maximum(np.einsum("nki,nki->nk", d, d), 1e-300), 0, 1)
        cands.append(u + t[..., None] * d)
    q = np.concatenate(cands, axis=1)  # (n, 4k, 3)
    dist = np.einsum("nki,nki->nk", q - xx, q - xx)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    return q[np.arange(len(x)), np.argmin(dist, axis=1)]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float]:
    """(n, 3) unit area-weighted vertex normals of a triangle surface (zero rows for unused vertices) and its
    total area, mm^2: what a normal offset that gives a surface back a volume needs."""
    p = vertices[faces]
    fn = 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    vn = np.zeros_like(np.asarray(vertices, float))
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    return vn, float(np.linalg.norm(fn, axis=1).sum())
