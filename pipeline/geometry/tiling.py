"""Contour tiling primitives: optimal strips between two loops, loop splitting for branches, caps.

Written by hand because none of the stack's libraries tiles parallel contours
(VTK's vtkRuledSurfaceFilter is greedy and takes no branching; gmsh and
manifold3d mesh volumes, not slices).  Caps use the ``triangle`` package
(Shewchuk's constrained quality Delaunay triangulator, a small PyPI wheel): the
issue names it, and gmsh would need a model per cap.

All arrays: points (m, 3) float64 mm in the scene frame; faces (k, 3) int64
indices into a structure-wide vertex table, counter-clockwise seen from outside.
"""

from __future__ import annotations

import numpy as np

__all__ = ["optimal_strip", "split_loop", "cap_region", "tri_area", "tri_edge2", "TILING_COSTS"]


def tri_area(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Areas of triangles (..., 3) given their corners, mm^2."""
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)


def tri_edge2(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Sums of squared edge lengths of triangles, mm^2 (small for compact, well-shaped triangles)."""
    return np.sum((b - a) ** 2, axis=-1) + np.sum((c - b) ** 2, axis=-1) + np.sum((a - c) ** 2, axis=-1)


#: Tiling objectives: "area" = Fuchs-Kedem-Uselton's minimum area; "edge" = minimum sum of
#: squared edge lengths, which avoids the slivers minimum area makes along straight runs.
TILING_COSTS = {"area": tri_area, "edge": tri_edge2}


def optimal_strip(p: np.ndarray, q: np.ndarray, cost: str = "edge") -> tuple[list[tuple[str, int, int]], float]:
    """Optimal tiling between closed loops p (m, 3) and q (n, 3), both oriented alike.

    Fuchs-Kedem-Uselton (1977): a tiling is a monotone path on the m x n toroidal
    grid; every start offset on q is tried at once (the DP runs vectorised over
    the offsets), so the result is optimal over all of them.  ``cost`` is a key
    of ``TILING_COSTS``; the returned total is in its units.  Returns the
    triangle list as ("p", i, j) = (p_i, p_i+1, q_j) and ("q", i, j) = (p_i, q_j+1, q_j)
    with indices modulo m and n, and the total area.  For loops that are
    counter-clockwise seen from +z with q above p (or holes clockwise), these
    triangles face outward.
    """
    m, n = len(p), len(q)
    pi = np.arange(m)
    qj = np.arange(n)
    # advance on p from edge (i, j): triangle (p_i, p_i+1, q_j); advance on q: (p_i, q_j+1, q_j)
    fn = TILING_COSTS[cost]
    cost_p = fn(p[pi][:, None], p[(pi + 1) % m][:, None], q[qj][None, :])  # (m, n)
    cost_q = fn(p[pi][:, None], q[(qj + 1) % n][None, :], q[qj][None, :])  # (m, n)
    offsets = np.arange(n)
    inf = np.inf
    cost = np.full((m + 1, n + 1, n), inf)
    took_p = np.zeros((m + 1, n + 1, n), dtype=bool)
    cost[0, 0] = 0.0
    for i in range(m + 1):
        for jj in range(n + 1):
            if i == 0 and jj == 0:
                continue
            j_abs = (offsets + jj) % n
            best = np.full(n, inf)
            choose_p = np.zeros(n, dtype=bool)
            if i > 0:
                cand = cost[i - 1, jj] + cost_p[i - 1, j_abs]
                best = cand
                choose_p = np.ones(n, dtype=bool)
            if jj > 0:
                cand = cost[i, jj - 1] + cost_q[i % m, (offsets + jj - 1) % n]
                better = cand < best
                best = np.where(better, cand, best)
                choose_p = choose_p & ~better
            cost[i, jj] = best
            took_p[i, jj] = choose_p
    # A path may visit two grid states that are the same span edge (p_0, q_j), e.g. (0, j)
    # and (m, j): the strip would then wrap around p twice and reuse that edge four times.
    # That only happens for degenerate loops (tiny or far apart); take the cheapest
    # offset whose path does not.
    for s in np.argsort(cost[m, n], kind="stable"):
        s = int(s)
        if not np.isfinite(cost[m, n, s]):
            break
        tris: list[tuple[str, int, int]] = []
        seen: set[tuple[int, int]] = set()
        ok = True
        i, jj = m, n
        while i > 0 or jj > 0:
            if took_p[i, jj, s]:
                tris.append(("p", (i - 1) % m, (s + jj) % n))
                i -= 1
            else:
                tris.append(("q", i % m, (s + jj - 1) % n))
                jj -= 1
            state = (i % m, (s + jj) % n)
            if (i > 0 or jj > 0) and state in seen:
                ok = False
                break
            seen.add(state)
        if ok:
            tris.reverse()
            return tris, float(cost[m, n, s])
    raise ValueError(f"no tiling between loops of {m} and {n} nodes avoids reusing a span edge")


def split_loop(xy: np.ndarray, groups: tuple[np.ndarray, np.ndarray]) -> tuple[int, int] | None:
    """Pick a chord (c1, c2) of loop ``xy`` (m, 2) separating two groups of points.

    The chord is taken along the perpendicular bisector of the closest pair of
    points between the two groups; its ends snap to existing loop vertices, so
    the loop's vertex set is unchanged.  Returns the vertex indices, ordered so
    that the loop arc c1 -> c2 (forward) lies on group 0's side, or None when no
    chord inside the loop separates the groups.
    """
    from scipy.spatial import cKDTree
    from shapely.geometry import LineString, Polygon

    g0, g1 = groups
    d, k = cKDTree(g1).query(g0)
    a = g0[int(np.argmin(d))]
    b = g1[int(k[int(np.argmin(d))])]
    mid = 0.5 * (a + b)
    normal = b - a
    normal /= np.linalg.norm(normal)
    side = (xy - mid) @ normal  # < 0: group 0's side
    m = len(xy)
    poly = Polygon(xy)
    best = None
    # Candidate ends: vertices where the loop crosses the bisector (sign change to the next vertex).
    cross = [i for i in range(m) if np.sign(side[i]) != np.sign(side[(i + 1) % m])]
    ends = sorted({i if abs(side[i]) <= abs(side[(i + 1) % m]) else (i + 1) % m for i in cross})
    for x in range(len(ends)):
        for y in range(x + 1, len(ends)):
            c1, c2 = ends[x], ends[y]
            if (c2 - c1) % m < 2 or (c1 - c2) % m < 2:
                continue
            chord = LineString([xy[c1], xy[c2]])
            if not poly.buffer(1e-7).covers(chord):
                continue
            arc = [(c1 + t) % m for t in range(1, (c2 - c1) % m)]
            s0 = float(np.mean(side[arc])) if arc else 0.0
            dist = chord.distance(__import__("shapely").geometry.Point(mid))
            if best is None or dist < best[0]:
                best = (dist, (c1, c2) if s0 < 0 else (c2, c1))
    return None if best is None else best[1]


def cap_region(
    loops: list[np.ndarray], min_angle: float, max_area: float | None, seeds: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """Constrained quality triangulation of a planar region (outer loop first, then holes).

    loops : 2D loops (k_i, 2); the first is the outer boundary, the others holes.
    Boundary vertices are kept as given and boundary edges are not split (so the
    cap meets the tiled walls edge to edge); interior Steiner points are added
    for quality (minimum angle) and to honour ``max_area``; ``seeds`` (s, 2)
    are extra interior points to include.  Returns (vertices (v, 2), triangles
    (t, 3) counter-clockwise in 2D, number of boundary vertices); the boundary
    vertices come first, in loop order.
    """
    import triangle as tr
    from shapely.geometry import Polygon

    verts, segs, holes = [], [], []
    start = 0
    for k, loop in enumerate(loops):
        n = len(loop)
        verts.append(loop)
        idx = np.arange(n) + start
        segs.append(np.c_[idx, np.roll(idx, -1)])
        if k > 0:
            rp = Polygon(loop).representative_point()
            holes.append([rp.x, rp.y])
        start += n
    nb = start
    v = np.concatenate(verts + ([seeds] if seeds is not None and len(seeds) else []))
    data = {"vertices": v, "segments": np.concatenate(segs)}
    if holes:
        data["holes"] = np.array(holes)
    opts = f"pYQq{min_angle:g}" + (f"a{max_area:.6g}" if max_area else "")
    res = tr.triangulate(data, opts)
    out_v = res["vertices"]
    if not np.allclose(out_v[:nb], v[:nb]):
        raise RuntimeError("triangle moved boundary vertices")  # cannot happen with -Y
    return out_v, res["triangles"].astype(np.int64), nb
