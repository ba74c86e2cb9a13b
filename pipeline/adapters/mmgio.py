"""The MMG adapter (mmgpy): isotropic, graded remeshing of a multi-region tet mesh, interfaces kept.

Why MMG: contour-tiled surfaces are anisotropic (nodes 0.5-2 mm apart along a contour, 2-5 mm across
slices) and a thin gap between two structures needs triangles as small as the gap on both of its
sides, or every tet spanning it is a sliver; gmsh keeps the surfaces it is given, and its own
surface remesher works one closed surface at a time (it cannot keep the rim where three shared
patches meet).  MMG3D remeshes the surfaces and the volume together from a size map, keeps each
tet's region reference, treats every face between two references as an interface (rims and all),
and bounds how far the new surfaces leave the old ones (``hausd``, mm).  Benchmarked against gmsh
run bare and the per-structure gmsh remesher in ``benchmarks/results_adapt.md``.

The size map (:func:`size_map`): each node's target edge length is the smallest element size of
the structures around it (the box's nodes keep the graded length the first mesh gave them), and
at most ``gap_factor`` times the distance to the nearest node of a surface it does not share a
patch with (a 1.3 mm gap between the PTV and the rectum gets ~1.3 mm triangles on both sides),
but not below ``min_size``; MMG grades it by ``hgrad``.

MMG is a C library: a crash would end the build, so :func:`adapt_isolated` runs it in a forked
child (as gmsh is run) and a crash or an MMG failure is a :class:`MeshingError` the mesh stage
answers by keeping the mesh it had.  mmgpy is imported here only, and only when called.

Units: mm.  points (n, 3) float64, scene frame; tets (k, 4) int64; region (k,) int, 0 = box.
"""

from __future__ import annotations

import logging

import numpy as np

from brachyprep.pipeline.geometry import surfcheck
from brachyprep.runtime.errors import MeshingError
from brachyprep.runtime.geometry import EDGES, right_handed

__all__ = ["boundary_faces", "size_map", "adapt", "adapt_isolated", "project_back", "restore_volumes"]

log = logging.getLogger(__name__)

#: The MMG reference of the box's outer faces (an interface's is :func:`pair_ref` of its two regions).
BOX_FACE_REF = 1_000_000
#: The gap at a surface node is found among this many nearest surface nodes (beyond them the gap is wider than
#: the surface's own node spacing, which then sizes it anyway); one bit per kind of interface patch.
GAP_NEIGHBOURS = 64
MAX_PATCH_KINDS = 62


def pair_ref(inner: np.ndarray, outer: np.ndarray) -> np.ndarray:
    """One positive integer per (inner, outer) pair of regions (fewer than 100 regions), the kind of an interface
    patch: the MMG triangle reference, decoded by ``divmod(ref - 1, 100) = (outer, inner)``."""
    return 1 + 100 * np.asarray(outer) + np.asarray(inner)


