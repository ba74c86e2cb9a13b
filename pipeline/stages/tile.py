"""Stage ``tile``: closed, outward-oriented surfaces from the culled contours (thesis 3.1.4).

Per structure, between each pair of adjacent planes:

* loops are matched by overlap of their filled outlines (outer loops with outer
  loops, holes with holes);
* a one-to-one match is tiled optimally over all start offsets
  (:func:`~brachyprep.pipeline.geometry.tiling.optimal_strip`; ``tile.cost = "edge"``,
  minimum sum of squared edge lengths, by default, or ``"area"``, minimum area);
* one-to-many (and many-to-one) branching splits the single loop by a chord
  between the branches, raised to the mid-plane as a saddle, and tiles each
  part with its branch;
* a gap (image slices between two planes with no contour, or planes more than
  ``tol.gap_factor`` x the spacing apart) is tiled across like any two planes
  (``tile.gaps = "bridge"``, the default: the structure is taken to continue, with a
  warning), or both its sides are capped (``"cap"``: two pieces);
* a loop with no partner, the first and last planes (and both sides of a capped gap)
  are capped: flat, or domed half a slab beyond the plane (at most half the median
  spacing), by a constrained quality triangulation (``triangle``), with extra cap
  nodes at apex and base like the thesis.

What the tiler cannot do (many-to-many branching, an invalid result) falls back,
with the reason reported, to a level-set surface: the contours' signed distance
interpolated between planes, contoured by VTK's marching cubes and decimated to
the target edge (``tile.method = "auto"``; ``"optimal"`` raises instead,
``"levelset"`` always uses it).  Then structures are made consistent (a
structure ``inside`` another that leaves it is reported and, with
``structures.<name>.leaves = "clip"``, clipped to it; with ``"extend"``, the
default, it keeps its tiled surface; others do not overlap: overlaps are cut away
from the later structure with manifold3d and the volume reported, or raise with
``tile.overlap = "raise"``; where any two touch, overlap or leave, the surfaces as
tiled are kept too, ``SurfaceSet.unresolved``, for the mesh stage's shared
interfaces), every surface is checked
(watertight, consistent outward winding, positive volume, no self-intersection),
and its accuracy is measured by re-slicing it at every contour plane.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry import surfcheck
from brachyprep.pipeline.geometry.contours import ContourSet, Structure, by_name, distance_to_lines, stacked_volume
from brachyprep.pipeline.geometry.tiling import cap_region, optimal_strip, split_loop
from brachyprep.pipeline.stages.cull import CullResult
from brachyprep.runtime.errors import SurfaceError
from brachyprep.runtime.tolerances import tol

__all__ = [
    "TileConfig",
    "Surface",
    "SurfaceSet",
    "tile",
    "surface_files",
    "tile_structure",
    "levelset_surface",
    "configure",
    "reslice_accuracy",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TileConfig:
    method: str = "auto"  # auto | optimal | levelset
    cost: str = "edge"  # edge | area (tiling objective)
    caps: str = "dome"  # flat | dome
    gaps: str = "bridge"  # bridge | cap: planes with missing slices between them
    extra_cap_nodes: tuple[int, int] = (5, 4)  # (base, apex)
    overlap: str = "resolve"  # resolve | raise
    node_spacing: float = 5.0  # mm: the culling threshold, the spacing cap and saddle nodes aim for
    inside: tuple[tuple[str, str], ...] = ()  # (structure, container)
    leaves: tuple[tuple[str, str], ...] = ()  # (inside structure, "extend" | "clip") where it leaves its container
    levelset_spacing: float = 0.5  # mm grid of the level-set fallback


def configure(scene: Scene) -> TileConfig:
    t = scene.get("tile")
    inside = tuple((name, s["inside"]) for name, s in scene.get("structures").items() if s.get("inside"))
    return TileConfig(
        method=t["method"],
        cost=t["cost"],
        caps=t["caps"],
        gaps=t["gaps"],
        extra_cap_nodes=tuple(t["extra_cap_nodes"]),
        overlap=t["overlap"],
        node_spacing=max(float(scene.get("cull.threshold")), tol.min_cap_spacing),
        inside=inside,
        leaves=tuple(
            (name, s.get("leaves", "extend")) for name, s in scene.get("structures").items() if s.get("inside")
        ),
    )


@dataclass(frozen=True)
class Surface:
    """A closed triangle surface of one structure.

    vertices : (n, 3) float64, mm, scene frame.  For the optimal tiler the first
        ``n_contour_nodes`` are the culled contour nodes, in plane and loop order.
    faces : (m, 3) int64, counter-clockwise seen from outside (outward normals).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    method: str
    reason: str = ""
    n_contour_nodes: int = 0


