"""Local repair of the few poor tetrahedra the mesher leaves: Steiner points on interior edges.

Why by hand: gmsh's optimisers (its own, Netgen's, Relocate3D) only move interior
nodes and swap faces/edges; none inserts a node.  A tet whose four corners all
lie on surfaces that are kept as tiled (e.g. two nodes of the 4 mm urethra ring
and two of the prostate surface 8 mm away) has nothing they may move, so it
stays a wedge with a 11 degree dihedral however long they run; embedding extra
points in gmsh crashes its Delaunay mesher.  So this pass does the textbook
local operation itself: split an interior edge of a poor tet at a new node,
place that node where the worst dihedral of the tets around it is largest
(Nelder-Mead over its three coordinates, from the edge midpoint), and keep the
split only if the worst element around the edge got better.  Surface triangles
are never split, so interfaces stay conforming; new nodes are interior to one
region.  With ``slide=True`` a surface node that is on no feature (a rim where three
or more surface patches meet, an edge sharper than ``tol.repair_feature_angle``) may
also move, within the surface: its position is the closest point, on the surface as
it was handed in, to a step in its tangent plane, so the surface keeps its shape and
both regions on it keep the node (a thin surface triangle is then widened by the node
opposite its short edge, which no interior move can do).

Input/output: points (n, 3) float64 mm; tets (k, 4) int64 (any handedness);
region (k,) int; surface triangles (t, 3) of every interface and the box.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.geometry import quality, surfcheck
from brachyprep.runtime.errors import MeshingError
from brachyprep.runtime.geometry import EDGES, right_handed, signed_volumes
from brachyprep.runtime.tolerances import tol

__all__ = ["RepairReport", "repair", "poor_count"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RepairReport:
    bad_before: int  # tets outside [min_dihedral, max_dihedral] before
    bad_after: int
    nodes_added: int
    nodes_moved: int
    budget_exhausted: bool  # stopped at tol.repair_max_runs with poor tets left untried
    min_dihedral_before: float
    min_dihedral_after: float
    max_dihedral_before: float
    max_dihedral_after: float
    flips: int = 0  # 2-3 and 3-2 flips

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _badness(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(k,) how far each tet is from the target window, in degrees (<= 0: inside it); an aspect
    ratio above the aim counts tol.repair_aspect_weight degrees per unit."""
    d = quality.dihedral_angles(points, tets)
    aspect = quality.edge_lengths(points, tets).max(axis=1) / (2.0 * quality.inradius(points, tets))
    return np.maximum.reduce(
        [
            tol.repair_min_dihedral - d.min(axis=1),
            d.max(axis=1) - tol.repair_max_dihedral,
            tol.repair_aspect_weight * (aspect - tol.repair_max_aspect),
        ]
    )


def poor_count(points: np.ndarray, tets: np.ndarray) -> int:
    """How many tets lie outside the repair's window (dihedral angles, aspect ratio; tol.repair_*)."""
    T, _ = right_handed(np.asarray(points, float), tets, degenerate=0.0)
    return int(np.sum(_badness(points, T) > 0))


#: For each edge of EDGES, the two faces (opposite the other two vertices) that meet at it.
_EDGE_FACES = (np.array([2, 1, 1, 0, 0, 0]), np.array([3, 3, 2, 3, 2, 1]))


#: The six edges' (from, to) corners as index arrays; the four outward face normals of a
#: right-handed tet as cross products of those edges: n_k = E[A_k] x E[B_k] (face opposite k).
_EA, _EB = EDGES.T
_NA, _NB = np.array([3, 2, 0, 1]), np.array([4, 1, 2, 0])


