"""MMG remeshing (pipeline/adapters/mmgio.py) and the repair's sliding surface nodes (meshrepair, slide=True):
the size map on a lattice with a known gap, the closest-point projection against trimesh's, MMG's errors as
ours, and the sample and the Eclipse phantom built through MMG end to end."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import build_eclipse

from brachyprep.pipeline.adapters import mmgio
from brachyprep.pipeline.engine.build import build
from brachyprep.pipeline.geometry import quality, surfcheck
from brachyprep.runtime.errors import MeshingError
from brachyprep.runtime.geometry import right_handed, signed_volumes
from brachyprep.samples.generate import sample_dir


def lattice(nx: int, ny: int, nz: int, h: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box of nx x ny x nz cubes of edge h (mm), six tets each; returns points, tets, and each tet's layer."""
    g = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij"), -1)
    pts = g.reshape(-1, 3).astype(float) * h

    def vid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    tets, layer = [], []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [vid(i + a, j + b, k + d) for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                # Kuhn's six tets along the main diagonal c[0] -> c[7]
                for path in ((1, 3), (1, 5), (2, 3), (2, 6), (4, 5), (4, 6)):
                    a, b = path
                    tets.append([c[0], c[a], c[a | b], c[7]])
                    layer.append(k)
    T, _ = right_handed(pts, np.array(tets), degenerate=0.0)
    return pts, T, np.array(layer)


def test_the_size_map_follows_the_gap_between_two_structures():
    """Two slabs (regions 1 and 2) with a 1 mm layer of box between them: the nodes on their facing surfaces
    get gap_factor x 1 mm, the nodes away from every gap keep their region's size, and nothing goes below
    min_size."""
    pts, tets, layer = lattice(8, 8, 5)
    region = np.select([layer == 1, layer == 3], [1, 2], 0)  # slabs at z 1..2 and 3..4 mm: a 1 mm gap
    sizes = np.array([14.0, 7.0, 10.0])
    h = mmgio.size_map(pts, tets, region, sizes, gap_factor=1.5, min_size=0.5)
    z = pts[:, 2]
    facing = (np.isclose(z, 2.0) | np.isclose(z, 3.0)) & (pts[:, 0] > 0) & (pts[:, 0] < 8)
    assert np.allclose(h[facing], 1.5)  # 1.5 x the 1 mm gap
    assert np.all(h[np.isclose(z, 1.0)] <= 1.5 * 2.0 + 1e-9)  # the slab's far side: 2 mm from the other slab
    none = mmgio.size_map(pts, tets, region, sizes, gap_factor=0.0, min_size=0.5)
    assert np.allclose(none[np.isclose(z, 2.0)], 7.0) and np.allclose(none[np.isclose(z, 3.0)], 10.0)
    tight = mmgio.size_map(pts, tets, region, sizes, gap_factor=0.1, min_size=0.5)
    assert tight.min() == pytest.approx(0.5)


def test_boundary_faces_are_the_interfaces_and_the_box_oriented_outward():
    pts, tets, layer = lattice(3, 3, 3)
    region = (layer == 1).astype(int)
    tris, inner, outer = mmgio.boundary_faces(tets, region)
    box = outer < 0
    assert box.sum() == 6 * 9 * 2  # the cube's six faces, 18 triangles each
    assert np.all(inner[~box] == 1) and np.all(outer[~box] == 0) and (~box).sum() == 2 * 9 * 2
    # outward from the inner region: the box's faces point away from the cube's centre
    p = pts[tris[box]]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.einsum("mi,mi->m", n, p.mean(axis=1) - pts.mean(axis=0)) > 0)


def test_the_closest_point_on_triangles_matches_trimesh():
    import trimesh

    rng = np.random.default_rng(4)
    for _ in range(50):
        tri = rng.normal(size=(7, 3, 3)) * 3.0
        x = rng.normal(size=3) * 4.0
        ours = surfcheck.closest_points(x[None], tri[None])[0]
        theirs = trimesh.triangles.closest_point(tri, np.repeat(x[None], len(tri), axis=0))
        best = theirs[np.argmin(np.linalg.norm(theirs - x, axis=1))]
        assert np.linalg.norm(ours - x) == pytest.approx(np.linalg.norm(best - x), abs=1e-9)


def _grid_surface(bump: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray, int]:
    """A 4 x 4 mm grid of unit squares in z = 0, two triangles each, its middle node moved to ``bump`` (mm)."""
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="ij"), -1).reshape(-1, 2)
    P = np.c_[g, np.zeros(len(g))]
    tris = []
    for i in range(4):
        for j in range(4):
            a, b, c, d = i * 5 + j, (i + 1) * 5 + j, (i + 1) * 5 + j + 1, i * 5 + j + 1
            tris += [[a, b, c], [a, c, d]]
    P[12] = bump
    return P, np.array(tris), 12