@dataclass(frozen=True)
class SurfaceSet:
    surfaces: tuple[Surface, ...]
    contours: ContourSet  # culled
    accuracy: dict
    consistency: dict
    warnings: tuple[str, ...] = ()
    #: Where structures touch, overlap or leave their container: every surface as tiled, before it was
    #: clipped or cut (the mesh stage arranges these into shared interfaces); empty otherwise.
    unresolved: tuple[Surface, ...] = ()

    def surface(self, name: str) -> Surface:
        return by_name(self.surfaces, name)

    def summary(self) -> dict:
        return {"structures": self.accuracy, "consistency": self.consistency}


class _Unsupported(Exception):
    """The optimal tiler cannot handle this configuration (the message says where)."""


# ----------------------------------------------------------------------------- optimal tiling


@dataclass
class _Builder:
    vertices: list = field(default_factory=list)
    faces: list = field(default_factory=list)

    def add(self, pts: np.ndarray) -> np.ndarray:
        start = len(self.vertices)
        self.vertices.extend(np.asarray(pts, float))
        return np.arange(start, start + len(pts))

    def pos(self, ids: np.ndarray) -> np.ndarray:
        return np.array([self.vertices[i] for i in ids])


def _overlaps(lo: list, hi: list) -> list[tuple[int, int]]:
    from shapely.geometry import Polygon

    pl = [Polygon(l.points) for l in lo]
    ph = [Polygon(l.points) for l in hi]
    out = []
    for i, a in enumerate(pl):
        for j, b in enumerate(ph):
            if a.intersects(b) and a.intersection(b).area > tol.degenerate_area:
                out.append((i, j))
    return out


def _components(n_lo: int, n_hi: int, edges: list[tuple[int, int]]) -> list[tuple[list[int], list[int]]]:
    parent = list(range(n_lo + n_hi))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in edges:
        parent[find(i)] = find(n_lo + j)
    comps: dict[int, tuple[list[int], list[int]]] = {}
    for i, j in edges:
        r = find(i)
        comps.setdefault(r, ([], []))
        if i not in comps[r][0]:
            comps[r][0].append(i)
        if j not in comps[r][1]:
            comps[r][1].append(j)
    return list(comps.values())


def _strip(b: _Builder, lower: np.ndarray, upper: np.ndarray, cost: str = "edge") -> None:
    try:
        tris, _ = optimal_strip(b.pos(lower), b.pos(upper), cost)
    except ValueError as exc:
        z = b.pos(lower[:1])[0, 2]
        raise _Unsupported(f"loops at z = {z:.2f} mm: {exc}") from None
    m, n = len(lower), len(upper)
    for kind, i, j in tris:
        if kind == "p":
            b.faces.append((lower[i], lower[(i + 1) % m], upper[j]))
        else:
            b.faces.append((lower[i], upper[(j + 1) % n], upper[j]))


