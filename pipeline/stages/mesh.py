"""Stage ``mesh``: conforming multi-region tetrahedral mesh of the box and the structures (thesis 3.2-3.3).

Regions: region 0 is the surrounding box (its material is ``box.material``);
regions 1.. are the scene structures in scene order.  Every structure surface
is one interface shared by the region inside and the region around it, so the
mesh is conforming: each interface triangle is a face of exactly one tet on
each side.  A structure ``inside`` another is a hole of its container's region.
Where structures touch, overlap or leave their container (tile's
``unresolved`` surfaces), the surfaces as tiled are arranged into shared
interface patches instead (:mod:`brachyprep.pipeline.geometry.arrangement`:
precedence by scene order, an ``inside`` structure before its container and,
with ``leaves = "clip"``, only within it), wedges at the contact rims closed and
the cut slivers mended, and gmsh meshes the patch complex
(:func:`~brachyprep.pipeline.adapters.gmshio.mesh_arrangement`).  The summary
gives the patches, the moves and each region's volume against its tiled surface
(``regions``).

The box is the image's field of view (or the structures' bounds plus a margin)
and the contoured planes plus ``box.axial_margin``, grown to keep
``box.min_clearance`` around every structure.  Its element size is graded from
``box.element_size`` near the structures to ``box.far_element_size`` at the
faces (gmsh Distance -> Threshold fields, for the faces and the volume alike).

Each structure's surface is kept as tiled (``surface = "keep"``, the default:
its nodes are the culled contour nodes, as in the thesis) or remeshed to its
element size (``"remesh"``, gmsh Frontal-Delaunay 2D, then offset along its
normals to give back the volume the chords cut off); either way the
vertex-sampled Hausdorff distance and volume change against the tiled surface
are reported.  The volume is meshed by gmsh's advancing front
(``mesh.algorithm = "frontal"``, Mesh.Algorithm3D = 4; ``"delaunay"`` and
``"hxt"`` selectable) with gmsh's and Netgen's optimisers, sized per region by
constant size fields, then the few tets they cannot fix are repaired
(:mod:`brachyprep.pipeline.geometry.meshrepair`).

Fixed (Dirichlet) nodes, the support (scene ``fixed``), always surfaces or volumes of tissue so that
the answer converges as the mesh is refined (a node, an edge or a line of nodes holds nothing in a
3D continuum: its compliance grows without bound with refinement):

* ``method = "box_faces"`` (default): every node on the listed box faces (default zmin, zmax, ymin:
  the perineum under the template, the pelvic floor and bladder side, the pubic arch in front);
* ``method = "prostate_patch"``: the thesis's patch on the first structure's surface (the prostate by
  default) around its most anterior point in the apical third, taken as the surface *triangles*
  whose centroids lie within ``patch_radius`` (an area, about pi r^2, whatever the mesh; fewer than
  one triangle is an error);
* plus, either way, every node of the structures in ``fixed.structures`` (default the rectum: the
  TRUS probe in it holds the rectal wall rigidly), where the patient has them.

The mesh report's ``support`` entry gives the held area (mm^2), faces, structures and node count.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.adapters import gmshio, mmgio
from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry import arrangement, meshrepair, quality, surfcheck
from brachyprep.pipeline.stages.template import TemplatePlacement
from brachyprep.pipeline.stages.tile import SurfaceSet
from brachyprep.runtime.errors import MeshingError
from brachyprep.runtime.geometry import signed_volumes
from brachyprep.runtime.tolerances import tol

__all__ = ["MeshConfig", "MeshResult", "mesh", "configure", "box_bounds", "fixed_nodes"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MeshConfig:
    sizes: tuple[tuple[str, float], ...]  # structure -> element size, mm
    surfaces: tuple[tuple[str, str], ...]  # structure -> "keep" | "remesh"
    materials: tuple[tuple[str, str], ...]  # region name -> material name
    inside: tuple[tuple[str, str], ...]
    leaves: tuple[tuple[str, str], ...] = ()  # inside structure -> "extend" | "clip"
    box_size: float = 14.0
    box_far_size: float = 40.0
    box_grading: tuple[float, float] = (5.0, 30.0)  # mm from the structures: box_size .. box_far_size
    box_inplane: str = "auto"
    box_inplane_margin: float = 15.0
    box_axial_margin: float = 10.0
    box_clearance: float = 7.5  # mm, least distance from any structure to a box face
    algorithm: str = "frontal"
    optimize: bool = True
    repair: bool = True
    fallback: str = "delaunay"  # algorithm tried when the repair leaves poor tets; "none": never
    adapt: str = "auto"  # MMG remeshing: "auto" (when poor tets are left) | "always" | "never"
    hausdorff: float = 1.0  # mm, MMG's surface bound
    gap_factor: float = 1.0  # surface triangles <= this x the distance to the nearest other surface
    min_size: float = 0.5  # mm, the adapted mesh's smallest target edge
    gradation: float = 1.3
    fixed_method: str = "box_faces"
    patch_radius: float = 8.0
    box_faces: tuple[str, ...] = ("zmin", "zmax", "ymin")
    fixed_structures: tuple[str, ...] = ("rectum",)
    corridor_size: float | None = None  # mm, along template needle paths through the first structure
    corridor_reach: float = 5.0  # mm around each path


def configure(scene: Scene) -> MeshConfig:
    st = scene.get("structures")
    box, m, fx = scene.get("box"), scene.get("mesh"), scene.get("fixed")
    return MeshConfig(
        sizes=tuple((n, float(s["element_size"])) for n, s in st.items()),
        surfaces=tuple((n, s.get("surface", m["surface"])) for n, s in st.items()),
        materials=(("box", box["material"]),) + tuple((n, s["material"]) for n, s in st.items()),
        inside=tuple((n, s["inside"]) for n, s in st.items() if s.get("inside")),
        leaves=tuple((n, s.get("leaves", "extend")) for n, s in st.items() if s.get("inside")),
        box_size=float(box["element_size"]),
        box_far_size=float(box["far_element_size"]),
        box_grading=tuple(float(x) for x in box["grading_distance"]),
        box_inplane=box["inplane"],
        box_inplane_margin=float(box["inplane_margin"]),
        box_axial_margin=float(box["axial_margin"]),
        box_clearance=float(box["min_clearance"]),
        algorithm=m["algorithm"],
        optimize=bool(m["optimize"]),
        repair=bool(m["repair"]),
        fallback=m["fallback"],
        adapt=m["adapt"],
        hausdorff=float(m["hausdorff"]),
        gap_factor=float(m["gap_factor"]),
        min_size=float(m["min_size"]),
        gradation=float(m["gradation"]),
        fixed_method=fx["method"],
        patch_radius=float(fx["patch_radius"]),
        box_faces=tuple(fx["box_faces"]),
        fixed_structures=tuple(fx["structures"]),
        corridor_size=m["needle_corridor_size"],
        corridor_reach=float(scene.get("kinv.reach")),
    )


@dataclass(frozen=True)
class MeshResult:
    """The volume mesh, before renumbering.

    points : (n, 3) float64, mm, scene frame.  tets : (k, 4) int64 (any handedness).
    region : (k,) int32 region id; region_names[id]; region_materials[id].
    interfaces : per structure, its surface triangles (t, 3) in the mesh.
    fixed : (f,) int64 node indices with zero displacement.
    box : (2, 3) float64 min/max corner, mm.
    """

    points: np.ndarray
    tets: np.ndarray
    region: np.ndarray
    region_names: tuple[str, ...]
    region_materials: tuple[str, ...]
    interfaces: tuple[tuple[str, np.ndarray], ...]
    fixed: np.ndarray
    box: np.ndarray
    surface_report: dict
    seconds: float
    warnings: tuple[str, ...] = ()

    def summary(self) -> dict:
        return {
            "nodes": int(len(self.points)),
            "tets": int(len(self.tets)),
            "fixed_nodes": int(len(self.fixed)),
            "box_mm": self.box.tolist(),
            "regions": {n: int(np.sum(self.region == i)) for i, n in enumerate(self.region_names)},
            "surfaces": self.surface_report,
            "seconds": self.seconds,
        }


def box_bounds(surfaces: SurfaceSet, cfg: MeshConfig, warnings: list[str], grown: dict | None = None) -> np.ndarray:
    """(2, 3) box corners: the image field of view in-plane (or the structures' bounds plus a margin),
    the contoured planes plus ``box.axial_margin`` along z; then grown where a structure comes
    closer than ``box.min_clearance`` to a face (the rectum lies 5 mm above the bottom edge of a
    TRUS image: a 5 mm slab meshed at 14 mm has no good tets).  ``grown`` receives face -> mm."""
    zs = np.concatenate([s.z for s in surfaces.contours.structures if s.planes])
    allv = np.concatenate([s.vertices for s in surfaces.surfaces])
    lo = np.array([0.0, 0.0, zs.min() - cfg.box_axial_margin])
    hi = np.array([0.0, 0.0, zs.max() + cfg.box_axial_margin])
    images = surfaces.contours.images
    inplane = cfg.box_inplane
    if inplane == "auto":  # a TRUS image frames the gland; a CT's or MR's field of view is the whole body
        inplane = "image" if images is not None and images.geometry.modality == "US" else "structures"
    if inplane == "image" and images is not None:
        b = images.geometry.bounds()
        lo[:2], hi[:2] = b[0, :2], b[1, :2]
    else:
        if inplane == "image":
            warnings.append("no image series: the box is the structures' bounding box plus box.inplane_margin in-plane")
        lo[:2] = allv[:, :2].min(axis=0) - cfg.box_inplane_margin
        hi[:2] = allv[:, :2].max(axis=0) + cfg.box_inplane_margin
    lo[2] = min(lo[2], allv[:, 2].min() - tol.min_structure_gap * 2)
    hi[2] = max(hi[2], allv[:, 2].max() + tol.min_structure_gap * 2)
    names = ("x", "y", "z")
    for s in surfaces.surfaces:
        smin, smax = s.vertices.min(axis=0), s.vertices.max(axis=0)
        for ax in range(3):
            if smin[ax] < lo[ax] or smax[ax] > hi[ax]:
                raise MeshingError(
                    f"structure '{s.name}' crosses the box along {names[ax]} ({smin[ax]:.1f}..{smax[ax]:.1f} mm, box "
                    f"{lo[ax]:.1f}..{hi[ax]:.1f} mm)",
                    hint='set box.inplane = "structures" or enlarge box.axial_margin',
                )
    lo0, hi0 = lo.copy(), hi.copy()
    lo = np.minimum(lo, allv.min(axis=0) - cfg.box_clearance)
    hi = np.maximum(hi, allv.max(axis=0) + cfg.box_clearance)
    for ax in range(3):
        for face, d in ((f"{names[ax]}min", lo0[ax] - lo[ax]), (f"{names[ax]}max", hi[ax] - hi0[ax])):
            if d > 0:
                log.info(
                    "mesh: box grown by %.2f mm at %s to keep box.min_clearance = %g mm around the structures",
                    d,
                    face,
                    cfg.box_clearance,
                )
                if grown is not None:
                    grown[face] = float(d)
    return np.stack([lo, hi])


def _remesh_volume_preserving(
    tiled: tuple[np.ndarray, np.ndarray], size: float, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """Remesh at the element size, then give back the volume the new chords cut off.

    New vertices lie on the tiled facets, so every new triangle spanning a tiled edge cuts a
    corner: at 7 mm the prostate loses 4%, the 4 mm urethra at 3.5 mm 9%.  Refining to get under
    2% would take ~1 mm triangles on the urethra (measured); instead each vertex moves by the same
    distance along its area-weighted normal, delta = (V_tiled - V) / area, repeated
    ``tol.remesh_volume_iterations`` times (V is linear in delta to first order), which moves the
    surface by a fraction of a millimetre.
    """
    v0 = surfcheck.volume(*tiled)
    try:
        pts, tris = gmshio.remesh_surface(*tiled, size)
    except MeshingError as exc:
        raise MeshingError(
            f"structure '{name}': surface = \"remesh\": {exc.message}",
            hint=f'set structures.{name}.surface = "keep" (the tiled triangles)',
        ) from None
    if surfcheck.volume(pts, tris) < 0:
        tris = tris[:, ::-1].copy()
    for _ in range(tol.remesh_volume_iterations):
        vn, area = surfcheck.vertex_normals(pts, tris)  # area-weighted outward normals
        delta = (v0 - surfcheck.volume(pts, tris)) / area
        pts = pts + delta * vn
    log.info(
        "mesh: %s remeshed at %.2f mm: volume change %+.3f%% after the normal correction",
        name,
        size,
        100.0 * (surfcheck.volume(pts, tris) - v0) / v0,
    )
    return pts, tris


def _surface_deviation(new: tuple[np.ndarray, np.ndarray], old: tuple[np.ndarray, np.ndarray]) -> dict:
    d1 = np.abs(surfcheck.clearance_inside(new[0], *old))
    d2 = np.abs(surfcheck.clearance_inside(old[0], *new))
    v0, v1 = surfcheck.volume(*old), surfcheck.volume(*new)
    return {
        "hausdorff_mm": float(max(d1.max(), d2.max())),
        "mean_mm": float(np.concatenate([d1, d2]).mean()),
        "volume_change_pct": 100.0 * (v1 - v0) / v0,
        "triangles": int(len(new[1])),
    }


def _compact(points: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A surface's own vertices and its triangles into them."""
    used, inv = np.unique(tris, return_inverse=True)
    return points[used], inv.reshape(tris.shape)


def _mesher_failure(surfaces: SurfaceSet, tried: list[str], err: MeshingError) -> MeshingError:
    """The user's message when every algorithm failed: the closest pair of structures, not the mesher's
    own words (those go to the log)."""
    log.info("mesh: %s", err.message)
    closest, worst = None, np.inf
    for pair, rep in surfaces.consistency.items():
        d = rep.get("min_clearance_mm", rep.get("min_gap_mm"))
        if d is not None and d < worst:
            closest, worst = pair, float(d)
    algos = " and ".join(dict.fromkeys(tried))
    if closest is not None and worst <= tol.min_structure_gap:
        a, b = closest.replace(" in ", " / ").split(" / ")
        how = "inside" if " in " in closest else "from"
        return MeshingError(
            f"the volume could not be meshed ({algos} tried): structures '{a}' and '{b}' come within {worst:.2g} mm "
            "of each other, and the shared interfaces there left no room for well-formed tets",
            hint=f"correct the contours so '{a}' keeps {tol.min_structure_gap:g} mm {how} '{b}' or clearly crosses "
            f"it, or leave '{a}' out of the scene",
        )
    return MeshingError(
        f"the volume could not be meshed ({algos} tried; the mesher's words are in the log at -v)",
        hint="check the surfaces (brachyprep build --until tile writes them); a coarser or finer cull.threshold "
        "changes them",
    )


def _arrange(
    names: list[str],
    tiled: list[tuple[np.ndarray, np.ndarray]],
    inside: dict[str, str],
    leaves: dict[str, str],
    sizes: list[float],
    cross: float | None = None,
) -> tuple[arrangement.Arrangement, dict, dict]:
    """The shared-interface arrangement of structures that touch, overlap or leave their container, its
    wedges closed (vertices moved ``cross`` mm across: :func:`arrangement.close_wedges`) and its slivers
    mended (``sizes``: element size per region, box first, mm)."""
    surfs, moved = arrangement.close_wedges(
        [(n, v, f) for n, (v, f) in zip(names, tiled)],
        inside,
        {n: tol.arrangement_wedge * sizes[1 + i] for i, n in enumerate(names)},
        cross=cross,
    )
    arr = arrangement.arrange(surfs, inside, leaves)
    arr, slivers = arrangement.clean(arr, sizes)
    for r, n in enumerate(arr.region_names[1:], start=1):
        if not any(r in (p.inner, p.outer) for p in arr.patches):
            raise MeshingError(
                f"structure '{n}' has no volume of its own: the structures before it in the scene (or its "
                f'container, with leaves = "clip") take all of it',
                hint=f"leave '{n}' out of the scene or check its contours",
            )
    return arr, moved, slivers


def _complex(
    arr: arrangement.Arrangement, box_surf: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, list[np.ndarray], list[list[list[int]]], list[int]]:
    """Points, patches (the box's faces first), the gmsh volumes (shells of patch indices, outer first) and
    each volume's region, for gmshio.mesh_arrangement."""
    bp, bt = box_surf
    points = np.concatenate([bp, arr.points])
    patches = [bt] + [p.tris + len(bp) for p in arr.patches]
    loops: list[list[list[int]]] = []
    of: list[int] = []
    for r, name in enumerate(arr.region_names):
        pieces, orphans = arr.volumes(r)
        if r == 0:
            loops.append([[0]] + [[1 + i for i in sh] for sh in orphans])
            of.append(0)
        elif orphans:
            raise MeshingError(
                f"the shared interfaces of '{name}' do not nest: a hole of it lies outside it",
                hint="check its contours (brachyprep build --until tile writes the surfaces)",
            )
        for piece in pieces:
            loops.append([[1 + i for i in sh] for sh in piece])
            of.append(r)
    return points, patches, loops, of


def _region_volumes(
    points: np.ndarray,
    tets: np.ndarray,
    region: np.ndarray,
    names: tuple[str, ...],
    surfaces: SurfaceSet,
    inside: dict[str, str],
) -> dict:
    """Each region's meshed volume (mm^3) and its structure's against the structure's tiled surface, as drawn
    (before any clipping or cut): the change is what the surfaces' chords, the arrangement's moves and the
    scene's precedence took away.  A container's structure volume counts the structures nested in it where
    they lie inside its drawn surface (the prostate's holds its urethra: its region alone is 2-16 % less)."""
    vol = np.abs(signed_volumes(points, tets))
    drawn = {s.name: s for s in (surfaces.unresolved or surfaces.surfaces)}
    centroids = points[tets].mean(axis=1)
    out = {}
    for i, n in enumerate(names):
        v = float(vol[region == i].sum())
        out[n] = {"volume_mm3": v}
        if n not in drawn:
            continue
        s = drawn[n]
        v0 = abs(surfcheck.volume(s.vertices, s.faces))
        nested = [names.index(m) for m, c in inside.items() if c == n and m in names]
        sel = np.isin(region, nested)
        if sel.any():
            within = surfcheck.clearance_inside(centroids[sel], s.vertices, s.faces) > 0.0
            v += float(vol[sel][within].sum())
            out[n]["structure_mm3"] = v
        out[n].update(tiled_mm3=v0, change_pct=100.0 * (v - v0) / v0)
    return out


def _triangle_areas(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    p = points[tris]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def fixed_nodes(
    points: np.ndarray,
    interfaces: dict[str, np.ndarray],
    box: np.ndarray,
    cfg: MeshConfig,
    first: str,
    tets: np.ndarray | None = None,
    region: np.ndarray | None = None,
    region_names: tuple[str, ...] = (),
) -> tuple[np.ndarray, dict]:
    """Dirichlet node indices and the support's report (see module docstring): held area mm^2, faces,
    structures, nodes."""
    info: dict = {"method": cfg.fixed_method}
    if cfg.fixed_method == "box_faces":
        lo, hi = box
        sel = np.zeros(len(points), bool)
        area = 0.0
        for face in cfg.box_faces:
            ax = "xyz".index(face[0])
            target = lo[ax] if face.endswith("min") else hi[ax]
            sel |= np.abs(points[:, ax] - target) <= tol.fixed_face
            other = [a for a in range(3) if a != ax]
            area += float(np.prod(hi[other] - lo[other]))
        out = np.nonzero(sel)[0]
        info.update(faces=list(cfg.box_faces), area_mm2=area)
    else:
        tri = interfaces[first]
        surf_nodes = np.unique(tri)
        p = points[surf_nodes]
        zmin, zmax = p[:, 2].min(), p[:, 2].max()
        apical = p[:, 2] <= zmin + (zmax - zmin) / 3.0
        anchor = p[apical][np.argmin(p[apical][:, 1])]  # most anterior (-y) point of the apical third
        centroid = points[tri].mean(axis=1)
        dist = np.linalg.norm(centroid - anchor, axis=1)
        held = dist <= cfg.patch_radius
        if not held.any():
            raise MeshingError(
                f"fixed.method = {cfg.fixed_method}: no triangle of the '{first}' surface has its centroid within "
                f"fixed.patch_radius = {cfg.patch_radius:g} mm of the anchor (the nearest is {dist.min():.1f} mm "
                "away): a patch must hold an area, not nodes or edges",
                hint=f'set fixed.patch_radius >= {np.ceil(dist.min()):g} mm, or use fixed.method = "box_faces"',
            )
        out = np.unique(tri[held])
        info.update(
            anchor_mm=anchor.tolist(),
            patch_radius_mm=cfg.patch_radius,
            area_mm2=float(_triangle_areas(points, tri[held]).sum()),
            triangles=int(held.sum()),
        )
    held_structures = []
    if tets is not None and region is not None:
        for name in cfg.fixed_structures:
            if name in region_names:
                out = np.union1d(out, np.unique(tets[region == region_names.index(name)]))
                held_structures.append(name)
            else:
                log.info("fixed.structures: '%s' is not in this patient's model: not held", name)
    info["structures"] = held_structures
    if len(out) < 3 or np.linalg.matrix_rank(points[out] - points[out].mean(axis=0), tol=tol.fixed_face) < 2:
        raise MeshingError(
            f"fixed.method = {cfg.fixed_method}: only {len(out)} fixed node(s), not enough to hold the model (need 3 "
            "not on one line)",
            hint='enlarge fixed.patch_radius or use fixed.method = "box_faces"',
        )
    info["nodes"] = int(len(out))
    return out, info


def _corridor(surfaces: SurfaceSet, cfg: MeshConfig, placement: TemplatePlacement) -> tuple[gmshio.Corridor, dict]:
    """Finer elements along the template needle paths that pass through the target structure
    (the first one), within ``corridor_reach`` of them, inside that structure only."""
    target = placement.target
    holes = placement.target_xy()
    if not holes:
        raise MeshingError(
            f"mesh.needle_corridor_size: no template hole lies over structure '{target}'",
            hint="check template.row1_position / template.probe_axis",
        )
    surf = surfaces.surface(target)
    corridor = gmshio.Corridor(
        paths=tuple((float(x), float(y)) for x, y in holes.values()),
        z0=float(surf.vertices[:, 2].min()),
        z1=float(surf.vertices[:, 2].max()),
        size=float(cfg.corridor_size),
        reach=cfg.corridor_reach,
        volume=1,
    )
    return corridor, {"holes": sorted(holes), "size_mm": corridor.size, "reach_mm": corridor.reach}


@register_stage("mesh", inputs=("tile", "template"), configure=configure, version="8")
def mesh(surfaces: SurfaceSet, placement: TemplatePlacement, cfg: MeshConfig) -> MeshResult:
    """Conforming tetrahedral mesh of the box and every scene structure (gmsh advancing front)."""
    t0 = time.perf_counter()
    warnings: list[str] = []
    sizes = dict(cfg.sizes)
    inside = dict(cfg.inside)
    grown: dict[str, float] = {}
    box = box_bounds(surfaces, cfg, warnings, grown)
    names = [s.name for s in surfaces.surfaces]
    attractors = np.concatenate([s.vertices for s in surfaces.surfaces])
    grading = gmshio.Grading(
        points=attractors, near=cfg.box_size, far=cfg.box_far_size, start=cfg.box_grading[0], end=cfg.box_grading[1]
    )
    surf_list = [gmshio.box_surface(box, grading)]
    report = {}
    modes = dict(cfg.surfaces)
    arranged = bool(surfaces.unresolved)
    for s in surfaces.unresolved or surfaces.surfaces:
        tiled = (s.vertices, s.faces)
        new = _remesh_volume_preserving(tiled, sizes[s.name], s.name) if modes[s.name] == "remesh" else tiled
        check = surfcheck.check_surface(*new)
        if not check.ok:
            raise MeshingError(
                f"structure '{s.name}': the remeshed surface is {'; '.join(check.problems())}",
                hint=f'set structures.{s.name}.surface = "keep"',
            )
        report[s.name] = _surface_deviation(new, tiled)
        if abs(report[s.name]["volume_change_pct"]) > tol.remesh_volume_change_pct:
            warnings.append(
                f"structure '{s.name}': remeshing changed its volume by {report[s.name]['volume_change_pct']:+.2f}% "
                f'after the volume correction; set structures.{s.name}.surface = "keep" to mesh the tiled surface'
            )
        surf_list.append(new)
    arr = None

    def arrange(cross: float) -> None:
        nonlocal arr
        arr, report["arrangement_moves"], report["arrangement_slivers"] = _arrange(
            names, surf_list[1:], inside, dict(cfg.leaves), [cfg.box_size] + [sizes[n] for n in names], cross
        )
        label = ("box", *names)
        report["arrangement"] = [
            {"on": p.origin, "inside": label[p.inner], "outside": label[p.outer], "triangles": int(len(p.tris))}
            for p in arr.patches
        ]

    volumes = [gmshio.VolumeSpec("box", 0, tuple(1 + i for i, n in enumerate(names) if n not in inside), cfg.box_size)]
    for i, n in enumerate(names):
        volumes.append(
            gmshio.VolumeSpec(n, 1 + i, tuple(1 + j for j, m in enumerate(names) if inside.get(m) == n), sizes[n])
        )
    corridor, corridor_info = (None, {})
    if cfg.corridor_size is not None:
        if placement.target != names[0]:
            raise MeshingError(
                f"the template was placed for structure '{placement.target}' but the first meshed "
                f"structure is '{names[0]}'",
                hint="list the target structure first in the scene",
            )
        corridor, corridor_info = _corridor(surfaces, cfg, placement)

    kw = dict(
        optimize=cfg.optimize,
        size_max=max(cfg.box_size, cfg.box_far_size),
        corridor=corridor,
        grading=grading if cfg.box_far_size > cfg.box_size else None,
    )

    def first_mesh(algorithm: str):
        if arr is None:
            return gmshio.mesh_regions_isolated(surf_list, volumes, algorithm=algorithm, **kw)
        pts_, patches_, loops_, of_ = _complex(arr, surf_list[0])
        return gmshio.mesh_arrangement_isolated(
            pts_, patches_, loops_, volumes, volume_region=of_, algorithm=algorithm, **kw
        )

    def repaired(out, slide: bool = False):
        if not cfg.repair:
            return out, None
        p, t, r, rep = meshrepair.repair(out[0], out[1], out[2], out[3][1:], box=box, box_tris=out[3][0], slide=slide)
        return (p, t, r, out[3]), rep

    def volume_mesh(algorithm: str):
        return repaired(first_mesh(algorithm))

    def on_mmg_surfaces(arr2, box_tris, algorithm: str):
        pts_, patches_, loops_, of_ = _complex(arr2, (np.zeros((0, 3)), box_tris))
        out = gmshio.mesh_arrangement_isolated(
            pts_, patches_, loops_, volumes, volume_region=of_, algorithm=algorithm, **kw
        )
        return repaired(out, slide=True)

    mmg_surfaces: list = []  # MMG's arrangement and box faces, once made: the fallback meshes them again

    def adapted(raw, algorithm: str, ridge_angle: float):
        """MMG on the first mesh (before its repair; ``ridge_angle``: MMG's -ar, degrees), then gmsh again on
        MMG's surfaces (fewer nodes and better tets than MMG's own volume, measured), then the repair with
        sliding surface nodes."""
        t_a = time.perf_counter()
        region_sizes = np.array([cfg.box_size] + [sizes[n] for n in names])
        h = mmgio.size_map(raw[0], raw[1], raw[2], region_sizes, gap_factor=cfg.gap_factor, min_size=cfg.min_size)
        hd = np.full(len(names) + 1, cfg.hausdorff)
        for i, n in enumerate(names):
            s_ = surfaces.surface(n)
            area = float(_triangle_areas(s_.vertices, s_.faces).sum())
            thickness = 3.0 * abs(surfcheck.volume(s_.vertices, s_.faces)) / max(area, 1e-300)
            hd[1 + i] = min(cfg.hausdorff, tol.adapt_hausdorff_thickness * thickness)
        P, T, R = mmgio.adapt_isolated(
            raw[0], raw[1], raw[2], h, hausdorff=hd, gradation=cfg.gradation, ridge_angle=ridge_angle
        )
        P, moved = mmgio.project_back(P, T, R, raw[0], raw[1], raw[2])
        arr2, box_tris = arrangement.from_mesh(P, *mmgio.boundary_faces(T, R), ("box",) + tuple(names))
        v0 = np.bincount(raw[2], np.abs(signed_volumes(raw[0], raw[1])), minlength=len(names) + 1)
        arr2 = mmgio.restore_volumes(arr2, v0)
        mesh_, rep_ = on_mmg_surfaces(arr2, box_tris, algorithm)
        v1 = np.bincount(mesh_[2], np.abs(signed_volumes(mesh_[0], mesh_[1])), minlength=len(names) + 1)
        change = 100.0 * (v1[1:] - v0[1:]) / v0[1:]
        worst = int(np.argmax(np.abs(change)))
        if abs(change[worst]) > tol.adapt_volume_change_pct:
            raise MeshingError(
                f"MMG's remeshing changed the volume of '{names[worst]}' by {change[worst]:+.1f} % (more than "
                f"{tol.adapt_volume_change_pct:g} %)"
            )
        info = {
            "nodes_mmg": int(len(P)),
            "nodes": int(len(mesh_[0])),
            "hausdorff_bound_mm": dict(zip(("box", *names), hd.tolist())),
            "volume_change_pct": dict(zip(names, change.tolist())),
            "projected_max_mm": float(moved.max()),
            "gap_factor": cfg.gap_factor,
            "min_size_mm": cfg.min_size,
            "seconds": time.perf_counter() - t_a,
        }
        mmg_surfaces.append((arr2, box_tris))
        return mesh_, rep_, arr2, info

    # the arrangement at the first crossing distance, gmsh on the first algorithm, then the fallback; where the
    # arrangement does not close or both fail on it, it is made again with the next crossing distance
    # (tol.arrangement_cross_retries) and both are tried on it
    crossings = [tol.arrangement_cross, *(tol.arrangement_cross_retries if arranged else ())]
    last_error = MeshingError("no mesher was run")
    tried = [cfg.algorithm] if cfg.fallback in ("none", cfg.algorithm) else [cfg.algorithm, cfg.fallback]
    for attempt, cross in enumerate(crossings):
        failed: list[str] = []
        raw = None
        if arranged:
            if attempt:
                log.info("mesh: no mesh of the arrangement; making it again with a %g mm crossing", cross)
            try:
                arrange(cross)
            except MeshingError as e:  # this crossing's arrangement is not closed: the next one may be
                last_error = e
                report.setdefault("arrangement_retries", []).append({"cross_mm": cross, "failed": e.message})
                continue
        for algorithm in tried:
            try:
                raw = first_mesh(algorithm)
                break
            except MeshingError as e:
                log.info("mesh: %s failed (%s)", algorithm, e.message)
                failed.append(e.message)
                last_error = e
        if raw is not None:
            break
        report.setdefault("arrangement_retries", []).append({"cross_mm": cross, "failed": failed[-1]})
    if raw is None:
        if arranged:
            tried = [*tried, f"arrangements crossing {' / '.join(f'{c:g}' for c in crossings)} mm"]
        raise _mesher_failure(surfaces, tried, last_error) from None
    first_algorithm = algorithm
    if arranged:
        report["arrangement_cross_mm"] = cross
    primary_failed = None
    if failed:  # the first algorithm failed, its fallback meshed
        primary_failed = failed[0]
        report["fallback"] = {"algorithm": cfg.fallback, "kept": True, cfg.algorithm + "_failed": failed[0]}
    if arranged:
        for n, mv in report["arrangement_moves"].items():
            warnings.append(
                f"structure '{n}': {mv['vertices_moved']} vertices moved by up to {mv['max_move_mm']:.2f} mm where it "
                "touches or grazes another structure, so that the two share one interface (mesh summary: "
                "arrangement_moves)"
            )

    # The chain, each link tried only while poor tets are left, the best mesh kept (fewer poor tets, then the
    # larger minimum dihedral): gmsh + repair -> the fallback algorithm + repair -> MMG + gmsh + repair ->
    # the fallback algorithm on MMG's surfaces.  A first mesh far from the targets (more than
    # tol.adapt_poor_tets poor tets: contour nodes across a narrow gap) goes to MMG at once.
    def score(r_):
        return (r_.bad_after, -r_.min_dihedral_after)

    raw_poor = meshrepair.poor_count(raw[0], raw[1])
    adapt_first = cfg.adapt == "always" or (cfg.adapt == "auto" and raw_poor > tol.adapt_poor_tets)
    kept = None  # (mesh, repair report, arrangement of its surface triangles or None, adapted?)
    if not adapt_first:
        kept = (*repaired(raw), arr, False)

    def poor_left() -> bool:
        return kept is None or (kept[1] is not None and kept[1].bad_after > 0)

    def outside_targets() -> bool:
        if kept is None:
            return True
        return bool(quality.outside_targets(quality.metrics(kept[0][0], kept[0][1])).any())

    def consider(name: str, cand) -> None:
        nonlocal kept
        better = kept is None or cand[1] is None or kept[1] is None or score(cand[1]) < score(kept[1])
        if better:
            kept = cand
        log.info(
            "mesh: %s leaves %s poor tets: %s",
            name,
            cand[1].bad_after if cand[1] is not None else "(no repair)",
            "kept" if better else "not kept",
        )

    fallback_ok = primary_failed is None and cfg.fallback not in ("none", cfg.algorithm) and cfg.repair

    def try_fallback() -> None:
        # The advancing front leaves a small region nearly empty of nodes (the prostate alone: a few interior
        # nodes), and tets spanning it between four surface nodes are beyond local repair; the same
        # surfaces meshed by the fallback algorithm are kept instead when that is better.
        before = kept[1].bad_after
        try:
            cand = (*volume_mesh(cfg.fallback), arr, False)
        except MeshingError as e:  # the fallback failing leaves the first mesh, poor tets and all
            log.info("mesh: the %s fallback failed (%s); keeping %s", cfg.fallback, e.message, cfg.algorithm)
            report["fallback"] = {"algorithm": cfg.fallback, "kept": False, "failed": e.message}
        else:
            consider(cfg.fallback, cand)
            report["fallback"] = {
                "algorithm": cfg.fallback,
                "poor_tets": cand[1].bad_after,
                "kept": kept is cand,
                "poor_tets_of_" + cfg.algorithm: before,
            }

    if not adapt_first and poor_left() and fallback_ok:
        try_fallback()
    if cfg.adapt != "never" and poor_left() and (adapt_first or cfg.adapt == "auto"):
        # MMG at each ridge angle in turn while tets outside the targets are left: its default keeps the creases
        # a contact rim's wedge closing leaves, a wider one smooths them (more nodes, so only where needed)
        attempts: list[dict] = []
        chosen: tuple[dict, int] | None = None
        ridges = tol.adapt_ridge_angles
        # two structures in contact (not one nested in the other): their rim's creases are what the wider angle
        # smooths, and the default angle left 2-5x the poor tets on every such case (benchmarks/
        # results_mesh_cases.md, results_anatomy.md), so the wider one goes first, the default only if it fails
        contact = arr is not None and any(
            p.inner
            and p.outer
            and inside.get(names[p.inner - 1]) != names[p.outer - 1]
            and inside.get(names[p.outer - 1]) != names[p.inner - 1]
            for p in arr.patches
        )
        if contact:
            ridges = tuple(reversed(ridges))
        for ridge in ridges:
            if attempts and (not outside_targets() or (contact and "failed" not in attempts[-1])):
                break  # a wider ridge angle costs nodes: only for tets outside the targets, not the window
            try:
                a_mesh, a_rep, a_arr, adapt_info = adapted(raw, first_algorithm, ridge)
            except MeshingError as e:
                log.info("mesh: the MMG remeshing (ridges %g deg) failed (%s)", ridge, e.message)
                attempts.append({"ridge_angle_deg": ridge, "kept": False, "failed": e.message})
                continue
            before = kept[1].bad_after if kept is not None and kept[1] is not None else None
            cand = (a_mesh, a_rep, a_arr, True)
            if kept is None and a_rep is not None and a_rep.bad_after > raw_poor and cfg.adapt == "auto":
                kept = (*repaired(raw), arr, False)  # MMG made it worse (a urethra wider than the apex)
            consider(f"MMG (ridges {ridge:g} deg)", cand)
            adapt_info.update(
                ridge_angle_deg=ridge,
                kept=kept is cand,
                poor_tets=a_rep.bad_after if a_rep is not None else None,
                poor_tets_gmsh_unrepaired=raw_poor,
                poor_tets_before=before,
            )
            if kept is cand:
                if chosen is not None:
                    chosen[0]["kept"] = False
                chosen = (adapt_info, len(mmg_surfaces) - 1)
            attempts.append(adapt_info)
        summary = [{k: a.get(k) for k in ("ridge_angle_deg", "nodes", "poor_tets", "kept", "failed")} for a in attempts]
        summary = [{k: v for k, v in a.items() if v is not None} for a in summary]
        ok = [a for a in attempts if "failed" not in a]
        report["adapt"] = dict(chosen[0] if chosen is not None else (ok[0] if ok else attempts[-1]), attempts=summary)
        if chosen is not None and poor_left() and cfg.fallback not in ("none", first_algorithm) and cfg.repair:
            adapt_info = report["adapt"]
            try:
                cand2 = (*on_mmg_surfaces(*mmg_surfaces[chosen[1]], cfg.fallback), kept[2], True)
            except MeshingError as e:
                log.info("mesh: %s on MMG's surfaces failed (%s)", cfg.fallback, e.message)
            else:
                consider(f"{cfg.fallback} on MMG's surfaces", cand2)
                adapt_info.update(fallback=cfg.fallback, fallback_poor_tets=cand2[1].bad_after)
                adapt_info["fallback_kept"] = kept is cand2
    if kept is None:  # MMG failed where it went first: gmsh's repair, then the fallback algorithm
        kept = (*repaired(raw), arr, False)
        if poor_left() and fallback_ok:
            try_fallback()
    (pts, tets, region, tris), rep, mesh_arr, _ = kept
    if rep is not None:
        report["repair"] = rep.as_dict()
    if rep is not None and rep.bad_after:
        tried = report.get("fallback", {}).get("algorithm")
        mmg = "adapt" in report and "failed" not in report["adapt"]
        aspect = float(quality.metrics(pts, tets)["aspect_ratio"].max())
        if mmg:
            where = (
                "Such tets lie where structures touch or leave one another at a grazing angle (the rims of a "
                "contact patch, a urethra wider than the gland's apex), which MMG's remeshing keeps as drawn; "
                "check quality.html before simulating, and the contours there"
            )
        else:
            where = (
                "Such tets lie along kept surfaces whose contour nodes are too far apart for the space around them "
                '(a nearby structure or box face); set mesh.adapt = "auto" or "always" (MMG remeshes the surfaces '
                "to the gaps), or lower cull.threshold, and check quality.html before simulating"
            )
        warnings.append(
            f"{rep.bad_after} tet{'s are' if rep.bad_after > 1 else ' is'} still outside the repair window "
            f"({tol.repair_min_dihedral:g}-{tol.repair_max_dihedral:g} deg dihedral, aspect ratio "
            f"{tol.repair_max_aspect:g}) after the repair"
            + (f", the {tried} fallback" if tried else "")
            + (" and MMG's remeshing" if mmg else "")
            + f": dihedral {rep.min_dihedral_after:.1f}-{rep.max_dihedral_after:.1f} deg, aspect ratio up to "
            f"{aspect:.1f}. " + where
        )
    if corridor_info:
        report["needle_corridor"] = corridor_info
    if grown:
        report["box_grown_mm"] = grown
    if mesh_arr is None:
        interfaces = {n: tris[1 + i] for i, n in enumerate(names)}
    elif mesh_arr is arr:
        interfaces = {
            n: np.concatenate(
                [tris[1 + k] for k, p in enumerate(arr.patches) if p.origin == n] or [np.zeros((0, 3), np.int64)]
            )
            for n in names
        }
    else:  # MMG's patches: each structure's whole boundary (a contact patch belongs to both structures)
        interfaces = {
            n: np.concatenate([tris[1 + k] for k in ks] or [np.zeros((0, 3), np.int64)])
            for n, ks in arrangement.structure_surfaces(mesh_arr, inside).items()
        }
        # against the surfaces MMG was given (the tiled ones, or their arrangement where structures touch) and
        # against the tiled surfaces as tile resolved them (the arrangement's moves included)
        raw_arr, _ = arrangement.from_mesh(raw[0], *mmgio.boundary_faces(raw[1], raw[2]), ("box",) + tuple(names))
        given = arrangement.structure_surfaces(raw_arr, inside)
        report["adapt"]["surfaces"] = {}
        for s_ in surfaces.surfaces:
            n = s_.name
            if not len(interfaces[n]) or not given[n]:
                continue
            ref = _compact(raw[0], np.concatenate([raw_arr.patches[k].tris for k in given[n]]))
            dev = _surface_deviation(_compact(pts, interfaces[n]), ref)
            dev["hausdorff_to_tiled_mm"] = _surface_deviation(_compact(pts, interfaces[n]), (s_.vertices, s_.faces))[
                "hausdorff_mm"
            ]
            report["adapt"]["surfaces"][n] = dev
    report["regions"] = _region_volumes(pts, tets, region, ("box",) + tuple(names), surfaces, inside)
    materials = dict(cfg.materials)
    region_names = ("box",) + tuple(names)
    fixed, report["support"] = fixed_nodes(pts, interfaces, box, cfg, names[0], tets, region, region_names)
    seconds = time.perf_counter() - t0
    log.info("mesh: %d nodes, %d tets in %.2f s", len(pts), len(tets), seconds)
    return MeshResult(
        points=pts,
        tets=tets.astype(np.int64),
        region=region.astype(np.int32),
        region_names=region_names,
        region_materials=tuple(materials[n] for n in region_names),
        interfaces=tuple(interfaces.items()),
        fixed=fixed.astype(np.int64),
        box=box,
        surface_report=report,
        seconds=seconds,
        warnings=tuple(warnings),
    )