def _worst_of(p: np.ndarray, parts: bool = False):
    """Worst-element score of tets given by their corners p (m, 4, 3), mm (larger is better): the
    smallest margin, in degrees, of any dihedral angle inside the repair window or of the aspect
    ratio below its aim (weighted as in _badness), or -inf if a tet is not right-handed with a
    non-degenerate volume.  The optimiser calls this ~10^5 times on a dozen tets, so it works
    from the six edge vectors in a few array passes (the same angles as pipeline/geometry/quality.py; a
    test compares them)."""
    E = p[:, _EB] - p[:, _EA]  # (m, 6, 3)
    a, b = E[:, _NA], E[:, _NB]
    n = np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )  # (m, 4, 3) outward, |n| = 2 area
    vol = -np.einsum("mi,mi->m", E[:, 2], n[:, 3]) / 6.0
    L = np.sqrt(np.einsum("mei,mei->me", E, E))
    if np.any(vol <= tol.degenerate_tet * (L.sum(axis=1) / 6.0) ** 3):
        return (-np.inf,) * 3 if parts else -np.inf
    nn = np.sqrt(np.einsum("mki,mki->mk", n, n))
    aspect = L.max(axis=1) * nn.sum(axis=1) / (12.0 * vol)  # longest edge / (2 * 3V / total face area)
    c = -np.einsum("mki,mki->mk", n[:, _EDGE_FACES[0]], n[:, _EDGE_FACES[1]]) / (
        nn[:, _EDGE_FACES[0]] * nn[:, _EDGE_FACES[1]]
    )
    lo = np.degrees(np.arccos(min(c.max(), 1.0))) - tol.repair_min_dihedral
    hi = tol.repair_max_dihedral - np.degrees(np.arccos(max(c.min(), -1.0)))
    asp = tol.repair_aspect_weight * (tol.repair_max_aspect - aspect.max())
    return (float(lo), float(hi), float(asp)) if parts else float(min(lo, hi, asp))


class _Budget:
    """Nelder-Mead runs left (tol.repair_max_runs): bounds the time spent on tets no operation can
    fix (e.g. wedges in a 1.3 mm gap between two kept surfaces)."""

    def __init__(self, runs: int):
        self.runs = runs

    def minimize(self, score, x0: np.ndarray, simplex: np.ndarray):
        from scipy.optimize import minimize  # here, not at import: it costs 0.4 s of every CLI start-up

        if self.runs <= 0:
            return None
        self.runs -= 1
        return minimize(
            score,
            x0,
            method="Nelder-Mead",
            options={
                "xatol": tol.repair_position,
                "fatol": tol.repair_angle,
                "maxiter": tol.repair_iterations,
                "initial_simplex": simplex,
            },
        )


