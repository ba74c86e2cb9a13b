"""One conforming arrangement of structures that touch, overlap or leave their container.

Clinical contours touch: the bladder sits on the prostate's base, the rectum on its posterior wall, a
urethra runs out of the gland at the apex.  Two closed surfaces that touch cannot be meshed as two
separate surfaces (the mesher sees facets that intersect or coincide).  Instead, each surface is cut
along its intersection curves with the others, every piece is labelled with the regions on its two
sides, and the pieces whose two sides are different regions are the *interface patches*: one set of
triangles per piece, shared by the region on each side, so the volume mesh is conforming across it.

The regions follow the scene: a point belongs to the first structure (in scene order) that contains it,
except that a structure ``inside`` another takes precedence over its container (it is a hole of it)
and, with ``leaves = "clip"``, counts only where its container contains it too (cut at the capsule);
with ``leaves = "extend"`` it goes on as its own region outside the container.  Everything else is
the box (region 0).

How: each surface is split by the surfaces that cross it with manifold3d booleans, one per subset of
those surfaces (``S_k & S_i & ... - S_j - ...``); manifold3d tracks each output triangle's input
mesh (``run_original_id``), so the triangles that lie on ``S_k`` are known, outward-oriented.  The
pieces' vertices are welded along the cut curves (``tol.arrangement_weld``), and each region's
boundary is checked to be a closed, consistently oriented surface before anything is meshed.
Why hand-written: manifold3d computes booleans of solids, not the labelled arrangement of their
surfaces; gmsh meshes a complex of shared patches but does not build one from overlapping solids.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.geometry import surfcheck
from brachyprep.runtime.errors import MeshingError
from brachyprep.runtime.tolerances import tol

__all__ = ["Patch", "Arrangement", "arrange", "region_rule", "from_mesh", "structure_surfaces"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Patch:
    """Triangles (t, 3) into the arrangement's points, on structure ``origin``'s surface, oriented from
    region ``inner`` (behind, inside the origin surface) to region ``outer`` (in front)."""

    origin: str
    inner: int
    outer: int
    tris: np.ndarray


@dataclass(frozen=True)
class Arrangement:
    """points : (n, 3) float64, mm, scene frame.  region_names[0] is "box"."""

    points: np.ndarray
    patches: tuple[Patch, ...]
    region_names: tuple[str, ...]
    #: (n,) bool: points put back on cut edges (:func:`_restore_dropped`); with the curve points, what
    #: :func:`clean` may mend around
    restored: np.ndarray | None = None

    def region_volumes(self) -> np.ndarray:
        """Each region's enclosed volume (mm^3) from its patches (the box's is negative: it lies outside them)."""
        out = np.zeros(len(self.region_names))
        for p in self.patches:
            v = surfcheck.volume(self.points, p.tris)
            out[p.inner] += v
            out[p.outer] -= v
        return out

    def volumes(self, region: int) -> tuple[list[list[list[int]]], list[list[int]]]:
        """The pieces of ``region`` (a structure of several bodies has several): each a list of closed
        shells as lists of patch indices, its outer shell first, then the shells of its holes; and the hole
        shells inside no outer shell (the box's, whose outer shell is the box faces)."""
        ids = [i for i, p in enumerate(self.patches) if region in (p.inner, p.outer)]
        if not ids:
            return [], []
        # each patch is edge-connected (arrange splits them), so a patch lies on one shell
        tris = np.concatenate([self.patches[i].tris for i in ids])
        owner = np.concatenate([np.full(len(self.patches[i].tris), k) for k, i in enumerate(ids)])
        comp = _components(tris)
        shells: dict[int, set[int]] = {}
        for c, k in zip(comp, owner):
            shells.setdefault(int(c), set()).add(int(ids[k]))
        outer, holes = [], []
        for members in shells.values():
            t = np.concatenate(
                [
                    self.patches[i].tris if self.patches[i].inner == region else self.patches[i].tris[:, ::-1]
                    for i in members
                ]
            )
            vol = surfcheck.volume(self.points, t)  # > 0: the region lies inside this shell
            (outer if vol > 0 else holes).append((abs(vol), sorted(members), t))
        pieces = [[o[1]] for o in sorted(outer, key=lambda o: o[0])]
        orphans = []
        for _, members, t in holes:
            probe = self.points[t[0]].mean(axis=0, keepdims=True)
            # the smallest outer shell that contains the hole
            for (_, _, ot), piece in zip(sorted(outer, key=lambda o: o[0]), pieces):
                if surfcheck.clearance_inside(probe, self.points, ot)[0] > 0:
                    piece.append(members)
                    break
            else:
                orphans.append(members)
        return pieces, orphans


def from_mesh(
    points: np.ndarray, tris: np.ndarray, inner: np.ndarray, outer: np.ndarray, region_names: Sequence[str]
) -> tuple[Arrangement, np.ndarray]:
    """The arrangement a volume mesh's region boundaries form (after MMG remeshed it), and its box faces.

    tris (f, 3), inner (f,), outer (f,): :func:`brachyprep.pipeline.adapters.mmgio.boundary_faces` (outer -1:
    the box's faces).  One patch per edge-connected piece of each pair of regions, named after its inner
    region; returns (arrangement, the box's face triangles)."""
    patches = []
    on = outer >= 0
    for a, b in sorted(set(zip(outer[on].tolist(), inner[on].tolist()))):
        t = tris[on & (outer == a) & (inner == b)]
        comp = _components(t)
        for c in np.unique(comp):
            patches.append(Patch(tris=t[comp == c], inner=b, outer=a, origin=region_names[b]))
    return Arrangement(points=points, patches=tuple(patches), region_names=tuple(region_names)), tris[~on]


def structure_surfaces(arr: Arrangement, inside: dict[str, str]) -> dict[str, list[int]]:
    """Per structure, the patches that bound it together with what lies inside it (a urethra inside the
    prostate is part of the prostate's solid, so the prostate's surface is its capsule, not the urethra's
    wall): the patches between that solid and everything else, a touching neighbour's contact patch included."""
    names = arr.region_names
    out = {}
    for r, n in enumerate(names[1:], start=1):
        solid = {r} | {names.index(m) for m, c in inside.items() if c == n and m in names}
        out[n] = [i for i, p in enumerate(arr.patches) if (p.inner in solid) != (p.outer in solid)]
    return out


def region_rule(order: Sequence[str], inside: dict[str, str], leaves: dict[str, str]):
    """The region id (0 box, 1 + index in ``order``) of a point contained by the structures ``members``."""
    pos = {n: i for i, n in enumerate(order)}

    def key(n: str) -> float:  # an inside structure comes just before its container
        c = inside.get(n)
        return pos[c] - 0.5 + 0.01 * pos[n] / max(len(order), 1) if c in pos else float(pos[n])

    precedence = sorted(order, key=key)

    def rule(members: frozenset[str]) -> int:
        for n in precedence:
            if n in members:
                c = inside.get(n)
                if c is None or c not in pos or leaves.get(n, "extend") == "extend" or c in members:
                    return 1 + pos[n]
        return 0

    return rule


def _components(tris: np.ndarray) -> np.ndarray:
    """Edge-connected components of a triangle set: (t,) labels."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = len(tris)
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(t), 3)
    _, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    same = inv[order][1:] == inv[order][:-1]
    a, b = owner[order][:-1][same], owner[order][1:][same]
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(t, t))
    return connected_components(g, directed=False)[1]


def _pieces(man, origin_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The triangles of a manifold3d result that come from input ``origin_id``: (vertices, faces)."""
    g = man.to_mesh64()
    verts = np.asarray(g.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(g.tri_verts, dtype=np.int64).reshape(-1, 3)
    run = np.asarray(g.run_index, dtype=np.int64) // 3
    ids = np.asarray(g.run_original_id, dtype=np.int64)
    keep = np.zeros(len(faces), bool)
    for k, oid in enumerate(ids):
        if oid == origin_id:
            keep[run[k] : run[k + 1]] = True
    return verts, faces[keep]


def _weld(points: np.ndarray) -> np.ndarray:
    """Index of each point's representative after merging points within ``tol.arrangement_weld``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(tol.arrangement_weld, output_type="ndarray")
    n = len(points)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def arrange(
    surfaces: Sequence[tuple[str, np.ndarray, np.ndarray]],
    inside: dict[str, str],
    leaves: dict[str, str] | None = None,
) -> Arrangement:
    """The interface patches of closed outward surfaces ``(name, vertices (n, 3) mm, faces (m, 3))``
    in scene order (see the module docstring for the regions)."""
    leaves = leaves or {}
    order = [n for n, _, _ in surfaces]
    rule = region_rule(order, inside, leaves)
    mans = [surfcheck.to_manifold(v, f).as_original() for _, v, f in surfaces]
    oid = [m.original_id() for m in mans]
    n = len(surfaces)
    # Which surfaces cross which, and which contain which whole.
    crosses = [[False] * n for _ in range(n)]
    contains = [[False] * n for _ in range(n)]  # contains[j][k]: S_k lies inside S_j
    for k, j in itertools.combinations(range(n), 2):
        both = mans[k] ^ mans[j]
        if both.is_empty():
            continue
        pk, pj = len(_pieces(both, oid[k])[1]), len(_pieces(both, oid[j])[1])
        if pk and pj:
            crosses[k][j] = crosses[j][k] = True
        elif pk:  # all of S_k's surface inside S_j
            contains[j][k] = True
        elif pj:
            contains[k][j] = True
    verts, tris, labels = [], [], []
    offset = 0
    for k, (name, _, _) in enumerate(surfaces):
        cut = [j for j in range(n) if crosses[k][j]]
        whole = frozenset(order[j] for j in range(n) if contains[j][k])
        for r in range(len(cut) + 1):
            for ins in itertools.combinations(cut, r):
                out = [j for j in cut if j not in ins]
                man = mans[k]
                for j in ins:
                    man = man ^ mans[j]
                for j in out:
                    man = man - mans[j]
                if man.is_empty():
                    continue
                v, f = _pieces(man, oid[k])
                if not len(f):
                    continue
                members = whole | {order[j] for j in ins}
                a, b = rule(members | {name}), rule(members)
                if a == b:  # the same region on both sides: not an interface
                    continue
                verts.append(v)
                tris.append(f + offset)
                labels.append(np.tile([k, a, b], (len(f), 1)))
                offset += len(v)
    if not tris:
        raise MeshingError("the structures' arrangement has no interface (every surface lies inside another)")
    rep = _weld(np.concatenate(verts))
    used, inv = np.unique(rep, return_inverse=True)
    allv = np.concatenate(verts)
    points = np.zeros((len(used), 3))
    points[inv] = allv  # any member of a welded cluster (they lie within the weld tolerance)
    T = inv[np.concatenate(tris)]
    L = np.concatenate(labels)
    ok = (T[:, 0] != T[:, 1]) & (T[:, 1] != T[:, 2]) & (T[:, 2] != T[:, 0])
    T, L = T[ok], L[ok]
    n_cut = len(points)
    points, T, L = _restore_dropped(points, T, L, np.concatenate([v for _, v, _ in surfaces]))
    restored = np.arange(len(points)) >= n_cut
    patches = []
    for k, a, b in sorted({tuple(x) for x in L.tolist()}):
        sel = T[np.all(L == (k, a, b), axis=1)]
        comp = _components(sel)  # one patch per connected piece: a structure may have several bodies
        for c in np.unique(comp):
            patches.append(Patch(origin=order[k], inner=int(a), outer=int(b), tris=sel[comp == c]))
    arr = Arrangement(points=points, patches=tuple(patches), region_names=("box", *order), restored=restored)
    _check(arr)
    log.info(
        "arrangement: %d patches, %d triangles, %d welded points over %s",
        len(patches),
        len(T),
        len(points),
        ", ".join(order),
    )
    return arr


def _restore_dropped(
    points: np.ndarray, tris: np.ndarray, labels: np.ndarray, tiled: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Put back the tiled vertices a boolean dropped.

    manifold3d's clean-up after a boolean removes vertices that lie on a straight line between two others
    (a straight urethra's contour nodes, plane above plane), leaving 60 mm needles across the tiled
    triangles.  Each tiled vertex that lies on an edge of the arrangement (within ``tol.arrangement_weld``)
    splits that edge in every triangle around it, so all patches stay consistent; the needle fans this
    leaves are flipped back into shape by :func:`clean`.
    """
    from scipy.spatial import cKDTree

    have = cKDTree(points)
    d, _ = have.query(tiled)
    cand = tiled[d > tol.arrangement_weld]
    if not len(cand):
        return points, tris, labels
    cand = np.unique(cand, axis=0)
    P = list(map(tuple, points))
    T = [list(map(int, t)) for t in tris]
    Lb = list(map(tuple, labels.tolist()))
    for c in cand:
        tri = np.array(T)
        a = np.asarray(P)[tri]  # (t, 3, 3)
        best = None
        for k in range(3):
            p0, p1 = a[:, k], a[:, (k + 1) % 3]
            e = p1 - p0
            s = np.clip(np.einsum("ij,ij->i", c - p0, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300), 0, 1)
            dist = np.linalg.norm(p0 + s[:, None] * e - c, axis=1)
            inner = (s > 1e-9) & (s < 1 - 1e-9) & (dist <= tol.arrangement_weld)
            if inner.any():
                j = int(np.nonzero(inner)[0][0])
                best = (T[j][k], T[j][(k + 1) % 3])
                break
        if best is None:
            continue
        u, v = best
        ci = len(P)
        P.append(tuple(c))
        new_t, new_l = [], []
        for t, lb in zip(T, Lb):
            if u in t and v in t:
                i = t.index(u)
                if t[(i + 1) % 3] == v:
                    w = t[(i + 2) % 3]
                    new_t += [[u, ci, w], [ci, v, w]]
                else:  # the edge runs v -> u in this triangle
                    w = t[(i + 1) % 3]
                    new_t += [[u, w, ci], [ci, w, v]]
                new_l += [lb, lb]
            else:
                new_t.append(t)
                new_l.append(lb)
        T, Lb = new_t, new_l
    return np.asarray(P), np.asarray(T, np.int64), np.asarray(Lb, np.int64)


def _check(arr: Arrangement) -> None:
    """Every region's boundary must be closed and consistently oriented (each directed edge once, its
    reverse once); the box's structure side is checked the same way."""
    for r, name in enumerate(arr.region_names):
        parts = [p.tris if p.inner == r else p.tris[:, ::-1] for p in arr.patches if r in (p.inner, p.outer)]
        if not parts:
            continue
        t = np.concatenate(parts)
        d = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        fwd = {tuple(e) for e in d.tolist()}
        bad = [e for e in fwd if (e[1], e[0]) not in fwd]
        dup = len(fwd) != len(d)
        if bad or dup:
            if bad:
                e = bad[0]
            else:  # where a directed edge is used twice (two patches pinch along it)
                uniq, counts = np.unique(d, axis=0, return_counts=True)
                e = uniq[np.argmax(counts)]
            mid = 0.5 * (arr.points[e[0]] + arr.points[e[1]])
            raise MeshingError(
                f"the shared interfaces around '{name}' do not close ({len(bad)} open edges"
                f"{', repeated edges' if dup else ''}; near ({mid[0]:.1f}, {mid[1]:.1f}, {mid[2]:.1f}) mm, "
                "scene frame)",
                hint="check the contours there (brachyprep build --until tile writes the surfaces)",
            )


def _min_angles(p: np.ndarray) -> np.ndarray:
    """Smallest corner angle (degrees) of triangles p (t, 3, 3)."""
    out = []
    for i in range(3):
        a, b = p[:, (i + 1) % 3] - p[:, i], p[:, (i + 2) % 3] - p[:, i]
        c = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return np.min(out, axis=0)


def _normal(p: np.ndarray) -> np.ndarray:
    n = np.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)


def clean(
    arr: Arrangement,
    sizes: Sequence[float] | None = None,
    min_angle: float | None = None,
    max_move: float | None = None,
) -> tuple[Arrangement, dict]:
    """Remove the slivers the cuts leave along the curves where patches meet.

    A cut curve crosses the tiled triangles wherever it happens to: next to a tiled vertex it leaves
    triangles with corner angles under 1 degree, and the volume mesher can put only slivers on them.
    Each triangle whose smallest angle is below ``min_angle`` (default ``tol.arrangement_min_angle``)
    is mended by, in turn: flipping an edge inside one patch where the two triangles are nearly coplanar;
    collapsing an edge whose end is not on a curve into its other end (the tiled vertex moves onto the
    curve, by at most ``max_move`` mm, default ``tol.arrangement_max_move``, and no triangle around it
    folds); collapsing a short curve edge along its curve.  Curve junctions never move, and patches
    keep their labels, so every region's boundary stays closed (checked again).  No operation may
    change a region's volume by more than ``tol.arrangement_swept`` x its star's area x its move, nor all
    of them together by more than ``tol.arrangement_volume_pct`` of the region's volume.
    Why hand-written: the mesh libraries' remeshers (gmsh's discrete reparametrisation, MMG) redo whole
    surfaces; here the tiled triangles away from the cuts (their nodes are the culled contour nodes) stay.
    The cut curves are also coarsened where they come shorter than ``tol.arrangement_short`` times the
    element size of the regions around them (``sizes[region]``, mm): the intersection of two tilings has a
    point wherever it crosses a tiled edge, 0.1 mm apart in places, and a 0.1 mm curve edge between 7 mm
    elements has no well-shaped tets around it.
    Returns the cleaned arrangement and a report (moves, flips, smallest angle before / after).
    """
    min_angle = tol.arrangement_min_angle if min_angle is None else min_angle
    max_move = tol.arrangement_max_move if max_move is None else max_move
    P = arr.points.copy()
    tris = [list(map(int, t)) for p in arr.patches for t in p.tris]
    label = [k for k, p in enumerate(arr.patches) for _ in range(len(p.tris))]
    alive = [True] * len(tris)
    star: dict[int, set[int]] = {}
    for i, t in enumerate(tris):
        for v in t:
            star.setdefault(v, set()).add(i)

    def edge_tris(a: int, b: int) -> list[int]:
        return [i for i in star[a] & star[b] if alive[i]]

    def curve_degree(v: int) -> int:
        nb = {u for i in star[v] if alive[i] for u in tris[i] if u != v}
        return sum(len(edge_tris(v, u)) > 2 for u in nb)

    patch_size = [min(sizes[p.inner], sizes[p.outer]) if sizes is not None else np.inf for p in arr.patches]

    def short_edge(a: int, b: int) -> bool:
        around = edge_tris(a, b)
        near = [j for v in (a, b) for j in star[v] if alive[j]]
        h = min(patch_size[label[j]] for j in near) if near else np.inf
        return len(around) > 2 and np.linalg.norm(P[a] - P[b]) < tol.arrangement_short * h

    before = float(_min_angles(P[np.array(tris)]).min())
    flips = collapses = curve_collapses = 0

    budget = tol.arrangement_volume_pct / 100.0 * np.abs(arr.region_volumes())
    drift = np.zeros(len(arr.region_names))

    def accept(old_t: list, old_l: list, new_t: list, new_l: list, bound: float) -> bool:
        """Whether turning triangles old_t into new_t changes no region's volume by more than ``bound`` (mm^3)
        and keeps every region within its budget over the whole mending (then it is booked)."""
        change = np.zeros(len(arr.region_names))
        for ts, ls, sign in ((old_t, old_l, -1.0), (new_t, new_l, 1.0)):
            for t, k in zip(ts, ls):
                d = sign * float(np.linalg.det(P[np.array(t)])) / 6.0
                change[arr.patches[k].inner] += d
                change[arr.patches[k].outer] -= d
        if np.abs(change).max() > bound or np.any(np.abs(drift + change) > budget):
            return False
        drift[:] += change
        return True

    def try_flip(i: int) -> bool:
        nonlocal flips
        t = tris[i]
        for k in range(3):
            a, b, c = t[k], t[(k + 1) % 3], t[(k + 2) % 3]
            other = [j for j in edge_tris(a, b) if j != i]
            if len(other) != 1 or label[other[0]] != label[i]:
                continue
            j = other[0]
            d = next(v for v in tris[j] if v not in (a, b))
            if edge_tris(c, d):
                continue
            old = P[np.array([[a, b, c], [b, a, d]])]
            new = P[np.array([[c, a, d], [d, b, c]])]
            n_old, n_new = _normal(old), _normal(new)
            if np.degrees(np.arccos(np.clip(n_old[0] @ n_old[1], -1, 1))) > tol.arrangement_flip_angle:
                continue
            if np.min(n_new @ n_old.mean(axis=0)) <= 0 or _min_angles(new).min() <= _min_angles(old).min():
                continue
            area = 0.5 * float(np.linalg.norm(np.cross(old[:, 1] - old[:, 0], old[:, 2] - old[:, 0]), axis=1).sum())
            if not accept(
                [[a, b, c], [b, a, d]],
                [label[i]] * 2,
                [[c, a, d], [d, b, c]],
                [label[i]] * 2,
                tol.arrangement_swept * area * np.sqrt(area),
            ):
                continue
            for v in (a, b):
                star[v].discard(i if v == b else j)
            tris[i], tris[j] = [c, a, d], [d, b, c]
            star[a].discard(j)
            star[b].discard(i)
            star[c].add(j)
            star[d].add(i)
            star[a].add(i)
            star[b].add(j)
            flips += 1
            return True
        return False

    def try_collapse(i: int, only_short: bool = False) -> bool:
        nonlocal collapses, curve_collapses
        t = tris[i]
        edges = sorted(((t[k], t[(k + 1) % 3]) for k in range(3)), key=lambda e: np.linalg.norm(P[e[0]] - P[e[1]]))
        if only_short:
            edges = [e for e in edges if short_edge(*e)]
        for a, b in edges:
            for v, w in ((a, b), (b, a)):
                on_curve = len(edge_tris(v, w)) > 2
                deg = curve_degree(v)
                if deg and not (on_curve and deg == 2):
                    continue  # a curve vertex moves only along its curve, and a junction never
                if np.linalg.norm(P[v] - P[w]) > max_move:
                    continue
                around = [j for j in star[v] if alive[j]]
                gone = set(edge_tris(v, w))
                kept = [j for j in around if j not in gone]
                # link condition: v and w share no neighbour beyond the triangles on edge vw
                nv = {u for j in around for u in tris[j]} - {v, w}
                nw = {u for j in star[w] if alive[j] for u in tris[j]} - {v, w}
                third = {u for j in gone for u in tris[j]} - {v, w}
                if (nv & nw) - third:
                    continue
                old = P[np.array([tris[j] for j in kept])] if kept else np.zeros((0, 3, 3))
                new_t = [[w if u == v else u for u in tris[j]] for j in kept]
                new = P[np.array(new_t)] if kept else np.zeros((0, 3, 3))
                worst_before = min(
                    _min_angles(old).min() if len(kept) else 180.0, _min_angles(P[np.array(tris[i])][None])[0]
                )
                if len(kept) and (
                    np.min(np.einsum("ij,ij->i", _normal(old), _normal(new))) < np.cos(np.radians(tol.arrangement_fold))
                    or _min_angles(new).min() < min(worst_before + (0.0 if only_short else 1e-9), min_angle)
                ):
                    continue
                area = 0.5 * sum(float(np.linalg.norm(np.cross(*(P[tris[j][1:]] - P[tris[j][0]])))) for j in around)
                if not accept(
                    [tris[j] for j in around],
                    [label[j] for j in around],
                    new_t,
                    [label[j] for j in kept],
                    tol.arrangement_swept * area * np.linalg.norm(P[v] - P[w]),
                ):
                    continue
                for j in gone:
                    alive[j] = False
                for j, nt in zip(kept, new_t):
                    tris[j] = nt
                    star[w].add(j)
                star[v] = set()
                if on_curve:
                    curve_collapses += 1
                else:
                    collapses += 1
                return True
        return False

    # only the triangles the cuts made are mended: those with a vertex on a cut curve or put back on a cut edge
    # (the tiled ones stay as tiled)
    mendable = {v for v in star if curve_degree(v)} | (
        set(np.nonzero(arr.restored)[0].tolist()) if arr.restored is not None else set()
    )
    for _ in range(tol.arrangement_passes):
        changed = False
        if sizes is not None:
            for i in range(len(tris)):
                if alive[i]:
                    changed |= try_collapse(i, only_short=True)
        live = [i for i in range(len(tris)) if alive[i]]
        ang = _min_angles(P[np.array([tris[i] for i in live])])
        for i in [live[k] for k in np.argsort(ang) if ang[k] < min_angle and mendable & set(tris[live[k]])]:
            if not alive[i] or _min_angles(P[np.array(tris[i])][None])[0] >= min_angle:
                continue
            changed |= try_flip(i) or try_collapse(i)
        if not changed:
            break
    keep = [i for i in range(len(tris)) if alive[i]]
    T = np.array([tris[i] for i in keep], np.int64)
    L = np.array([label[i] for i in keep])
    used, inv = np.unique(T, return_inverse=True)
    T = inv.reshape(T.shape)
    patches = tuple(Patch(p.origin, p.inner, p.outer, T[L == k]) for k, p in enumerate(arr.patches) if np.any(L == k))
    out = Arrangement(
        points=P[used],
        patches=patches,
        region_names=arr.region_names,
        restored=None if arr.restored is None else arr.restored[used],
    )
    _check(out)
    after = float(_min_angles(out.points[T]).min())
    rep = {
        "min_angle_before_deg": before,
        "min_angle_after_deg": after,
        "flips": flips,
        "collapses": collapses,
        "curve_collapses": curve_collapses,
        "triangles_below": int(np.sum(_min_angles(out.points[T]) < min_angle)),
    }
    log.info("arrangement: slivers mended (%s)", rep)
    return out, rep


def _closest(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest points (k, 3) on a triangle surface and the outward unit normals (k, 3) of the triangles
    they lie on (VTK cell locator)."""
    import pyvista as pv
    import vtk

    surf = pv.PolyData(np.asarray(vertices, float), np.c_[np.full(len(faces), 3), np.asarray(faces)].ravel())
    loc = vtk.vtkStaticCellLocator()
    loc.SetDataSet(surf)
    loc.BuildLocator()
    tri_n = _normal(np.asarray(vertices, float)[np.asarray(faces)])
    out, nrm = np.empty_like(points), np.empty_like(points)
    cp, cell, sub, d2 = [0.0, 0.0, 0.0], vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
    for k, p in enumerate(points):
        loc.FindClosestPoint(p.tolist(), cp, cell, sub, d2)
        out[k], nrm[k] = cp, tri_n[int(cell)]
    return out, nrm


def close_wedges(
    surfaces: Sequence[tuple[str, np.ndarray, np.ndarray]],
    inside: dict[str, str],
    reach: dict[str, float],
    cross: float | None = None,
) -> tuple[list[tuple[str, np.ndarray, np.ndarray]], dict]:
    """Move the vertices that make thin wedges or films across the surface they nearly touch.

    Where a bladder rests on the prostate, the two tiled surfaces run within a fraction of a millimetre of
    each other around the contact (gmsh then finds overlapping facets) or part at a grazing angle (a wedge
    of tissue a few degrees wide, every tet in it that flat).  For each pair of structures that touch or
    overlap (not a nested pair, nor a nested structure wholly inside its container), every vertex of either
    that lies outside the other within ``min(reach)`` mm of its surface is moved across it, to ``cross`` mm
    (default ``tol.arrangement_cross``) beyond its closest point: the contact patch grows by that band, and
    the scene's precedence decides which region the overlap becomes.  A nested structure's vertices that
    graze its container (see the first loop) are pulled inside it instead.  Returns the new surfaces and,
    per structure, the vertices moved and the largest move (mm).
    """
    cross = tol.arrangement_cross if cross is None else cross
    out = [(n, np.asarray(v, float).copy(), np.asarray(f)) for n, v, f in surfaces]
    idx = {n: i for i, (n, _, _) in enumerate(out)}
    mans = [surfcheck.to_manifold(v, f) for _, v, f in out]
    report: dict[str, dict] = {}

    def wholly_in(n: str) -> bool:
        v_, (ov_, of_) = out[idx[n]][1], out[idx[inside[n]]][1:]
        return bool(surfcheck.clearance_inside(v_, ov_, of_).min() > 0.0)

    for inner, outer in inside.items():
        # A nested structure's vertices that graze its container's surface (out of it by less than
        # tol.arrangement_graze, or inside it by less than tol.min_structure_gap: a urethra drawn against
        # the capsule, or running along it in a small gland) are pulled in to tol.min_structure_gap: a layer
        # or contact that thin has no tets of its own on either side (a 0.1-0.3 mm film of prostate between
        # a small gland's urethra and its capsule was 96 tets of 1-5 deg).  Vertices further out (a urethra
        # that leaves the gland) stay: the two surfaces then cross steeply.
        if inner not in idx or outer not in idx:
            continue
        v, (ov, of) = out[idx[inner]][1], out[idx[outer]][1:]
        d = surfcheck.clearance_inside(v, ov, of)  # > 0 inside the container
        near = (d > -tol.arrangement_graze) & (d < tol.min_structure_gap)
        if not near.any():
            continue
        cp, nrm = _closest(v[near], ov, of)
        new = cp - tol.min_structure_gap * nrm
        moved = np.linalg.norm(new - v[near], axis=1)
        v[near] = new
        mans[idx[inner]] = surfcheck.to_manifold(v, out[idx[inner]][2])
        report[inner] = {"vertices_moved": int(near.sum()), "max_move_mm": float(moved.max())}
        log.info(
            "arrangement: %d vertices of '%s' pulled inside '%s' (up to %.2f mm)", near.sum(), inner, outer, moved.max()
        )
    for a, b in itertools.combinations([n for n, _, _ in out], 2):
        if inside.get(b) == a or inside.get(a) == b:
            continue
        if any(n in inside and inside[n] in idx and wholly_in(n) for n in (a, b)):
            # a nested structure wholly inside its container meets the others through it: moving its vertices
            # too (a urethra near a bladder that touches the gland's base) cut 0.01-mm slivers out of the
            # container's contact patch (a generated touching bladder did not mesh)
            continue
        ma, mb = mans[idx[a]], mans[idx[b]]
        if (ma ^ mb).volume() <= tol.overlap_volume and ma.min_gap(mb, tol.gap_search) > tol.touch_gap:
            continue
        for mover, other in ((a, b), (b, a)):
            v, (ov, of) = out[idx[mover]][1], out[idx[other]][1:]
            d = -surfcheck.clearance_inside(v, ov, of)  # > 0 outside `other`
            # vertices on the other's surface count too: where the tile stage cut one structure away from the
            # other, the cut face is the other's faces, and two solids that only share faces have no overlap
            # to cut along (generated touching bladder, seed 105: no arrangement closed)
            near = (d > -tol.arrangement_weld) & (d < min(reach[mover], reach[other]))
            if not near.any():
                continue
            cp, nrm = _closest(v[near], ov, of)
            step = cp - v[near]
            length = np.linalg.norm(step, axis=1, keepdims=True)
            step = np.where(length > tol.arrangement_weld, step / np.maximum(length, 1e-300), -nrm)
            new = cp + cross * step
            moved = np.linalg.norm(new - v[near], axis=1)
            v[near] = new
            mans[idx[mover]] = surfcheck.to_manifold(v, out[idx[mover]][2])
            r = report.setdefault(mover, {"vertices_moved": 0, "max_move_mm": 0.0})
            r["vertices_moved"] += int(near.sum())
            r["max_move_mm"] = max(r["max_move_mm"], float(moved.max()))
            log.info(
                "arrangement: %d vertices of '%s' moved into '%s' (up to %.2f mm)",
                near.sum(),
                mover,
                other,
                moved.max(),
            )
    return out, report