def _branch(
    b: _Builder,
    single: np.ndarray,
    multi: list[np.ndarray],
    single_upper: bool,
    z_mid: float,
    spacing: float,
    where: str,
    cost: str = "edge",
) -> None:
    """Tile one loop (vertex ids ``single``) against several loops on the neighbouring plane."""
    if len(multi) == 1:
        if single_upper:
            _strip(b, multi[0], single, cost)
        else:
            _strip(b, single, multi[0], cost)
        return
    cents = np.array([b.pos(ids)[:, :2].mean(axis=0) for ids in multi])
    axis = cents - cents.mean(axis=0)
    direction = np.linalg.svd(axis, full_matrices=False)[2][0] if len(multi) > 1 else np.array([1.0, 0.0])
    proj = cents @ direction
    order = np.argsort(proj)
    cut = int(np.argmax(np.diff(proj[order]))) + 1
    g0 = [multi[k] for k in order[:cut]]
    g1 = [multi[k] for k in order[cut:]]
    xy = b.pos(single)[:, :2]
    pts0 = np.concatenate([b.pos(ids)[:, :2] for ids in g0])
    pts1 = np.concatenate([b.pos(ids)[:, :2] for ids in g1])
    chord = split_loop(xy, (pts0, pts1))
    if chord is None:
        raise _Unsupported(f"{where}: no chord of the single loop separates its {len(multi)} branches")
    c1, c2 = chord
    m = len(single)
    p1, p2 = b.pos(single[[c1]])[0], b.pos(single[[c2]])[0]
    length = float(np.linalg.norm(p2[:2] - p1[:2]))
    n_mid = max(1, int(round(length / spacing)) - 1)
    t = np.linspace(0, 1, n_mid + 2)[1:-1]
    mids = p1[None, :] + t[:, None] * (p2 - p1)[None, :]
    mids[:, 2] = z_mid
    mid_ids = b.add(mids)  # from c1's side to c2's side
    arc12 = single[[(c1 + k) % m for k in range((c2 - c1) % m + 1)]]
    arc21 = single[[(c2 + k) % m for k in range((c1 - c2) % m + 1)]]
    part0 = np.concatenate([arc12, mid_ids[::-1]])  # c1 -> c2 along the loop, back along the chord
    part1 = np.concatenate([arc21, mid_ids])
    _branch(b, part0, g0, single_upper, z_mid, spacing, where, cost)
    _branch(b, part1, g1, single_upper, z_mid, spacing, where, cost)


def _lloyd_seeds(poly, n: int, rng_seed: int = 0) -> np.ndarray:
    """n well-spread interior points of a shapely polygon (k-means on a grid of interior points)."""
    if n <= 0:
        return np.zeros((0, 2))
    from shapely import contains_xy

    x0, y0, x1, y1 = poly.bounds
    step = np.sqrt(poly.area / (60.0 * n))
    gx, gy = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    pts = np.c_[gx.ravel(), gy.ravel()]
    inner = poly.buffer(-0.25 * np.sqrt(poly.area / max(n, 1)))
    if inner.is_empty:
        inner = poly
    pts = pts[contains_xy(inner, pts[:, 0], pts[:, 1])]
    if len(pts) < n:
        return pts
    rng = np.random.default_rng(rng_seed)
    centres = pts[rng.choice(len(pts), n, replace=False)]
    for _ in range(30):
        lab = np.argmin(((pts[:, None] - centres[None]) ** 2).sum(-1), axis=1)
        centres = np.array([pts[lab == k].mean(axis=0) if np.any(lab == k) else centres[k] for k in range(n)])
    return centres


def _cap(
    b: _Builder,
    loops: list[np.ndarray],
    z: float,
    normal_up: bool,
    dome_height: float,
    extra_nodes: int,
    spacing: float,
    bulge_up: bool | None = None,
) -> None:
    """Cap a planar region (outer loop ids first, then hole ids) at height z.

    The cap faces +z if ``normal_up``; a dome lifts its interior by up to
    ``dome_height`` towards ``bulge_up`` (default: the way it faces).
    """
    bulge_up = normal_up if bulge_up is None else bulge_up
    from shapely.geometry import Polygon

    xy = [b.pos(ids)[:, :2] for ids in loops]
    poly = Polygon(xy[0], [h for h in xy[1:]])
    n_fit = int(poly.area / (np.pi * (0.5 * spacing) ** 2))
    seeds = _lloyd_seeds(poly, min(extra_nodes, n_fit))
    if dome_height > 0 and len(seeds) == 0:
        from shapely.ops import polylabel

        pole = polylabel(poly, tolerance=1e-3 * np.sqrt(poly.area))  # a dome needs an interior vertex
        seeds = np.array([[pole.x, pole.y]])
    edge = max(spacing, float(np.mean(np.concatenate([np.linalg.norm(np.roll(p, -1, 0) - p, axis=1) for p in xy]))))
    max_area = np.sqrt(3) / 4 * edge**2
    v2, tris, nb = cap_region(xy, tol.cap_min_angle, max_area, seeds)
    ids = np.concatenate(loops)
    interior = v2[nb:]
    if len(interior):
        height = np.zeros(len(interior))
        if dome_height > 0:
            from shapely import distance, points

            d = distance(points(interior), poly.boundary)
            dmax = max(float(d.max()), 1e-9)
            height = dome_height * np.sqrt(np.clip(1 - (1 - d / dmax) ** 2, 0, 1))
        sign = 1.0 if bulge_up else -1.0
        new = b.add(np.c_[interior, z + sign * height])
        ids = np.concatenate([ids, new])
    for t in tris:
        f = ids[t]
        b.faces.append(tuple(f) if normal_up else (f[0], f[2], f[1]))