def _simplex(x0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Nelder-Mead's starting simplex about x0: steps of tol.repair_simplex x the shortest edge of the
    tets p (m, 4, 3) being optimised (scipy's default, 5 % of each coordinate, is 5 mm at x = 100 mm and
    nothing at x = 0)."""
    h = tol.repair_simplex * float(np.sqrt(np.einsum("mei,mei->me", *(p[:, _EB] - p[:, _EA],) * 2)).min())
    return np.vstack([x0, x0 + h * np.eye(len(x0))])


def _acceptable(old: tuple, new: tuple) -> bool:
    """A change is kept if the worst margin improves and no part (min dihedral, max dihedral,
    aspect ratio) that was already outside its window gets worse, nor leaves it."""
    return min(new) > min(old) + tol.repair_angle and all(n >= min(o, 0.0) for o, n in zip(old, new))


def _improves(P: np.ndarray, old: np.ndarray, Q: np.ndarray, new: np.ndarray) -> bool:
    """Whether the tets ``new`` over points Q may replace the tets ``old`` over P: :func:`_acceptable`, and no
    more of them poor."""
    return _acceptable(_worst_of(P[old], parts=True), _worst_of(Q[new], parts=True)) and np.sum(
        _badness(Q, new) > 0
    ) <= np.sum(_badness(P, old) > 0)


def _split_one(P: np.ndarray, T: np.ndarray, R: np.ndarray, k: int, surf_edges: set, budget: _Budget) -> tuple | None:
    """Try the interior edges of tet k, longest first; return (new node, star tet indices, children with
    -1 for the new node) for the first split that improves the worst tet around the edge, else None."""
    tet = T[k]
    L = np.linalg.norm(P[tet[_EB]] - P[tet[_EA]], axis=1)
    for e in np.argsort(-L)[: tol.repair_edges]:
        a, b = int(tet[EDGES[e][0]]), int(tet[EDGES[e][1]])
        if (min(a, b), max(a, b)) in surf_edges:
            continue
        star = np.nonzero(np.any(T == a, axis=1) & np.any(T == b, axis=1))[0]
        if np.any(R[star] != R[star[0]]):
            continue  # an edge between regions lies on an interface; never split those
        ca, cb = T[star].copy(), T[star].copy()
        ca[ca == a] = -1  # the new node takes a's place in one child and b's in the other
        cb[cb == b] = -1
        children = np.concatenate([ca, cb])
        ids = np.unique(children[children >= 0])
        local = np.where(children < 0, len(ids), np.searchsorted(ids, children))
        P_loc = np.vstack([P[ids], np.zeros((1, 3))])

        def score(x, local=local, P_loc=P_loc):
            P_loc[-1] = x
            return -_worst_of(P_loc[local])

        x0 = 0.5 * (P[a] + P[b])
        if not np.isfinite(score(x0)):
            continue
        res = budget.minimize(score, x0, _simplex(x0, P[T[star]]))
        if res is not None and np.isfinite(res.fun):
            Q = np.vstack([P, res.x[None, :]])
            c = np.where(children < 0, len(P), children)
            if _improves(P, T[star], Q, c):
                return res.x, star, children
    return None


def _oriented(P: np.ndarray, tets: list[list[int]]) -> np.ndarray | None:
    """The tets (m, 4) made right-handed (:func:`right_handed`), or None if one of them is (nearly) flat."""
    try:
        return right_handed(P, tets)[0]
    except MeshingError:
        return None


def _flip_one(P: np.ndarray, T: np.ndarray, R: np.ndarray, k: int, surf_edges: set, surf_faces: set) -> tuple | None:
    """The textbook topological flips around tet k, which move no node: a 2-3 flip of an interior face (the
    two tets on it become three around the edge joining their apexes) or a 3-2 flip of an interior edge with
    three tets around it (they become two on the face of the three other corners), within one region and
    never across a surface face or edge.  gmsh's optimisers flip, but before the repair; after its moves and
    splits (and on MMG's surfaces, where gmsh's optimiser never ran on the repaired tets) nothing flipped.
    Returns (old tet indices, new tets (m, 4)) for the first flip that :func:`_improves` them, else None."""
    tet = [int(v) for v in T[k]]
    for i in range(4):  # 2-3: the face opposite corner i
        face = [tet[j] for j in range(4) if j != i]
        if tuple(sorted(face)) in surf_faces:
            continue
        share = np.nonzero(np.isin(T, face).sum(axis=1) == 3)[0]
        share = share[share != k]
        if len(share) != 1 or R[share[0]] != R[k]:
            continue
        j = int(share[0])
        d, e = tet[i], int(next(v for v in T[j] if v not in face))
        a, b, c = face
        cand = [[a, b, d, e], [b, c, d, e], [c, a, d, e]]
        vol = signed_volumes(P, np.array(cand, np.int64))
        if not (np.all(vol > 0) or np.all(vol < 0)):
            continue  # the edge d-e passes outside the face: no 2-3 flip
        new = _oriented(P, cand)
        old = np.array([k, j])
        if new is not None and _improves(P, T[old], P, new):
            return old, new
    for e_ in range(6):  # 3-2: an edge with three tets around it
        a, b = tet[EDGES[e_][0]], tet[EDGES[e_][1]]
        if (min(a, b), max(a, b)) in surf_edges:
            continue
        star = np.nonzero(np.any(T == a, axis=1) & np.any(T == b, axis=1))[0]
        if len(star) != 3 or np.any(R[star] != R[k]):
            continue
        ring = sorted(set(T[star].ravel().tolist()) - {a, b})
        if len(ring) != 3:
            continue
        cand = [ring + [a], ring + [b]]
        vol = signed_volumes(P, np.array(cand, np.int64))
        if vol[0] * vol[1] >= 0:
            continue  # a and b on one side of the ring's plane
        new = _oriented(P, cand)
        if new is not None and _improves(P, T[star], P, new):
            return star, new
    return None


class _Slider:
    """Surface nodes that may slide within their surface (see module docstring): for each, the reference
    triangles it may move over (its two-ring on the surface handed in) and its tangent plane."""

    def __init__(self, P: np.ndarray, tris: np.ndarray, exclude: np.ndarray):
        key = np.sort(tris, axis=1)
        tris = tris[np.unique(key, axis=0, return_index=True)[1]]
        self.P0, self.tris = P.copy(), tris
        e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
        owner = np.tile(np.arange(len(tris)), 3)
        ue, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        p = P[tris]
        fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        feature = cnt != 2
        two = np.nonzero(cnt == 2)[0]
        order = np.argsort(inv, kind="stable")
        starts = np.searchsorted(inv[order], two)
        f0, f1 = owner[order][starts], owner[order][starts + 1]  # the two triangles of each manifold edge
        # the two may be wound either way (patches of different regions): compare their lines, not their sides
        feature[two] = np.abs(np.einsum("mi,mi->m", fn[f0], fn[f1])) < np.cos(np.radians(tol.repair_feature_angle))
        # a needle or cap triangle's normal says nothing of the surface: an edge of one is no feature (else the
        # node that makes it, a node nearly on a rim, pins itself and stays; sliding is what mends it)
        sharp = surfcheck.triangle_min_angles(P, tris) < tol.repair_needle_angle
        feature[two] &= ~(sharp[f0] | sharp[f1])
        pinned = np.zeros(len(P), bool)
        pinned[ue[feature].ravel()] = True
        pinned[exclude] = True
        self.free = np.zeros(len(P), bool)
        self.free[np.unique(tris)] = True
        self.free &= ~pinned
        # a node on exactly two feature edges lies on a curve (a contact rim, where three patches meet, or a
        # crease) and may slide along it, between its two neighbours on the curve; a junction stays
        around: dict[int, list[int]] = {}
        for a, b in ue[feature].tolist():
            around.setdefault(a, []).append(b)
            around.setdefault(b, []).append(a)
        excluded = set(np.asarray(exclude).tolist())
        self.curve: dict[int, tuple[int, int]] = {
            v: (w[0], w[1]) for v, w in sorted(around.items()) if len(w) == 2 and v not in excluded
        }
        order = np.argsort(tris.ravel(), kind="stable")
        self._flat, self._starts = order // 3, np.searchsorted(tris.ravel()[order], np.arange(len(P) + 1))

    def _ring(self, v: int) -> np.ndarray:
        return self._flat[self._starts[v] : self._starts[v + 1]]

    def chart(self, v: int) -> tuple[np.ndarray, np.ndarray]:
        """(m, 3, 3) reference triangles of node v's two-ring and (2, 3) tangent directions."""
        one = self._ring(v)
        two = np.unique(np.concatenate([self._ring(int(w)) for w in np.unique(self.tris[one])]))
        p = self.P0[self.tris[one]]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]).sum(axis=0)
        n /= max(float(np.linalg.norm(n)), 1e-300)
        t1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        t1 /= np.linalg.norm(t1)
        return self.P0[self.tris[two]], np.stack([t1, np.cross(n, t1)])


