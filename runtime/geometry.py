"""Tetrahedron geometry shared by the build and the runtime: signed volumes, right-handedness,
barycentric coordinates, face neighbours.  numpy only (``brachyprep.runtime`` imports no build stack).

Conventions: points (n, 3) float64, mm, scene frame; tets (k, 4) int node ids.  A tet is right-handed
when det[p1 - p0, p2 - p0, p3 - p0] > 0 (thesis 3.1).
"""

from __future__ import annotations

import numpy as np

from brachyprep.runtime.errors import MeshingError
from brachyprep.runtime.tolerances import tol

__all__ = [
    "signed_volumes",
    "edge_lengths",
    "right_handed",
    "jacobians",
    "inverse_jacobians",
    "weights",
    "barycentric",
    "face_neighbours",
    "vertical_chord",
    "plane_affine",
    "slice_weights",
    "smallest_int_type",
    "EDGES",
    "FACES",
]

#: corner pairs of a tet's six edges
EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
#: the face opposite each corner
FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(k,) signed volume, mm^3: det[p1-p0, p2-p0, p3-p0] / 6, > 0 for right-handed tets."""
    p = points[tets]
    return np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6.0


def edge_lengths(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(k, 6) edge lengths, mm, in the order of :data:`EDGES`."""
    p = points[tets]
    return np.linalg.norm(p[:, EDGES[:, 1]] - p[:, EDGES[:, 0]], axis=2)


def right_handed(
    points: np.ndarray, tets: np.ndarray, degenerate: float = tol.degenerate_tet
) -> tuple[np.ndarray, int]:
    """A copy of ``tets`` with corners 3 and 4 swapped where the signed volume is negative, and how many
    were swapped.  A tet whose |volume| is at most ``degenerate`` x (mean edge length)^3 has no
    orientation: :class:`MeshingError` naming it (``degenerate = 0`` refuses only exactly flat ones)."""
    tets = np.array(tets, dtype=np.int64, copy=True)
    vol = signed_volumes(points, tets)
    scale = edge_lengths(points, tets).mean(axis=1) ** 3
    bad = np.abs(vol) <= degenerate * scale
    if np.any(bad):
        i = int(np.nonzero(bad)[0][0])
        c = points[tets[i]].mean(axis=0)
        raise MeshingError(
            f"{int(bad.sum())} degenerate tetrahedra (near-zero volume), e.g. element {i} at "
            f"({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) mm with volume {vol[i]:.3g} mm^3",
            hint="re-mesh with mesh.optimize = true or another mesh.algorithm",
        )
    neg = vol < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets, int(neg.sum())


def jacobians(corners: np.ndarray) -> np.ndarray:
    """(k, 3, 3) the tets' Jacobians [p1 - p0, p2 - p0, p3 - p0] (as columns), mm, from their corner
    positions (k, 4, 3) mm."""
    c = np.asarray(corners, float)
    return np.stack([c[:, 1] - c[:, 0], c[:, 2] - c[:, 0], c[:, 3] - c[:, 0]], axis=2)


def inverse_jacobians(corners: np.ndarray) -> np.ndarray:
    """(k, 3, 3) inverses of the tets' Jacobians (:func:`jacobians`), from their corner positions
    (k, 4, 3) mm: row i is the gradient (1/mm) of corner i+1's barycentric weight."""
    return np.linalg.inv(jacobians(corners))


