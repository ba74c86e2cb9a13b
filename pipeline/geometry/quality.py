"""Tetrahedron quality metrics, vectorised (one module, used by the mesh report and the tests).

Input everywhere: points (n, 3) float64 mm and tets (k, 4) int64.
Definitions (thesis 3.3):

* aspect ratio = longest edge / diameter of the inscribed sphere (regular tet: sqrt(6) = 2.449);
* radius-edge ratio = circumradius / shortest edge (regular tet: sqrt(6)/4 = 0.612);
* dihedral angles: the six angles between face pairs (regular tet: 70.53 deg).
"""

from __future__ import annotations

import numpy as np

from brachyprep.runtime.geometry import EDGES, FACES, edge_lengths, signed_volumes

__all__ = [
    "signed_volumes",
    "edge_lengths",
    "dihedral_angles",
    "inradius",
    "circumradius",
    "metrics",
    "ASPECT_BINS",
    "RADIUS_EDGE_BINS",
    "histogram_table",
    "summary",
]

#: face k is opposite vertex k

#: Thesis Table 3.1 bins.
ASPECT_BINS = (1.1547, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0, 15.0, np.inf)
RADIUS_EDGE_BINS = (0.0, 0.707, 1.0, 1.1, 1.2, 1.4, 1.6, 1.8, 2.0, 2.5, 3.0, 10.0, np.inf)