def _gaps(z: np.ndarray, slice_z: np.ndarray | None) -> np.ndarray:
    """Which consecutive plane pairs are gaps (missing slices between them).

    With the image slices known, a gap is an image slice strictly between two
    contour planes (the slice exists but was not contoured); without them, a
    spacing above ``tol.gap_factor`` x the median spacing.
    """
    dz = np.diff(z)
    if slice_z is not None and len(slice_z) > 1:
        lo, hi = z[:-1, None] + tol.slice_match, z[1:, None] - tol.slice_match
        return ((slice_z[None, :] > lo) & (slice_z[None, :] < hi)).any(axis=1)
    return dz > tol.gap_factor * (float(np.median(dz)) if len(dz) else 0.0)


def tile_structure(
    s: Structure, cfg: TileConfig, slice_z: np.ndarray | None = None, flat_caps: bool = False
) -> tuple[Surface, list[str]]:
    """Optimal tiling of one structure (raises _Unsupported where it cannot)."""
    warnings: list[str] = []
    planes = s.planes
    if not planes:
        raise _Unsupported(f"structure '{s.name}' has no contour planes")
    z = np.array([p.z for p in planes])
    dz = np.diff(z)
    ref = float(np.median(dz)) if len(dz) else cfg.node_spacing
    gaps = _gaps(z, slice_z)
    b = _Builder()
    ids = [[b.add(np.c_[l.points, np.full(len(l.points), p.z)]) for l in p.loops] for p in planes]
    n_contour = len(b.vertices)
    # matched[k][i] = {"up": bool, "down": bool}
    matched = [[{"up": False, "down": False} for _ in p.loops] for p in planes]
    for k in range(len(planes) - 1):
        lo, hi = planes[k], planes[k + 1]
        where = f"structure '{s.name}' between z = {lo.z:.2f} and {hi.z:.2f} mm"
        if gaps[k] and cfg.gaps == "cap":
            warnings.append(f"{where}: gap of {dz[k]:.2f} mm (missing slices); both sides capped, not tiled across")
            continue
        if gaps[k]:
            warnings.append(
                f"{where}: gap of {dz[k]:.2f} mm (missing slices); tiled across it, taking the structure to continue "
                '(tile.gaps = "cap" makes two pieces instead)'
            )
        z_mid = 0.5 * (lo.z + hi.z)
        for hole in (False, True):
            li = [i for i, l in enumerate(lo.loops) if l.hole == hole]
            hj = [j for j, l in enumerate(hi.loops) if l.hole == hole]
            edges = _overlaps([lo.loops[i] for i in li], [hi.loops[j] for j in hj])
            for a_idx, b_idx in _components(len(li), len(hj), edges):
                A = [li[i] for i in a_idx]
                B = [hj[j] for j in b_idx]
                if len(A) > 1 and len(B) > 1:
                    raise _Unsupported(f"{where}: {len(A)} loops branch into {len(B)} (many-to-many)")
                if hole and (len(A) > 1 or len(B) > 1):
                    raise _Unsupported(f"{where}: branching holes")
                if len(A) == 1:
                    _branch(
                        b, ids[k][A[0]], [ids[k + 1][j] for j in B], False, z_mid, cfg.node_spacing, where, cfg.cost
                    )
                else:
                    _branch(b, ids[k + 1][B[0]], [ids[k][i] for i in A], True, z_mid, cfg.node_spacing, where, cfg.cost)
                for i in A:
                    matched[k][i]["up"] = True
                for j in B:
                    matched[k + 1][j]["down"] = True
    # Caps: unmatched outer loops (with their unmatched holes), and unmatched holes inside matched outers.
    from shapely.geometry import Point, Polygon

    for k, p in enumerate(planes):
        for direction in ("up", "down"):
            up = direction == "up"
            neighbour = k + 1 if up else k - 1
            end = neighbour < 0 or neighbour >= len(planes)
            spacing = dz[k] if up and k < len(dz) else dz[k - 1] if (not up and k > 0) else ref
            if gaps[k] if up and k < len(dz) else gaps[k - 1] if (not up and k > 0) else False:
                # a cap facing a (capped) gap domes by half the usual spacing: two domes of half the gap would meet
                spacing = min(spacing, ref)
            dome = 0.0 if (cfg.caps == "flat" or flat_caps) else 0.5 * spacing
            extra = 0
            if end and not flat_caps:
                extra = cfg.extra_cap_nodes[0] if up else cfg.extra_cap_nodes[1]  # base is the top (max z)
            outers = [i for i, l in enumerate(p.loops) if not l.hole]
            holes = [i for i, l in enumerate(p.loops) if l.hole]
            polys = {i: Polygon(p.loops[i].points) for i in outers}
            for i in outers:
                if matched[k][i][direction]:
                    continue
                isolated = not (matched[k][i]["up"] or matched[k][i]["down"])
                # two flat caps on one plane would enclose no volume: an isolated loop is a lens
                d = 0.5 * spacing if isolated and dome == 0.0 else dome
                inner = [
                    h for h in holes if not matched[k][h][direction] and polys[i].contains(Point(p.loops[h].points[0]))
                ]
                for h in inner:
                    matched[k][h][direction] = True  # capped with its outer loop
                _cap(b, [ids[k][i]] + [ids[k][h] for h in inner], p.z, up, d, extra, cfg.node_spacing)
            for h in holes:
                if not matched[k][h][direction]:
                    isolated = not (matched[k][h]["up"] or matched[k][h]["down"])
                    d = 0.5 * spacing if isolated and dome == 0.0 else dome
                    # a hole ending while the solid continues: its cap faces into the void, and a
                    # dome lets the void reach half a slab on (a hole on one plane becomes a lens)
                    _cap(b, [ids[k][h][::-1]], p.z, not up, d, 0, cfg.node_spacing, bulge_up=up)
    verts = np.array(b.vertices, dtype=np.float64)
    faces = np.array(b.faces, dtype=np.int64)
    return Surface(name=s.name, vertices=verts, faces=faces, method="optimal", n_contour_nodes=n_contour), warnings