def _on_segments(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The closest point to x (3,) on the segments a[i]-b[i] (m, 3), mm."""
    ab = b - a
    t = np.clip(np.einsum("mi,mi->m", x - a, ab) / np.maximum(np.einsum("mi,mi->m", ab, ab), 1e-300), 0.0, 1.0)
    c = a + t[:, None] * ab
    return c[int(np.argmin(np.einsum("mi,mi->m", c - x, c - x)))]


def _best_place(
    P: np.ndarray, T: np.ndarray, v: int, place, dim: int, budget: _Budget
) -> tuple[int, np.ndarray] | None:
    """Move node v to ``place(y)`` (y: ``dim`` coordinates, 0 = where it is) where the worst tet around it is
    best (Nelder-Mead), if that :func:`_improves` them: (v, new position) or None."""
    star = T[np.any(T == v, axis=1)]
    ids = np.unique(star)
    local = np.searchsorted(ids, star)
    P_loc = P[ids].copy()
    iv = int(np.searchsorted(ids, v))

    def score(y):
        P_loc[iv] = place(y)
        return -_worst_of(P_loc[local])

    y0 = np.zeros(dim)
    res = budget.minimize(score, y0, _simplex(y0, P[star]))
    if res is not None and np.isfinite(res.fun):
        x = place(res.x)
        Q = P.copy()
        Q[v] = x
        if _improves(P, star, Q, star):
            return v, x
    return None


def _slide_on_curve(
    P: np.ndarray, T: np.ndarray, v: int, slider: _Slider, budget: _Budget
) -> tuple[int, np.ndarray] | None:
    """Slide curve node v along its curve (the two segments to its curve neighbours as handed in)."""
    w1, w2 = slider.curve[v]
    a, b = slider.P0[[w1, v]], slider.P0[[v, w2]]
    t = slider.P0[w2] - slider.P0[w1]
    t /= max(float(np.linalg.norm(t)), 1e-300)
    x_base = P[v].copy()
    return _best_place(P, T, v, lambda y: _on_segments(x_base + y[0] * t, a, b), 1, budget)


def _slide_one(P: np.ndarray, T: np.ndarray, k: int, slider: _Slider, budget: _Budget) -> tuple[int, np.ndarray] | None:
    """Slide one surface corner of tet k within its surface (or a curve node along its curve) to where the
    worst tet around it is best."""
    for v in T[k]:
        v = int(v)
        if v in slider.curve:
            move = _slide_on_curve(P, T, v, slider, budget)
        elif v < len(slider.free) and slider.free[v]:
            ref, tang = slider.chart(v)
            x_base = P[v].copy()

            def place(y, ref=ref, tang=tang, x_base=x_base):
                return surfcheck.closest_points((x_base + y @ tang)[None], ref[None])[0]

            move = _best_place(P, T, v, place, 2, budget)
        else:
            continue
        if move is not None:
            return move
    return None


def _insert_one(P: np.ndarray, T: np.ndarray, k: int, budget: _Budget) -> tuple | None:
    """Split tet k into four at a new node inside it, placed where the worst of the four is best: the one
    operation that mends a tet lying alone across a wide angle at a surface edge (a contact rim, where the
    two organs' surfaces meet at nearly 180 degrees and neither edge nor node may move).  Returns as
    :func:`_split_one`, or None."""
    tet = T[k]
    children = np.repeat(tet[None, :], 4, axis=0)
    children[np.arange(4), np.arange(4)] = -1
    ids = np.sort(tet)
    P_loc = np.vstack([P[ids], np.zeros((1, 3))])
    local = np.where(children < 0, 4, np.searchsorted(ids, children))

    def score(x, local=local, P_loc=P_loc):
        P_loc[-1] = x
        return -_worst_of(P_loc[local])

    x0 = P[tet].mean(axis=0)
    if not np.isfinite(score(x0)):
        return None
    res = budget.minimize(score, x0, _simplex(x0, P[tet][None]))
    if res is None or not np.isfinite(res.fun):
        return None
    Q = np.vstack([P, res.x[None, :]])
    c = np.where(children < 0, len(P), children)
    star = np.array([k])
    if _improves(P, T[star], Q, c):
        return res.x, star, children
    return None


def _free_axes(P: np.ndarray, fixed: np.ndarray, box: np.ndarray | None, on_box: np.ndarray) -> np.ndarray:
    """(n, 3) bool: the coordinates each node may move along without changing any surface:
    none for nodes of kept surfaces, the in-plane ones for box-face nodes, all for interior nodes."""
    free = np.ones((len(P), 3), bool)
    free[fixed] = False
    if box is not None:
        pinned = (np.abs(P - box[0]) <= tol.fixed_face) | (np.abs(P - box[1]) <= tol.fixed_face)
        free[on_box] = ~pinned[on_box]
    return free


def _relocate_one(
    P: np.ndarray, T: np.ndarray, k: int, free: np.ndarray, budget: _Budget
) -> tuple[int, np.ndarray] | None:
    """Move one corner of tet k along its free coordinates to where the worst tet around it is best;
    return (node, new position) if that improves on the current worst, else None."""
    for v in T[k]:
        axes = np.nonzero(free[v])[0]
        if not len(axes):
            continue
        star = T[np.any(T == v, axis=1)]
        x_base = P[v].copy()
        ids = np.unique(star)
        local = np.searchsorted(ids, star)
        P_loc = P[ids].copy()
        iv = int(np.searchsorted(ids, v))

        def score(y, axes=axes, local=local, P_loc=P_loc, iv=iv):
            P_loc[iv, axes] = y
            return -_worst_of(P_loc[local])

        res = budget.minimize(score, x_base[axes], _simplex(x_base[axes], P[star]))
        if res is not None and np.isfinite(res.fun):
            x = x_base.copy()
            x[axes] = res.x
            Q = P.copy()
            Q[v] = x
            if _improves(P, star, Q, star):
                return int(v), x
    return None


def _replace(P: np.ndarray, T: np.ndarray, R: np.ndarray, badv: np.ndarray, hopeless: np.ndarray, gone, new):
    """The mesh with tets ``gone`` (indices, all of one region) replaced by ``new`` (m, 4) of that region, their
    badness computed and their hopeless flags cleared: (T, R, badv, hopeless)."""
    keep = np.ones(len(T), bool)
    keep[gone] = False
    return (
        np.concatenate([T[keep], new]),
        np.concatenate([R[keep], np.full(len(new), R[gone[0]])]),
        np.concatenate([badv[keep], _badness(P, new)]),
        np.concatenate([hopeless[keep], np.zeros(len(new), bool)]),
    )


def repair(
    points: np.ndarray,
    tets: np.ndarray,
    region: np.ndarray,
    surface_tris: list[np.ndarray],
    *,
    box: np.ndarray | None = None,
    box_tris: np.ndarray | None = None,
    max_nodes: int | None = None,
    slide: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, RepairReport]:
    """Improve poor tets (see module docstring) by moving free nodes and splitting interior edges.

    surface_tris : the triangles (t, 3) of every kept surface; their nodes never move.
    box, box_tris : the box's (2, 3) corners and its face triangles; their nodes slide within
        their faces only.  slide : surface nodes off features may move within their surface.
        Returns (points, tets, region, report); tets come back right-handed.
    Tets that cannot be improved are left as they are (the quality report and its targets show them).
    """
    max_nodes = tol.repair_max_nodes if max_nodes is None else max_nodes
    P = np.asarray(points, float).copy()
    T, _ = right_handed(P, tets, degenerate=0.0)  # degenerate tets are renumber's error, not ours
    R = np.asarray(region).copy()
    all_tris = list(surface_tris) + ([box_tris] if box_tris is not None else [])
    fixed = (
        np.unique(np.concatenate([np.asarray(t).ravel() for t in surface_tris]))
        if surface_tris
        else np.zeros(0, np.int64)
    )
    on_box = np.unique(np.asarray(box_tris).ravel()) if box_tris is not None else np.zeros(0, np.int64)
    surf_edges = set()
    for tri in all_tris:
        for a, b in ((0, 1), (1, 2), (2, 0)):
            e = np.sort(np.asarray(tri)[:, [a, b]], axis=1)
            surf_edges.update(map(tuple, e.tolist()))
    surf_faces = {tuple(sorted(map(int, t))) for tri in all_tris for t in np.asarray(tri)}
    flips = 0
    slider = (
        _Slider(P, np.concatenate([np.asarray(t, np.int64) for t in surface_tris]), on_box)
        if slide and surface_tris
        else None
    )
    bad0 = _badness(P, T)
    d0 = quality.dihedral_angles(P, T)
    added = moved = 0
    budget = _Budget(tol.repair_max_runs)
    badv = _badness(P, T)
    hopeless = np.zeros(len(T), bool)  # tets that neither operation improved
    while budget.runs > 0:
        cand = np.nonzero((badv > 0) & ~hopeless)[0]
        if not len(cand):
            break
        k = int(cand[np.argmax(badv[cand])])
        if moved < tol.repair_max_moves:
            move = _relocate_one(P, T, k, _free_axes(P, fixed, box, on_box), budget)
            if move is None and slider is not None:
                move = _slide_one(P, T, k, slider, budget)
            if move is not None:
                P[move[0]] = move[1]
                star = np.nonzero(np.any(T == move[0], axis=1))[0]
                badv[star] = _badness(P, T[star])
                hopeless[star] = False
                moved += 1
                continue
        flip = _flip_one(P, T, R, k, surf_edges, surf_faces)
        if flip is not None:
            T, R, badv, hopeless = _replace(P, T, R, badv, hopeless, *flip)
            flips += 1
            continue
        split = _split_one(P, T, R, k, surf_edges, budget) if added < max_nodes else None
        if split is None and slide and added < max_nodes:
            split = _insert_one(P, T, k, budget)
        if split is None:
            hopeless[k] = True
            continue
        x, star, children = split
        P = np.vstack([P, x[None, :]])
        T, R, badv, hopeless = _replace(P, T, R, badv, hopeless, star, np.where(children < 0, len(P) - 1, children))
        added += 1
    bad1 = _badness(P, T)
    d1 = quality.dihedral_angles(P, T)
    report = RepairReport(
        bad_before=int((bad0 > 0).sum()),
        bad_after=int((bad1 > 0).sum()),
        nodes_added=added,
        nodes_moved=moved,
        budget_exhausted=bool(budget.runs <= 0 and np.any((badv > 0) & ~hopeless)),
        min_dihedral_before=float(d0.min()),
        min_dihedral_after=float(d1.min()),
        max_dihedral_before=float(d0.max()),
        max_dihedral_after=float(d1.max()),
        flips=flips,
    )
    log.info(
        "mesh repair: %d poor tets -> %d, %d nodes added, %d moves, %d flips, dihedral %.2f..%.2f -> %.2f..%.2f deg",
        report.bad_before,
        report.bad_after,
        added,
        moved,
        flips,
        report.min_dihedral_before,
        report.max_dihedral_before,
        report.min_dihedral_after,
        report.max_dihedral_after,
    )
    return P, T, R, report