def _face_normals(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (k, 4, 3) and areas (k, 4) of the faces opposite each vertex."""
    p = points[tets]
    a, b, c = (p[:, FACES[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(n, axis=2)
    n = n / np.maximum(2 * area, 1e-300)[..., None]
    # orient outward: away from the opposite vertex
    sign = np.sign(np.einsum("ijk,ijk->ij", n, a - p))
    return n * np.where(sign == 0, 1, sign)[..., None], area


def dihedral_angles(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(k, 6) interior dihedral angles, degrees, at the six edges."""
    n, _ = _face_normals(points, tets)
    out = np.empty((len(tets), 6))
    for e, (i, j) in enumerate(EDGES):
        # the edge (i, j) is shared by the faces opposite the two other vertices
        k, l = [v for v in range(4) if v not in (i, j)]
        c = -np.einsum("ij,ij->i", n[:, k], n[:, l])
        out[:, e] = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out


def inradius(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    _, area = _face_normals(points, tets)
    return 3.0 * np.abs(signed_volumes(points, tets)) / np.maximum(area.sum(axis=1), 1e-300)


def circumradius(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = points[tets]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    num = (
        np.einsum("ij,ij->i", a, a)[:, None] * np.cross(b, c)
        + np.einsum("ij,ij->i", b, b)[:, None] * np.cross(c, a)
        + np.einsum("ij,ij->i", c, c)[:, None] * np.cross(a, b)
    )
    den = 2.0 * np.einsum("ij,ij->i", a, np.cross(b, c))
    return np.linalg.norm(num, axis=1) / np.maximum(np.abs(den), 1e-300)


def metrics(points: np.ndarray, tets: np.ndarray) -> dict[str, np.ndarray]:
    """Per-tet arrays: volume, min/max edge, min/max dihedral, aspect ratio, radius-edge ratio."""
    L = edge_lengths(points, tets)
    d = dihedral_angles(points, tets)
    return {
        "volume": signed_volumes(points, tets),
        "min_edge": L.min(axis=1),
        "max_edge": L.max(axis=1),
        "min_dihedral": d.min(axis=1),
        "max_dihedral": d.max(axis=1),
        "aspect_ratio": L.max(axis=1) / np.maximum(2.0 * inradius(points, tets), 1e-300),
        "radius_edge": circumradius(points, tets) / np.maximum(L.min(axis=1), 1e-300),
    }


def outside_targets(q: dict[str, np.ndarray]) -> np.ndarray:
    """Which tets of :func:`metrics`' result ``q`` miss a mesh-quality target (dihedral angles within
    tol.target_min_dihedral..target_max_dihedral degrees, aspect ratio at most tol.target_max_aspect)."""
    from brachyprep.runtime.tolerances import tol

    return (
        (q["min_dihedral"] < tol.target_min_dihedral)
        | (q["max_dihedral"] > tol.target_max_dihedral)
        | (q["aspect_ratio"] > tol.target_max_aspect)
    )


def histogram_table(values: np.ndarray, bins: tuple) -> list[dict]:
    """Counts per bin [lo, hi) in the thesis's Table 3.1 layout."""
    counts, _ = np.histogram(values, bins=np.asarray(bins, float))
    out = []
    for lo, hi, c in zip(bins[:-1], bins[1:], counts):
        out.append({"range": f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">{lo:g}", "count": int(c)})
    return out


def summary(points: np.ndarray, tets: np.ndarray) -> dict:
    m = metrics(points, tets)
    return {
        "tets": int(len(tets)),
        "volume_min_mm3": float(m["volume"].min()),
        "volume_max_mm3": float(m["volume"].max()),
        "edge_min_mm": float(m["min_edge"].min()),
        "edge_max_mm": float(m["max_edge"].max()),
        "dihedral_min_deg": float(m["min_dihedral"].min()),
        "dihedral_max_deg": float(m["max_dihedral"].max()),
        "aspect_ratio_max": float(m["aspect_ratio"].max()),
        "radius_edge_max": float(m["radius_edge"].max()),
        "aspect_ratio_table": histogram_table(m["aspect_ratio"], ASPECT_BINS),
        "radius_edge_table": histogram_table(m["radius_edge"], RADIUS_EDGE_BINS),
        "inverted": int(np.sum(m["volume"] < 0)),
    }


def face_owners(tets: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t, 2) indices of the tets on either side of each triangle (-1 where there is none).

    Raises ValueError when a triangle is a face of more than two tets (a broken mesh).
    """
    faces = np.sort(tets[:, FACES].reshape(-1, 3), axis=1)
    owner = np.repeat(np.arange(len(tets)), 4)
    tri = np.sort(np.asarray(triangles), axis=1)
    key_dtype = np.dtype((np.void, faces.dtype.itemsize * 3))
    fk = np.ascontiguousarray(faces).view(key_dtype).ravel()
    tk = np.ascontiguousarray(tri.astype(faces.dtype)).view(key_dtype).ravel()
    order = np.argsort(fk, kind="stable")
    fk_sorted = fk[order]
    lo = np.searchsorted(fk_sorted, tk, side="left")
    hi = np.searchsorted(fk_sorted, tk, side="right")
    if np.any(hi - lo > 2):
        raise ValueError("a triangle is a face of more than two tetrahedra")
    out = -np.ones((len(tri), 2), np.int64)
    has1 = hi - lo >= 1
    out[has1, 0] = owner[order[lo[has1]]]
    has2 = hi - lo == 2
    out[has2, 1] = owner[order[lo[has2] + 1]]
    return out


def conformity(
    tets: np.ndarray, region: np.ndarray, interfaces: dict[str, np.ndarray], inner_region: dict[str, int]
) -> dict:
    """Check every interface triangle is a face of exactly two tets, of two different regions.

    ``one_inside_one_outside`` counts those with one of the two in the structure's own region: all of them
    for separate surfaces; where structures share interfaces (:mod:`.arrangement`) a piece of a structure's
    surface may lie between two others (a urethra cut at the capsule: the capsule there has the urethra
    on one side and the box on the other)."""
    out = {}
    for name, tris in interfaces.items():
        own = face_owners(tets, tris)
        both = np.all(own >= 0, axis=1)
        rin = inner_region[name]
        regs = np.where(own >= 0, region[np.maximum(own, 0)], -1)
        one_inside = np.sum(regs == rin, axis=1) == 1
        differ = regs[:, 0] != regs[:, 1]
        out[name] = {
            "triangles": int(len(tris)),
            "two_sided": int(both.sum()),
            "one_inside_one_outside": int((both & one_inside).sum()),
            "conforming": bool(np.all(both & differ)),
        }
    return out