# ----------------------------------------------------------------------------- level-set fallback


def levelset_surface(s: Structure, cfg: TileConfig, target_edge: float) -> Surface:
    """Signed-distance surface of the contours (linear between planes), marching cubes, decimated."""
    import pyvista as pv
    from shapely import contains_xy, distance, points
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    planes = s.planes
    z = np.array([p.z for p in planes])
    dz = np.diff(z)
    end_ext = 0.5 * (float(np.median(dz)) if len(dz) else cfg.node_spacing)
    cap = 0.0 if cfg.caps == "flat" else end_ext
    allxy = np.concatenate([l.points for p in planes for l in p.loops])
    extent = max(float(np.ptp(allxy[:, 0])), float(np.ptp(allxy[:, 1])), float(np.ptp(z)) + 2 * cap)
    h = max(cfg.levelset_spacing, extent / tol.levelset_max_cells)
    pad = 3 * h + 2.0
    x0, y0 = allxy.min(axis=0) - pad
    x1, y1 = allxy.max(axis=0) + pad
    z0, z1 = z.min() - cap - pad, z.max() + cap + pad
    gx = np.arange(x0, x1 + h, h)
    gy = np.arange(y0, y1 + h, h)
    gz = np.arange(z0, z1 + h, h)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    flat = np.c_[X.ravel(), Y.ravel()]
    sdf2 = []
    for p in planes:
        outers = [Polygon(l.points) for l in p.loops if not l.hole]
        region = unary_union(outers)
        for l in p.loops:
            if l.hole:
                region = region.difference(Polygon(l.points))
        d = distance(points(flat), region.boundary)
        inside = contains_xy(region, flat[:, 0], flat[:, 1])
        sdf2.append(np.where(inside, -d, d).reshape(X.shape))
    sdf2 = np.array(sdf2)  # (planes, nx, ny)
    vol = np.empty((len(gx), len(gy), len(gz)))
    for k, zz in enumerate(gz):
        if zz <= z[0]:
            vol[:, :, k] = np.maximum(sdf2[0], (z[0] - zz) - cap)
        elif zz >= z[-1]:
            vol[:, :, k] = np.maximum(sdf2[-1], (zz - z[-1]) - cap)
        else:
            i = int(np.searchsorted(z, zz) - 1)
            w = (zz - z[i]) / (z[i + 1] - z[i])
            vol[:, :, k] = (1 - w) * sdf2[i] + w * sdf2[i + 1]
    grid = pv.ImageData(dimensions=vol.shape, spacing=(h, h, h), origin=(x0, y0, z0))
    grid.point_data["sdf"] = vol.ravel(order="F")
    surf = grid.contour([0.0], scalars="sdf", method="flying_edges").clean()  # triangles, shared points
    verts = np.asarray(surf.points, dtype=np.float64)
    faces = np.asarray(surf.faces.reshape(-1, 4)[:, 1:], dtype=np.int64)
    if surfcheck.volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    # Coarsen with manifold3d's simplify: edge collapses that keep the surface a manifold
    # and move it by at most the tolerance (VTK's decimators may fold it onto itself).
    man = surfcheck.to_manifold(verts, faces)
    if man.status().name != "NoError":
        raise SurfaceError(f"structure '{s.name}': level-set surface is not a manifold ({man.status().name})")
    # Simplification can fold thin parts onto themselves; back off until it does not, else keep
    # the marching-cubes surface as it is.
    for frac in tol.levelset_simplify:
        v2, f2 = surfcheck.from_manifold(man.simplify(frac * target_edge))
        if len(surfcheck.self_intersections(v2, f2)) == 0:
            return Surface(
                name=s.name,
                vertices=v2,
                faces=f2,
                method="levelset",
                reason=f"simplified within {frac * target_edge:.2f} mm",
            )
    return Surface(name=s.name, vertices=verts, faces=faces, method="levelset", reason="not simplified")