def boundary_faces(tets: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The faces on the box and between two regions, each once, oriented outward from the higher region
    (tets right-handed): (f, 3) triangles, (f,) the region inside, (f,) the region outside (-1: the box's
    outer faces)."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    reg = np.tile(np.asarray(region), 4)
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    hi = np.full(len(cnt), -1)
    lo = np.full(len(cnt), np.iinfo(np.int64).max)
    np.maximum.at(hi, inv, reg)
    np.minimum.at(lo, inv, reg)
    keep = (cnt == 1) | (lo != hi)
    mine = np.nonzero(reg == hi[inv])[0]  # the face as the tet of the higher region has it: outward from it
    first = np.full(len(cnt), -1)
    first[inv[mine][::-1]] = mine[::-1]
    sel = np.nonzero(keep)[0]
    outer = np.where(cnt[sel] == 1, -1, lo[sel])
    return faces[first[sel]], hi[sel], outer


def size_map(
    points: np.ndarray,
    tets: np.ndarray,
    region: np.ndarray,
    sizes: np.ndarray,
    *,
    gap_factor: float,
    min_size: float,
) -> np.ndarray:
    """(n,) target edge length per node, mm (see module docstring).  sizes : (regions,) element size of each
    region, the box's first (its nodes away from every structure keep the mesh's own edge lengths)."""
    from scipy.spatial import cKDTree

    n = len(points)
    h = np.full(n, np.inf)
    struct = region > 0
    np.minimum.at(h, tets[struct].ravel(), np.repeat(np.asarray(sizes, float)[region[struct]], 4))
    L = np.linalg.norm(points[tets[:, EDGES[:, 1]]] - points[tets[:, EDGES[:, 0]]], axis=2)  # (k, 6)
    total = np.zeros(n)
    count = np.zeros(n)
    for j, (a, b) in enumerate(EDGES):
        for v in (a, b):
            np.add.at(total, tets[:, v], L[:, j])
            np.add.at(count, tets[:, v], 1.0)
    box_only = ~np.isfinite(h)
    h[box_only] = total[box_only] / np.maximum(count[box_only], 1.0)
    if gap_factor > 0:
        tris, inner, outer = boundary_faces(tets, region)
        on = outer >= 0  # interfaces only: the box's faces are kept box.min_clearance away
        tris, pair = tris[on], pair_ref(inner[on], outer[on])
        kinds, code = np.unique(pair, return_inverse=True)
        if len(kinds) <= MAX_PATCH_KINDS:  # the scenes have a handful
            bits = np.zeros(n, np.int64)
            for k in range(3):
                np.bitwise_or.at(bits, tris[:, k], np.left_shift(np.int64(1), code.astype(np.int64)))
            sv = np.unique(tris)
            kq = min(GAP_NEIGHBOURS, len(sv))
            dist, idx = cKDTree(points[sv]).query(points[sv], k=kq)
            apart = (bits[sv][:, None] & bits[sv[idx]]) == 0
            has = apart.any(axis=1)
            gap = np.where(has, dist[np.arange(len(sv)), np.argmax(apart, axis=1)], np.inf)
            h[sv] = np.minimum(h[sv], np.maximum(min_size, gap_factor * gap))
        else:
            log.info("mmg: %d kinds of interface patch: the gap sizing is skipped", len(kinds))
    return np.maximum(h, min_size)


def adapt(
    points: np.ndarray,
    tets: np.ndarray,
    region: np.ndarray,
    sizes: np.ndarray,
    *,
    hausdorff: np.ndarray,
    gradation: float,
    ridge_angle: float = 45.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MMG3D remeshing to the size map ``sizes`` (n,) mm, the regions and their interfaces kept; each interface
    within ``hausdorff`` (regions,) mm of its surface, the smaller of its two regions' (index 0, the box's, also
    bounds the box's faces).  A surface edge whose faces turn by more than ``ridge_angle`` (degrees; MMG's -ar,
    45 its default) is kept as a ridge.  Returns (points, tets right-handed, region)."""
    import mmgpy

    T, _ = right_handed(np.asarray(points, float), np.asarray(tets, np.int64), degenerate=0.0)
    tris, inner, outer = boundary_faces(T, region)
    refs = np.where(outer < 0, BOX_FACE_REF, pair_ref(inner, outer))
    try:
        m = mmgpy.MmgMesh3D()
        m.set_mesh_size(vertices=len(points), tetrahedra=len(T), triangles=len(tris))
        m.set_vertices(np.ascontiguousarray(points, float))
        m.set_tetrahedra(T.astype(np.int32), refs=(np.asarray(region) + 1).astype(np.int32))
        m.set_triangles(tris.astype(np.int32), refs=refs.astype(np.int32))
        m.set_field("metric", np.ascontiguousarray(sizes, float).reshape(-1, 1))
        hd = np.asarray(hausdorff, float)
        lo, hi = float(np.min(sizes)), float(np.max(sizes))
        local = []
        for ref in np.unique(refs[outer >= 0]).tolist():
            o, i = divmod(int(ref) - 1, 100)
            local.append(
                {"type": "triangle", "ref": int(ref), "hmin": lo, "hmax": hi, "hausd": float(min(hd[o], hd[i]))}
            )
        if local:
            m.set_local_parameters(local)
        m.remesh(verbose=-1, hausd=float(hd[0]), hgrad=float(gradation), ar=float(ridge_angle))
    except Exception as exc:  # mmgpy raises RuntimeError / ValueError with MMG's words
        raise MeshingError(f"MMG could not remesh the volume: {exc}") from None
    P = np.asarray(m.get_vertices(), float)
    T2, R2 = m.get_tetrahedra_with_refs()
    R2 = np.asarray(R2, np.int64) - 1
    if len(T2) == 0 or R2.min() < 0 or set(np.unique(R2)) != set(np.unique(region)):
        raise MeshingError("MMG returned a mesh without every region")
    T2, _ = right_handed(P, np.asarray(T2, np.int64), degenerate=0.0)
    return P, T2, R2.astype(np.int32)


def adapt_isolated(*args, **kwargs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`adapt` in a forked child (a crash inside MMG is a MeshingError, not the end of the build)."""
    from brachyprep.pipeline.adapters.gmshio import run_isolated

    return run_isolated(adapt, *args, what="remeshing with MMG", **kwargs)


def project_back(
    points: np.ndarray,
    tets: np.ndarray,
    region: np.ndarray,
    ref_points: np.ndarray,
    ref_tets: np.ndarray,
    ref_region: np.ndarray,
    candidates: int = 24,
) -> tuple[np.ndarray, np.ndarray]:
    """Move every interface node of the adapted mesh to the closest point of the same interfaces of the mesh it
    came from (the tiled surfaces, as the first mesh kept them): MMG places its nodes on a smooth reconstruction
    of the surfaces, which between contour planes bulges up to ~2 mm off the tiled facets; the tiled surface is
    what the clinician's contours define.  A node on several kinds of interface (a rim) goes to the closest of
    them.  Returns (points, (n,) distance moved, mm); the box's nodes and interior nodes do not move."""
    from scipy.spatial import cKDTree

    tris, inner, outer = boundary_faces(tets, region)
    rt, ri, ro = boundary_faces(ref_tets, ref_region)
    on, ron = outer >= 0, ro >= 0
    kind, rkind = pair_ref(inner, outer), pair_ref(ri, ro)
    out = np.asarray(points, float).copy()
    moved = np.zeros(len(points))
    best = np.full(len(points), np.inf)
    for k in np.unique(kind[on]).tolist():
        ref = ref_points[rt[ron & (rkind == k)]]  # (m, 3, 3)
        if not len(ref):
            continue
        v = np.unique(tris[on & (kind == k)])
        tree = cKDTree(ref.mean(axis=1))
        kq = min(candidates, len(ref))
        _, idx = tree.query(points[v], k=kq)
        idx = idx.reshape(len(v), kq)
        q = surfcheck.closest_points(points[v], ref[idx])
        d = np.linalg.norm(q - points[v], axis=1)
        closer = d < best[v]
        out[v[closer]] = q[closer]
        best[v[closer]] = d[closer]
    touched = np.isfinite(best)
    moved[touched] = best[touched]
    return out, moved


def restore_volumes(arr, target: np.ndarray, iterations: int | None = None):
    """Give each structure region of an arrangement (:class:`~brachyprep.pipeline.geometry.arrangement.Arrangement`)
    back the volume ``target`` (regions,) mm^3 its new chords cut off: the nodes on its own patches (those it
    is the inner region of, off every rim) move by one distance along their normals, delta = (V_target - V) /
    area, repeated ``tol.remesh_volume_iterations`` times (as a remeshed gmsh surface is corrected; a
    fraction of a millimetre).  Returns a new arrangement; the input is not changed."""
    from brachyprep.pipeline.geometry.arrangement import Arrangement
    from brachyprep.runtime.tolerances import tol

    P = np.asarray(arr.points, float).copy()
    kinds = np.zeros(len(P), np.int64)  # how many kinds of patch (region pairs) each node lies on
    seen: dict[tuple[int, int], np.ndarray] = {}
    for p in arr.patches:
        key = (p.inner, p.outer)
        seen[key] = np.union1d(seen.get(key, np.zeros(0, np.int64)), np.unique(p.tris))
    for nodes in seen.values():
        kinds[nodes] += 1
    out = Arrangement(points=P, patches=arr.patches, region_names=arr.region_names)
    for _ in range(tol.remesh_volume_iterations if iterations is None else iterations):
        vol = out.region_volumes()
        for r in range(1, len(arr.region_names)):
            tris = [p.tris for p in arr.patches if p.inner == r]
            if not tris or target[r] <= 0:
                continue
            t = np.concatenate(tris)
            vn, area = surfcheck.vertex_normals(P, t)
            nodes = np.unique(t)
            nodes = nodes[kinds[nodes] == 1]
            P[nodes] += ((target[r] - vol[r]) / max(area, 1e-300)) * vn[nodes]
    return out