def test_a_node_that_makes_a_needle_triangle_may_slide_and_a_real_crease_pins_it():
    """The node nearly on a mesh edge (0.05 mm in, 0.05 mm up) makes a 2.5 deg needle whose normal turns by
    more than the 30 deg feature angle: that edge is no feature, so the node may slide off it (before, it pinned
    itself there: a contact rim's poor tets on the Eclipse phantom).  A 0.6 mm bump with no needle stays a
    feature."""
    from brachyprep.pipeline.geometry import meshrepair

    P, tris, v = _grid_surface((2.0, 1.05, 0.05))
    assert surfcheck.triangle_min_angles(P, tris[np.any(tris == v, axis=1)]).min() < 3.0
    assert meshrepair._Slider(P, tris, np.zeros(0, np.int64)).free[v]
    P, tris, v = _grid_surface((2.0, 2.0, 0.6))
    assert not meshrepair._Slider(P, tris, np.zeros(0, np.int64)).free[v]


def test_mmg_errors_are_ours():
    pts, tets, layer = lattice(2, 2, 2)
    with pytest.raises(MeshingError, match="MMG could not remesh"):
        mmgio.adapt(pts, tets, (layer == 1).astype(int), np.ones(3), hausdorff=1.0, gradation=1.3)


def _poor(m) -> int:
    q = quality.metrics(m.points, m.tets)
    return int(np.sum((q["min_dihedral"] < 15.0) | (q["max_dihedral"] > 150.0) | (q["aspect_ratio"] > 10.0)))


def test_the_sample_through_mmg_meets_the_targets_on_its_surfaces(tmp_path):
    """mesh.adapt = "always": every structure remeshed by MMG, its nodes put back on the tiled surfaces and
    each region given back the volume the new chords cut off, then meshed again by gmsh and repaired with
    sliding surface nodes.  Conforming, every target met, each surface within 1 mm of its tiled surface both
    ways, and each structure's volume as the first mesh had it (within 0.1 %)."""
    res = build(sample_dir(), outdir=tmp_path, until="renumber", scene_overrides={"mesh": {"adapt": "always"}})
    m = res.artifacts["renumber"]
    rep = res.artifacts["mesh"].surface_report
    assert rep["adapt"]["kept"] and _poor(m) == 0
    assert all(c["conforming"] for c in m.conformity.values()) and np.all(signed_volumes(m.points, m.tets) > 0)
    assert set(rep["adapt"]["surfaces"]) == {"prostate", "urethra", "rectum"}
    for name, dev in rep["adapt"]["surfaces"].items():
        assert dev["hausdorff_mm"] < 1.0 and dev["hausdorff_to_tiled_mm"] < 1.0, (name, dev)
    assert all(abs(v) < 0.1 for v in rep["adapt"]["volume_change_pct"].values()), rep["adapt"]["volume_change_pct"]
    # the urethra's bound follows its thickness (3 V / A), the others are capped by mesh.hausdorff
    hb = rep["adapt"]["hausdorff_bound_mm"]
    assert hb["prostate"] == 1.0 and 0.5 < hb["urethra"] < 1.0  # 0.3 x 2.7 mm


def test_mmg_surfaces_stay_on_the_tiled_ones(tmp_path):
    """The prostate alone without the fallback algorithm goes to MMG; its surface nodes are put back on the
    tiled surface, so the adapted capsule stays within a millimetre of it (both ways) and keeps its volume."""
    over = {
        "structures": {"urethra": {"aliases": ["absent-1"]}, "rectum": {"aliases": ["absent-2"]}},
        "mesh": {"fallback": "none"},
    }
    res = build(sample_dir(), outdir=tmp_path, until="renumber", scene_overrides=over)
    rep = res.artifacts["mesh"].surface_report["adapt"]
    assert rep["kept"] and rep["projected_max_mm"] > 0.1  # MMG's nodes were off the facets, and came back
    dev = rep["surfaces"]["prostate"]
    assert dev["hausdorff_mm"] < 1.0 and abs(dev["volume_change_pct"]) < 2.0, dev
    assert _poor(res.artifacts["renumber"]) == 0


@pytest.mark.slow
def test_the_eclipse_phantom_meets_every_target_at_the_default_scene(tmp_path):
    """PTV and rectum 1.3 mm apart, culled at the thesis's 5 mm: gmsh's first mesh has ~380 tets outside the
    repair window, so it goes to MMG at once, whose surfaces are graded to the gap; the result meets every
    target in well under half the nodes culling at 2 mm needed."""
    res = build_eclipse(tmp_path)
    m = res.artifacts["renumber"]
    rep = res.artifacts["mesh"].surface_report
    assert rep["adapt"]["kept"] and rep["adapt"]["poor_tets_gmsh_unrepaired"] > 100
    assert _poor(m) == 0 and all(c["conforming"] for c in m.conformity.values())
    assert not any("repair window" in w for w in res.artifacts["mesh"].warnings)
    assert len(m.points) < 3056  # culling at 2 mm: 3056 nodes
    for name, dev in rep["adapt"]["surfaces"].items():
        assert dev["hausdorff_mm"] < 1.5 and abs(dev["volume_change_pct"]) < 2.0, (name, dev)
    assert [a["ridge_angle_deg"] for a in rep["adapt"]["attempts"]] == [45.0]  # no poor tets left: one MMG run