# ----------------------------------------------------------------------------- accuracy


def _section_lines(verts: np.ndarray, faces: np.ndarray, z: float):
    import trimesh
    from shapely.geometry import MultiLineString

    m = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    segs = trimesh.intersections.mesh_plane(m, plane_normal=[0, 0, 1], plane_origin=[0, 0, z])
    return MultiLineString([s[:, :2] for s in segs]) if len(segs) else None


def _distances(a, b, step: float = 0.05) -> tuple[float, float]:
    from shapely import segmentize

    pa = np.concatenate([np.asarray(g.coords) for g in getattr(segmentize(a, step), "geoms", [segmentize(a, step)])])
    pb = np.concatenate([np.asarray(g.coords) for g in getattr(segmentize(b, step), "geoms", [segmentize(b, step)])])
    da = distance_to_lines(pa, b)
    db = distance_to_lines(pb, a)
    return float(max(da.max(), db.max())), float(np.concatenate([da, db]).mean())


def reslice_accuracy(surface: Surface, culled: Structure, original: Structure) -> dict:
    """Re-slice at every contour plane: symmetric Hausdorff and mean distance to the culled and original loops."""
    from shapely.geometry import LinearRing, MultiLineString

    rows = []
    zs = [p.z for p in culled.planes]
    for k, (pc, po) in enumerate(zip(culled.planes, original.planes)):
        eps = tol.reslice_offset if k < len(zs) - 1 else -tol.reslice_offset
        sec = _section_lines(surface.vertices, surface.faces, pc.z + eps)
        if sec is None:
            rows.append({"z": pc.z, "hausdorff_culled": float("inf"), "hausdorff_original": float("inf")})
            continue
        lc = MultiLineString([LinearRing(l.points) for l in pc.loops])
        lo = MultiLineString([LinearRing(l.points) for l in po.loops])
        hc, mc = _distances(sec, lc)
        ho, mo = _distances(sec, lo)
        rows.append(
            {"z": pc.z, "hausdorff_culled": hc, "mean_culled": mc, "hausdorff_original": ho, "mean_original": mo}
        )
    v = surfcheck.volume(surface.vertices, surface.faces)
    stacked = stacked_volume(original)
    angles = surfcheck.triangle_min_angles(surface.vertices, surface.faces)
    return {
        "method": surface.method,
        "reason": surface.reason,
        "vertices": int(len(surface.vertices)),
        "triangles": int(len(surface.faces)),
        "hausdorff_culled_mm": max(r["hausdorff_culled"] for r in rows),
        "hausdorff_original_mm": max(r["hausdorff_original"] for r in rows),
        "mean_original_mm": float(np.mean([r.get("mean_original", np.nan) for r in rows])),
        "volume_mm3": v,
        "volume_stacked_mm3": stacked,
        "volume_error_pct": 100.0 * (v - stacked) / stacked if stacked > 0 else None,
        "min_triangle_angle_deg": float(angles.min()),
        "triangles_below_20deg": int(np.sum(angles < 20.0)),
        "planes": rows,
    }