def weights(inv: np.ndarray, p0: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(m, 4) barycentric weights of points x (m, 3) or (3,) mm in m tets given by their inverse
    Jacobians inv (m, 3, 3) (:func:`inverse_jacobians`) and corner-0 positions p0 (m, 3)."""
    lam = np.einsum("kij,kj->ki", inv, x - p0)
    return np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)


def barycentric(
    points: np.ndarray, tets: np.ndarray, elem: np.ndarray, x: np.ndarray, grads: np.ndarray | None = None
) -> np.ndarray:
    """(m, 4) barycentric coordinates of x (m, 3, mm) in tets[elem] (m,).

    grads : optional (k, 4, 3) shape-function gradients of *all* tets (1/mm, from
    :func:`brachyprep.runtime.fem.shape_gradients`), so that repeated elements are not re-inverted.
    """
    elem = np.asarray(elem, dtype=np.int64)
    if grads is None:
        uniq, inv = np.unique(elem, return_inverse=True)
        g1 = inverse_jacobians(points[tets[uniq]])[inv]
    else:
        g1 = grads[elem][:, 1:]
    return weights(g1, points[tets[elem, 0]], x)


def face_neighbours(tets: np.ndarray) -> np.ndarray:
    """(k, 4) the tet across the face opposite each corner (-1 on the boundary)."""
    k = len(tets)
    faces = tets[:, FACES]
    key = np.sort(faces.reshape(-1, 3), axis=1)
    order = np.lexsort(key.T[::-1])
    ks = key[order]
    same = np.all(ks[1:] == ks[:-1], axis=1)
    nb = np.full(4 * k, -1, np.int64)
    a, b = order[:-1][same], order[1:][same]
    nb[a], nb[b] = b // 4, a // 4
    return nb.reshape(k, 4)


def vertical_chord(points: np.ndarray, tets: np.ndarray, xy) -> tuple[float, float] | None:
    """(z_min, z_max) where the line x, y = ``xy`` (parallel to the scene z axis) meets the mesh, or None.

    points : (n, 3) float64, mm, scene frame; tets : (k, 4).  From the boundary triangles (faces of one
    tet only) that the line crosses: exact for the piecewise-linear mesh, O(k).
    """
    faces = np.sort(np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]]), 1)
    uniq, count = np.unique(faces, axis=0, return_counts=True)
    tri = points[uniq[count == 1]]  # (m, 3, 3)
    x, y = float(xy[0]), float(xy[1])
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 0  # faces parallel to z do not bound a vertical line's chord
    if not ok.any():
        return None
    det = np.where(ok, det, 1.0)
    u = ((x - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (y - a[:, 1])) / det
    v = ((b[:, 0] - a[:, 0]) * (y - a[:, 1]) - (x - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    if not hit.any():
        return None
    z = tri[hit, 0, 2] + u[hit] * (tri[hit, 1, 2] - tri[hit, 0, 2]) + v[hit] * (tri[hit, 2, 2] - tri[hit, 0, 2])
    return float(z.min()), float(z.max())


def plane_affine(
    grads: np.ndarray, corner0: np.ndarray, ox: float, oy: float, z: float, dy: float, dx: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """On plane z, the barycentric weights of pixel (row i, column j) in each tet are affine in (i, j):
    w = a + b i + c j.  Returns (a, b, c), each (t, 4).

    grads : (t, 4, 3) 1/mm, the tets' shape-function gradients (``fem.shape_gradients``);
    corner0 : (t, 3) mm, each tet's first corner; (ox, oy) mm: scene x-y of pixel (0, 0);
    dy, dx : mm, the row and column steps.
    The tag stage (which picks each pixel's tet) and the runtime (which derives the weights of the
    stored tags at load, :func:`slice_weights`) both evaluate it, so the two agree bit for bit.
    """
    a = np.einsum("tkd,td->tk", grads, np.stack([ox - corner0[:, 0], oy - corner0[:, 1], z - corner0[:, 2]], axis=1))
    a[:, 0] += 1.0
    return a, grads[:, :, 1] * dy, grads[:, :, 0] * dx


def slice_weights(
    points: np.ndarray,
    tets: np.ndarray,
    grads: np.ndarray,
    element: np.ndarray,
    z: float,
    origin: np.ndarray,
    spacing: tuple[float, float],
) -> np.ndarray:
    """(R, C, 4) float64 barycentric weights of each pixel of one tagged slice in its tagged tet (0 where the
    tag is -1), as the tag stage computed them when it chose the tet (bit for bit: :func:`plane_affine`).

    points : (n, 3) mm, scene frame; tets : (k, 4); grads : (k, 4, 3) their shape-function gradients;
    element : (R, C) the slice's tags; z : the plane, mm; origin : (2,) scene x-y of pixel (0, 0), mm;
    spacing : (row step, column step) of the tagged pixels, mm.
    Affine per element, so a bundle need not store them (94 MB of the sample's 115 MB before format 2.0).
    """
    el = np.asarray(element, np.int64)
    R, C = el.shape
    out = np.zeros((R * C, 4))
    flat = el.reshape(-1)
    pix = np.flatnonzero(flat >= 0)
    if len(pix) == 0:
        return out.reshape(R, C, 4)
    uniq, inv = np.unique(flat[pix], return_inverse=True)
    a, b, c = plane_affine(
        grads[uniq], points[tets[uniq, 0]], float(origin[0]), float(origin[1]), float(z), spacing[0], spacing[1]
    )
    ii, jj = pix // C, pix % C
    out[pix] = a[inv] + b[inv] * ii[:, None] + c[inv] * jj[:, None]
    return out.reshape(R, C, 4)


def smallest_int_type(low: int, high: int) -> np.dtype:
    """The smallest signed integer dtype holding every value in [low, high] (int8, int16, int32 or int64)."""
    for dt in (np.int8, np.int16, np.int32, np.int64):
        info = np.iinfo(dt)
        if info.min <= low and high <= info.max:
            return np.dtype(dt)
    raise ValueError(f"no integer type holds [{low}, {high}]")