@pytest.mark.slow
def test_the_touching_bladder_rim_mends_with_mmg_smoothing_the_creases(tmp_path):
    """The Eclipse Bladder touches the PTV: MMG at its default ridge angle (45 deg) kept the creases the wedge
    closing leaves near the contact rim, and 19-21 tets poor there; at 80 deg it smooths them, so a contact goes
    to 80 deg first and only there (one MMG run), and with the repair's rim slides and flips 3 tets are left
    (benchmarks/results_mesh_cases.md), conforming, the box's 90 deg edges kept."""
    res = build_eclipse(tmp_path, '[structures.bladder]\naliases = ["Bladder"]\nmaterial = "tissue"\n')
    m = res.artifacts["renumber"]
    rep = res.artifacts["mesh"].surface_report["adapt"]
    assert [a["ridge_angle_deg"] for a in rep["attempts"]] == [80.0] and rep["kept"]
    assert _poor(m) <= 3 and all(c["conforming"] for c in m.conformity.values())
    lo, hi = res.artifacts["mesh"].box
    on_box = np.isclose(m.points, lo).any(axis=1) | np.isclose(m.points, hi).any(axis=1)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    assert on_box.sum() > 8 and all(np.isclose(m.points, c).all(axis=1).any() for c in corners)  # box kept


def _ring_tets(height: float, radius: float = 1.0):
    th = np.radians([90.0, 210.0, 330.0])
    ring = np.c_[radius * np.cos(th), radius * np.sin(th), np.zeros(3)]
    return np.vstack([ring, [[0.0, 0.0, height], [0.0, 0.0, -height]]])


def test_the_repair_flips_three_tets_around_a_long_edge_into_two_and_two_flat_ones_into_three():
    """3-2: three tets around a 4 mm edge through a 1 mm ring have 152 deg at the ring's edges; the two on the
    ring's face have 66-76 deg.  2-3: two flat tets on a 3.5 mm face (16.7 / 151 deg) become three around the
    edge joining their apexes (33 / 120 deg).  Neither flip is undone, and none crosses a surface face."""
    from brachyprep.pipeline.geometry import meshrepair

    P = _ring_tets(2.0)
    T, _ = right_handed(P, np.array([[0, 1, 3, 4], [1, 2, 3, 4], [2, 0, 3, 4]]))
    assert quality.metrics(P, T)["max_dihedral"].max() > 150.0
    old, new = meshrepair._flip_one(P, T, np.zeros(3, int), 0, set(), set())
    assert sorted(old) == [0, 1, 2] and len(new) == 2
    q = quality.metrics(P, new)
    assert q["min_dihedral"].min() > 60.0 and q["max_dihedral"].max() < 80.0
    assert np.isclose(np.abs(signed_volumes(P, new)).sum(), np.abs(signed_volumes(P, T)).sum())
    assert meshrepair._flip_one(P, new, np.zeros(2, int), 0, set(), set()) is None
    # the shared ring edge a surface edge: no 3-2 flip around it (every edge of the star is on the surface here)
    edges = {(min(a, b), max(a, b)) for t in T for a in t for b in t if a != b}
    assert meshrepair._flip_one(P, T, np.zeros(3, int), 0, edges, set()) is None

    P = _ring_tets(0.3, radius=2.0)
    T, _ = right_handed(P, np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))
    old, new = meshrepair._flip_one(P, T, np.zeros(2, int), 0, set(), set())
    assert len(new) == 3 and quality.metrics(P, new)["min_dihedral"].min() > 33.0
    assert np.all(signed_volumes(P, new) > 0)
    assert meshrepair._flip_one(P, T, np.zeros(2, int), 0, set(), {(0, 1, 2)}) is None  # a surface face
    assert meshrepair._flip_one(P, T, np.array([0, 1]), 0, set(), set()) is None  # two regions


def test_a_node_on_a_rim_slides_along_the_rim_only():
    """A node where three patches meet (a contact rim: each of its curve edges on three triangles) is pinned
    for sliding within a surface but may slide along its curve, between its two curve neighbours, and stays on
    the curve as it was handed in."""
    from brachyprep.pipeline.geometry import meshrepair

    # three half-planes (fans) meeting along the x axis: the curve 0-1-2 (nodes at x = 0, 1, 2)
    P = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [1.0, 1, 0], [1.0, -0.5, 0.87], [1.0, -0.5, -0.87]])
    tris = np.array([[0, 1, 3], [1, 2, 3], [0, 1, 4], [1, 2, 4], [0, 1, 5], [1, 2, 5]])
    s = meshrepair._Slider(P, tris, np.zeros(0, np.int64))
    assert not s.free[1] and s.curve[1] in ((0, 2), (2, 0)) and 0 not in s.curve  # 0 and 2: one curve edge
    x = meshrepair._on_segments(np.array([1.4, 0.3, 0.2]), P[[0, 1]], P[[1, 2]])
    assert np.allclose(x, [1.4, 0.0, 0.0])