# ----------------------------------------------------------------------------- the stage


def _surface_for(
    s: Structure, cfg: TileConfig, flat: bool, warnings: list[str], slice_z: np.ndarray | None = None
) -> Surface:
    target = cfg.node_spacing
    if cfg.method != "levelset":
        try:
            surf, w = tile_structure(s, cfg, slice_z=slice_z, flat_caps=flat)
            check = surfcheck.check_surface(surf.vertices, surf.faces)
            if check.ok:
                warnings.extend(w)
                return surf
            bad = surfcheck.self_intersections(surf.vertices, surf.faces)
            zs = surf.vertices[surf.faces[bad[:, 0]]][:, :, 2].mean(axis=1) if len(bad) else []
            where = f" near z = {float(np.median(zs)):.2f} mm" if len(zs) else ""
            raise _Unsupported(f"structure '{s.name}': tiled surface is {'; '.join(check.problems())}{where}")
        except _Unsupported as exc:
            if cfg.method == "optimal":
                raise SurfaceError(
                    str(exc), hint='set tile.method = "auto" to fall back to the level-set surface'
                ) from None
            reason = str(exc)
    else:
        reason = "tile.method = levelset"
    surf = levelset_surface(s, cfg, target)
    warnings.append(f"structure '{s.name}': level-set surface used ({reason}; {surf.reason})")
    return Surface(
        name=surf.name, vertices=surf.vertices, faces=surf.faces, method="levelset", reason=f"{reason}; {surf.reason}"
    )


def _consistency(
    surfaces: dict[str, Surface], order: list[str], cfg: TileConfig, warnings: list[str]
) -> tuple[dict[str, Surface], dict]:
    report: dict = {}
    inside = dict(cfg.inside)
    leaves = dict(cfg.leaves)
    out = dict(surfaces)
    for a_i, a in enumerate(order):
        for b in order[a_i + 1 :]:
            for inner, outer in ((a, b), (b, a)):
                if inside.get(inner) == outer:
                    d = surfcheck.clearance_inside(out[inner].vertices, out[outer].vertices, out[outer].faces)
                    outside_vol = surfcheck.to_manifold(out[inner].vertices, out[inner].faces) - surfcheck.to_manifold(
                        out[outer].vertices, out[outer].faces
                    )
                    report[f"{inner} in {outer}"] = {
                        "min_clearance_mm": float(d.min()),
                        "volume_outside_mm3": float(outside_vol.volume()),
                    }
                    if d.min() <= 0:
                        msg = (
                            f"structure '{inner}' is not strictly inside '{outer}' "
                            f"(clearance {d.min():.2f} mm, {outside_vol.volume():.1f} mm^3 outside)"
                        )
                        if cfg.overlap == "raise":
                            raise SurfaceError(msg, hint='correct the contours, or set tile.overlap = "resolve"')
                        report[f"{inner} in {outer}"]["leaves"] = leaves.get(inner, "extend")
                        if leaves.get(inner, "extend") == "extend":
                            warnings.append(
                                msg + f"; meshed as its own region where it leaves '{outer}', sharing its surface "
                                f"(structures.{inner}.leaves = \"clip\" cuts it at the surface of '{outer}')"
                            )
                            continue
                        v, f = surfcheck.boolean(
                            (out[inner].vertices, out[inner].faces),
                            (out[outer].vertices, out[outer].faces),
                            "intersection",
                        )
                        out[inner] = Surface(
                            inner,
                            v,
                            f,
                            out[inner].method,
                            (out[inner].reason + "; " if out[inner].reason else "") + f"clipped to '{outer}'",
                        )
                        warnings.append(msg + "; clipped to it")
            if inside.get(a) == b or inside.get(b) == a:
                continue
            ma = surfcheck.to_manifold(out[a].vertices, out[a].faces)
            mb = surfcheck.to_manifold(out[b].vertices, out[b].faces)
            overlap = float((ma ^ mb).volume())
            gap = float(ma.min_gap(mb, tol.gap_search))
            report[f"{a} / {b}"] = {"overlap_mm3": overlap, "min_gap_mm": gap}
            if overlap > tol.overlap_volume:
                msg = f"structures '{a}' and '{b}' overlap by {overlap:.1f} mm^3"
                if cfg.overlap == "raise":
                    raise SurfaceError(msg, hint='correct the contours, or set tile.overlap = "resolve"')
                v, f = surfcheck.from_manifold(mb - ma)
                out[b] = Surface(
                    b,
                    v,
                    f,
                    out[b].method,
                    (out[b].reason + "; " if out[b].reason else "") + f"overlap with '{a}' cut away",
                )
                warnings.append(msg + f"; cut away from '{b}' (earlier structures take precedence)")
            elif gap < tol.min_structure_gap:
                warnings.append(
                    f"structures '{a}' and '{b}' come within {gap:.2f} mm of each other; meshing will need small "
                    "elements there"
                )
    return out, report


def surface_files(result: SurfaceSet) -> dict[str, bytes]:
    """The tiled surfaces as binary STL files (``surfaces/<structure>.stl``), for viewing."""
    import trimesh

    return {
        f"surfaces/{s.name}.stl": trimesh.Trimesh(s.vertices, s.faces, process=False).export(file_type="stl")
        for s in result.surfaces
    }


@register_stage("tile", inputs=("cull",), configure=configure, version="4", outputs=surface_files)
def tile(culled: CullResult, cfg: TileConfig) -> SurfaceSet:
    """Closed outward surfaces from the culled contours, consistent across structures, with accuracy."""
    warnings: list[str] = []
    surfaces: dict[str, Surface] = {}
    order = []
    inner_names = {a for a, _ in cfg.inside}
    timing = {}
    for s in culled.contours.structures:
        if not s.planes:
            warnings.append(f"structure '{s.name}' has markers only; no surface")
            continue
        t0 = time.perf_counter()
        slice_z = None if culled.contours.images is None else culled.contours.images.geometry.slice_z
        surfaces[s.name] = _surface_for(s, cfg, s.name in inner_names, warnings, slice_z)
        timing[s.name] = time.perf_counter() - t0
        order.append(s.name)
    tiled = dict(surfaces)
    surfaces, consistency = _consistency(surfaces, order, cfg, warnings)
    # the mesh stage arranges structures that touch, and a nested one that comes within tol.min_structure_gap of
    # its container's surface (the film between them is pulled open there: arrangement.close_wedges)
    touching = any(
        rep.get("min_gap_mm", np.inf) <= tol.touch_gap or rep.get("min_clearance_mm", np.inf) < tol.min_structure_gap
        for rep in consistency.values()
    )
    accuracy = {}
    for name in order:
        surf = surfaces[name]
        check = surfcheck.check_surface(surf.vertices, surf.faces)
        if not check.ok:
            raise SurfaceError(
                f"structure '{name}': final surface is {'; '.join(check.problems())}",
                hint="inspect the contours of this structure",
            )
        acc = reslice_accuracy(surf, culled.contours.structure(name), culled.original.structure(name))
        acc["seconds"] = timing[name]
        acc["bodies"] = check.n_bodies
        accuracy[name] = acc
        log.info(
            "tile %s: %s, %d triangles, re-slice Hausdorff %.3f mm (culled) / %.2f mm (original), volume %+.1f%%",
            name,
            surf.method,
            len(surf.faces),
            acc["hausdorff_culled_mm"],
            acc["hausdorff_original_mm"],
            acc["volume_error_pct"] or 0,
        )
    return SurfaceSet(
        surfaces=tuple(surfaces[n] for n in order),
        contours=culled.contours,
        accuracy=accuracy,
        consistency=consistency,
        warnings=tuple(warnings),
        unresolved=tuple(tiled[n] for n in order) if touching else (),
    )
