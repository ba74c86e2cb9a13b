"""Stages mesh and renumber, and the quality metrics module."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from helpers import build_eclipse

from brachyprep.pipeline.engine.build import build
from brachyprep.pipeline.geometry import meshrepair, quality
from brachyprep.pipeline.stages.mesh import MeshConfig, box_bounds, fixed_nodes
from brachyprep.pipeline.stages.renumber import bandwidth, node_elements, rcm_order, right_handed
from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
from brachyprep.runtime.errors import ConfigError, MeshingError
from brachyprep.runtime.tolerances import tol
from brachyprep.samples.generate import sample_dir

REGULAR = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
CORNER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)


# ----------------------------------------------------------------------------- quality metrics


def test_regular_tetrahedron_metrics():
    m = quality.metrics(REGULAR, np.array([[0, 2, 1, 3]]))
    assert m["aspect_ratio"][0] == pytest.approx(np.sqrt(6))  # 2.449...
    assert m["radius_edge"][0] == pytest.approx(np.sqrt(6) / 4)  # 0.612...
    assert m["min_dihedral"][0] == pytest.approx(np.degrees(np.arccos(1 / 3)))  # 70.53
    assert m["max_dihedral"][0] == pytest.approx(70.528779, abs=1e-5)
    assert m["volume"][0] == pytest.approx(8 / 3)


def test_corner_tetrahedron_by_hand():
    m = quality.metrics(CORNER, np.array([[0, 1, 2, 3]]))
    assert m["volume"][0] == pytest.approx(1 / 6)
    assert m["min_dihedral"][0] == pytest.approx(np.degrees(np.arccos(1 / np.sqrt(3))))  # 54.74
    assert m["max_dihedral"][0] == pytest.approx(90.0)
    r_in = 0.5 / (1.5 + np.sqrt(3) / 2)
    assert m["aspect_ratio"][0] == pytest.approx(np.sqrt(2) / (2 * r_in))
    assert m["radius_edge"][0] == pytest.approx(np.sqrt(3) / 2)


def test_sliver_is_flagged():
    sliver = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, 0.4, 0.01]], float)
    m = quality.metrics(sliver, np.array([[0, 1, 2, 3]]))
    assert m["min_dihedral"][0] < 2.0 and m["max_dihedral"][0] > 175.0
    assert m["aspect_ratio"][0] > 50
    both = np.vstack([sliver, REGULAR + 5.0])
    q = quality.metrics(both, np.array([[0, 1, 2, 3], [4, 6, 5, 7]]))
    assert quality.outside_targets(q).tolist() == [True, False]  # the regular tet meets every target


def test_histogram_tables_use_the_thesis_bins():
    t = quality.histogram_table(np.array([2.449, 2.449, 12.0, 20.0]), quality.ASPECT_BINS)
    assert [r["range"] for r in t] == ["1.1547-2", "2-2.5", "2.5-3", "3-4", "4-6", "6-10", "10-15", ">15"]
    assert [r["count"] for r in t] == [0, 2, 0, 0, 0, 0, 1, 1]
    assert len(quality.histogram_table(np.array([0.6]), quality.RADIUS_EDGE_BINS)) == 12


def test_face_owners_and_conformity_on_two_tets():
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    own = quality.face_owners(tets, np.array([[1, 2, 3], [0, 1, 2]]))
    assert own.tolist() == [[0, 1], [0, -1]]
    conf = quality.conformity(tets, np.array([1, 0]), {"s": np.array([[3, 2, 1]])}, {"s": 1})
    assert conf["s"]["conforming"]


# ----------------------------------------------------------------------------- renumbering


def _grid_mesh(n=4):
    import scipy.spatial

    g = np.stack(np.meshgrid(*(np.arange(n, dtype=float),) * 3, indexing="ij"), -1).reshape(-1, 3)
    g += np.random.default_rng(0).uniform(-0.1, 0.1, g.shape)
    return g, scipy.spatial.Delaunay(g).simplices.astype(np.int64)


def test_every_element_inverted_is_flipped_back():
    pts, tets = _grid_mesh()
    tets, _ = right_handed(pts, tets)
    inverted = tets[:, [0, 1, 3, 2]]  # fTetWild's convention: all negative
    assert np.all(quality.signed_volumes(pts, inverted) < 0)
    fixed, flipped = right_handed(pts, inverted)
    assert flipped == len(tets)
    assert np.all(quality.signed_volumes(pts, fixed) > 0)
    assert np.array_equal(fixed, tets)


def test_mixed_orientation_and_degenerate_element():
    pts, tets = _grid_mesh()
    tets, _ = right_handed(pts, tets)
    mixed = tets.copy()
    mixed[::3] = mixed[::3][:, [1, 0, 2, 3]]
    fixed, flipped = right_handed(pts, mixed)
    assert flipped == len(tets[::3]) and np.all(quality.signed_volumes(pts, fixed) > 0)
    flat = np.vstack([pts, [[0.5, 0.5, 0.0], [1.5, 0.5, 0.0]]])
    bad = np.vstack([tets, [[0, 1, len(pts), len(pts) + 1]]])  # four points on z = 0: zero volume
    flat[0], flat[1] = [0, 0, 0], [1, 0, 0]
    with pytest.raises(MeshingError, match=r"1 degenerate tetrahedra \(near-zero volume\), e\.g\. element \d+"):
        right_handed(flat, bad)


def test_the_mesher_output_order_is_canonical_and_keeps_orientation():
    """gmsh orders its elements by memory address: any even permutation of a tet's nodes and any row order
    give the same canonical rows, with each tet's signed volume and each triangle's normal kept."""
    from brachyprep.pipeline.adapters.gmshio import _canonical_rows
    from brachyprep.runtime.geometry import signed_volumes

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(40, 3))
    tets = np.array([rng.choice(40, 4, replace=False) for _ in range(60)])
    perms = np.array(list(itertools.permutations(range(4))))
    even = perms[[sum(p[i] > p[j] for i in range(4) for j in range(i + 1, 4)) % 2 == 0 for p in perms]]
    shuffled = tets[np.arange(60)[:, None], even[rng.integers(0, len(even), 60)]][rng.permutation(60)]
    a, b = _canonical_rows(tets), _canonical_rows(shuffled)
    assert np.array_equal(a, b)
    assert np.all(a[:, 0] == a.min(axis=1)) and np.all(a[:, 1] == a[:, 1:].min(axis=1))
    vol = dict(zip(map(lambda t: frozenset(t.tolist()), tets), np.sign(signed_volumes(pts, tets))))
    assert all(np.sign(v) == vol[frozenset(t.tolist())] for t, v in zip(a, signed_volumes(pts, a)))
    tris = tets[:, :3]
    rolled = np.roll(tris, 1, axis=1)[::-1]
    assert np.array_equal(_canonical_rows(tris), _canonical_rows(rolled))
    n = np.cross(pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]])
    c = _canonical_rows(tris)
    m = np.cross(pts[c[:, 1]] - pts[c[:, 0]], pts[c[:, 2]] - pts[c[:, 0]])
    key = {tuple(sorted(t)): v for t, v in zip(tris.tolist(), n)}
    assert all(np.allclose(key[tuple(sorted(t))], v) for t, v in zip(c.tolist(), m))


def test_rcm_reduces_bandwidth_and_node_elements_csr():
    pts, tets = _grid_mesh(5)
    shuffle = np.random.default_rng(1).permutation(len(pts))
    inv = np.argsort(shuffle)
    shuffled = inv[tets]
    perm = rcm_order(len(pts), shuffled)
    new = np.argsort(perm)[shuffled]
    assert bandwidth(new) < bandwidth(shuffled) / 2
    indptr, idx = node_elements(len(pts), new)
    for node in (0, 17, len(pts) - 1):
        expect = np.nonzero((new == node).any(axis=1))[0]
        assert idx[indptr[node] : indptr[node + 1]].tolist() == expect.tolist()


# ----------------------------------------------------------------------------- the sample


def test_sample_mesh_meets_the_quality_targets(sample_build):
    """The mesh quality targets at the default sizes (the thesis's GiD mesh: 570 nodes, 9.94 / 159.49
    degrees, aspect ratio up to 15); the margins are what the mesh must keep, not its exact values.
    The node budget is the next test: the default box grading (40 mm far) keeps accuracy instead."""
    m = sample_build.artifacts["renumber"]
    assert m.region_names == ("box", "prostate", "urethra", "rectum")
    assert all(np.sum(m.region == i) > 50 for i in range(4))
    assert all(c["conforming"] for c in m.conformity.values())
    v = quality.signed_volumes(m.points, m.tets)
    L = quality.edge_lengths(m.points, m.tets).mean(axis=1)
    assert np.all(v > tol.degenerate_tet * L**3)  # right-handed, none degenerate
    s = quality.summary(m.points, m.tets)
    assert len(m.points) <= 700  # measured 679; the uniform 14 mm box of the thesis gives 1026
    assert s["dihedral_min_deg"] >= 15.0 and s["dihedral_max_deg"] <= 150.0
    assert s["aspect_ratio_max"] <= 10.0
    assert m.bandwidth_after < m.bandwidth_before / 2
    # the tiled prostate surface is kept: its nodes are the culled contour nodes
    report = sample_build.artifacts["mesh"].surface_report
    assert report["prostate"]["hausdorff_mm"] == 0.0 and report["prostate"]["volume_change_pct"] == 0.0
    # the repair had work to do (gmsh alone leaves wedges at the urethra) and finished it
    assert report["repair"]["bad_before"] > 0 and report["repair"]["bad_after"] == 0


def test_the_600_node_budget_with_the_coarser_box(tmp_path):
    """box.far_element_size = 60 mm meets every mesh quality target, the node budget included (at a
    displacement-error cost the bench's box-grading sweep reports)."""
    res = build(sample_dir(), outdir=tmp_path, until="renumber", scene_overrides={"box": {"far_element_size": 60.0}})
    m = res.artifacts["renumber"]
    s = quality.summary(m.points, m.tets)
    assert len(m.points) <= 600
    assert s["dihedral_min_deg"] >= 15.0 and s["dihedral_max_deg"] <= 150.0 and s["aspect_ratio_max"] <= 10.0
    assert all(c["conforming"] for c in m.conformity.values())


def test_the_prostate_alone_falls_back_to_delaunay_and_meets_the_targets(tmp_path):
    """The thesis's own case.  The advancing front leaves the 42 mm gland nearly empty of nodes, with
    tets spanning it between four capsule nodes that the repair cannot fix (measured: 12 left, 11.2 deg);
    the Delaunay mesh of the same surfaces, repaired, is kept instead and meets every target."""
    over = {"structures": {"urethra": {"aliases": ["absent-1"]}, "rectum": {"aliases": ["absent-2"]}}}
    res = build(sample_dir(), outdir=tmp_path, until="renumber", scene_overrides=over)
    fb = res.artifacts["mesh"].surface_report["fallback"]
    assert fb["algorithm"] == "delaunay" and fb["kept"] and fb["poor_tets_of_frontal"] > 0 and fb["poor_tets"] == 0
    m = res.artifacts["renumber"]
    s = quality.summary(m.points, m.tets)
    assert m.region_names == ("box", "prostate")
    assert len(m.points) <= 570  # the thesis's count for this case
    assert s["dihedral_min_deg"] >= 15.0 and s["dihedral_max_deg"] <= 150.0 and s["aspect_ratio_max"] <= 10.0
    assert all(c["conforming"] for c in m.conformity.values())
    assert "adapt" not in res.artifacts["mesh"].surface_report  # the cheaper link sufficed
    none = build(
        sample_dir(),
        outdir=tmp_path / "none",
        until="mesh",
        scene_overrides={**over, "mesh": {"fallback": "none", "adapt": "never"}},
    )
    assert "fallback" not in none.artifacts["mesh"].surface_report
    assert none.artifacts["mesh"].surface_report["repair"]["bad_after"] > 0
    # without the fallback algorithm, MMG is the next link: it meets the targets too
    mmg = build(
        sample_dir(), outdir=tmp_path / "mmg", until="renumber", scene_overrides={**over, "mesh": {"fallback": "none"}}
    )
    rep = mmg.artifacts["mesh"].surface_report
    assert rep["adapt"]["kept"] and rep["adapt"]["poor_tets"] == 0 and rep["adapt"]["poor_tets_before"] > 0
    s = quality.summary(mmg.artifacts["renumber"].points, mmg.artifacts["renumber"].tets)
    assert s["dihedral_min_deg"] >= 15.0 and s["dihedral_max_deg"] <= 150.0 and s["aspect_ratio_max"] <= 10.0
    assert all(c["conforming"] for c in mmg.artifacts["renumber"].conformity.values())


def test_repair_leaves_surfaces_regions_and_volumes_alone(tmp_path):
    """Without the repair gmsh's mesh has tets outside 16-148 degrees; repairing it removes them
    while every surface triangle, every region's volume and the conformity stay exactly as they were."""
    res = build(sample_dir(), outdir=tmp_path, until="mesh", scene_overrides={"mesh": {"repair": False}})
    m = res.artifacts["mesh"]
    assert "repair" not in m.surface_report
    d = quality.dihedral_angles(m.points, m.tets)
    assert np.sum((d.min(axis=1) < 15.0) | (d.max(axis=1) > 150.0)) > 0
    box_tris = _box_triangles(m)
    tris = [t for _, t in m.interfaces]
    P, T, R, rep = meshrepair.repair(m.points, m.tets, m.region, tris, box=m.box, box_tris=box_tris)
    assert rep.bad_before > 0 and rep.bad_after == 0 and rep.nodes_added > 0
    d2 = quality.dihedral_angles(P, T)
    assert d2.min() >= 15.0 and d2.max() <= 150.0
    assert np.all(quality.signed_volumes(P, T) > 0)
    surf = np.unique(np.concatenate([t.ravel() for t in tris]))
    assert np.array_equal(P[surf], m.points[surf])  # structure surfaces never move
    on_box = np.unique(box_tris)
    assert np.all(
        np.any(np.isclose(P[on_box], m.box[0]) | np.isclose(P[on_box], m.box[1]), axis=1)
    )  # box nodes stay on faces
    for i in range(len(m.region_names)):
        v0 = np.abs(quality.signed_volumes(m.points, m.tets[m.region == i])).sum()
        assert np.abs(quality.signed_volumes(P, T[R == i])).sum() == pytest.approx(v0, rel=1e-9)
    conf = quality.conformity(T, R, dict(m.interfaces), {n: i + 1 for i, n in enumerate(m.region_names[1:])})
    assert all(c["conforming"] for c in conf.values())
    assert np.all(quality.face_owners(T, box_tris)[:, 0] >= 0)  # each box triangle is still a face of a tet


def _box_triangles(m):
    """The box-face triangles of a mesh: tet faces owned by one tet, not on any structure surface."""
    faces = np.sort(np.concatenate([m.tets[:, f] for f in ([1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2])]), axis=1)
    uniq, count = np.unique(faces, axis=0, return_counts=True)
    return uniq[count == 1]


def test_fast_repair_angles_match_the_quality_module():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(200, 4, 3))
    flip = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) < 0
    p[flip, 2], p[flip, 3] = p[flip, 3].copy(), p[flip, 2].copy()
    pts, tets = p.reshape(-1, 3), np.arange(800).reshape(-1, 4)
    d = quality.dihedral_angles(pts, tets)
    aspect = quality.metrics(pts, tets)["aspect_ratio"]
    for k in range(0, 200, 7):
        lo, hi, asp = meshrepair._worst_of(p[k : k + 1], parts=True)
        assert lo == pytest.approx(d[k].min() - tol.repair_min_dihedral, abs=1e-9)
        assert hi == pytest.approx(tol.repair_max_dihedral - d[k].max(), abs=1e-9)
        assert asp == pytest.approx(tol.repair_aspect_weight * (tol.repair_max_aspect - aspect[k]), rel=1e-9)


def test_box_is_graded_and_grown_for_clearance(sample_build):
    m = sample_build.artifacts["mesh"]
    rectum = sample_build.artifacts["tile"].surface("rectum").vertices
    # the rectum lies 5 mm above the image's bottom edge: the box grows to keep 7.5 mm
    assert m.box[1, 1] == pytest.approx(rectum[:, 1].max() + 7.5)
    assert m.surface_report["box_grown_mm"] == {
        "ymax": pytest.approx(m.box[1, 1] - sample_build.artifacts["extract"].images.geometry.bounds()[1, 1])
    }
    tris = _box_triangles(m)
    e = np.linalg.norm(m.points[tris] - m.points[np.roll(tris, 1, axis=1)], axis=2).max(axis=1)
    c = m.points[tris].mean(axis=1)
    allv = np.concatenate([s.vertices for s in sample_build.artifacts["tile"].surfaces])
    dist = np.min(np.linalg.norm(c[:, None, :] - allv[None, :, :], axis=2), axis=1)
    near, far = dist < 12.0, dist > 30.0
    # 14 mm up to 5 mm from the structures, 40 mm beyond 30 mm, linear between: the faces nearest
    # the rectum (7.5 mm) get about 17 mm, the far ones twice that
    assert near.sum() >= 5 and far.sum() >= 5
    assert np.median(e[near]) < 0.7 * np.median(e[far]) and e.max() > 35.0


def test_ungraded_box_and_bad_grading_config(tmp_path):
    res = build(sample_dir(), outdir=tmp_path / "u", until="mesh", scene_overrides={"box": {"far_element_size": 14.0}})
    m = res.artifacts["mesh"]
    tris = _box_triangles(m)
    e = np.linalg.norm(m.points[tris] - m.points[np.roll(tris, 1, axis=1)], axis=2)
    assert np.percentile(e, 95) < 1.5 * 14.0
    # refused by the scene check, before any stage runs (nothing written)
    with pytest.raises(ConfigError, match=r"box.far_element_size = 10 mm is below box.element_size = 14 mm"):
        build(sample_dir(), outdir=tmp_path / "b", until="mesh", scene_overrides={"box": {"far_element_size": 10.0}})
    assert not (tmp_path / "b").exists()
    with pytest.raises(ConfigError, match=r"box.grading_distance = \[30, 5\] is not increasing"):
        build(sample_dir(), outdir=tmp_path / "g", scene_overrides={"box": {"grading_distance": [30.0, 5.0]}})
    # a corridor that the default (frontal) algorithm would ignore is refused, naming the fix
    with pytest.raises(
        ConfigError, match=r"needle_corridor_size = 3.5 mm has no effect with mesh.algorithm = 'frontal'"
    ):
        build(sample_dir(), outdir=tmp_path / "c", scene_overrides={"mesh": {"needle_corridor_size": 3.5}})
    assert not (tmp_path / "c").exists()


def test_rectum_is_culled_by_its_own_keys(sample_build):
    st = sample_build.artifacts["cull"].stats
    assert st["rectum"]["method"] == "bounded" and st["rectum"]["threshold_mm"] == 8.0
    assert st["rectum"]["hausdorff_max_mm"] <= 1.5 + 1e-9
    assert st["prostate"]["method"] == "thesis" and st["prostate"]["threshold_mm"] == 5.0


def test_sample_box_and_fixed_patch(sample_build):
    m = sample_build.artifacts["renumber"]
    g = sample_build.artifacts["extract"].images.geometry
    fov = g.bounds()[:, :2]
    assert np.all(m.box[0, :2] <= fov[0] + 1e-9) and np.all(m.box[1, :2] >= fov[1] - 1e-9)  # the image, grown ...
    grown = m.box[:, :2] - fov
    assert np.count_nonzero(np.abs(grown) > 1e-9) == 1 and grown[1, 1] > 0  # ... only below it (the rectum)
    assert m.box[0, 2] == pytest.approx(-10.0) and m.box[1, 2] == pytest.approx(65.0)  # planes 0..55 mm +- 10 mm
    # the default support: the box faces zmin, zmax, ymin and the rectum (the probe holds it), all of them
    on_face = (np.isclose(m.points[:, 2], m.box[0, 2]) | np.isclose(m.points[:, 2], m.box[1, 2])) | np.isclose(
        m.points[:, 1], m.box[0, 1]
    )
    rectum = np.unique(m.tets[m.region == m.region_names.index("rectum")])
    assert np.array_equal(np.sort(m.fixed), np.union1d(np.flatnonzero(on_face), rectum))
    support = sample_build.artifacts["mesh"].surface_report["support"]
    lo, hi = m.box
    faces_area = 2 * (hi[0] - lo[0]) * (hi[1] - lo[1]) + (hi[0] - lo[0]) * (hi[2] - lo[2])
    assert support["method"] == "box_faces" and support["structures"] == ["rectum"]
    assert support["area_mm2"] == pytest.approx(faces_area) and support["nodes"] == len(m.fixed)


def test_the_prostate_patch_is_an_area_of_triangles(sample_build):
    """The thesis's patch, taken as the surface triangles whose centroids lie within the radius: an area
    that converges to pi r^2 as the mesh is refined, whatever nodes fall near the anchor."""
    mesh = sample_build.artifacts["mesh"]
    cfg = MeshConfig(sizes=(), surfaces=(), materials=(), inside=(), fixed_method="prostate_patch", patch_radius=8.0)
    f, info = fixed_nodes(mesh.points, dict(mesh.interfaces), mesh.box, cfg, "prostate")
    tri = dict(mesh.interfaces)["prostate"]
    assert np.all(np.isin(f, np.unique(tri))) and info["triangles"] >= 1 and len(f) >= 3
    assert 0.2 * np.pi * 8.0**2 < info["area_mm2"] < 3 * np.pi * 8.0**2
    prostate = mesh.points[np.unique(tri)]
    z0, z1 = prostate[:, 2].min(), prostate[:, 2].max()
    assert np.all(mesh.points[f, 2] <= z0 + 0.6 * (z1 - z0))  # apical
    assert np.median(mesh.points[f, 1]) < np.median(prostate[:, 1])  # anterior (-y)


def test_box_faces_fixed_method(sample_build):
    mesh = sample_build.artifacts["mesh"]
    cfg = MeshConfig(
        sizes=(), surfaces=(), materials=(), inside=(), fixed_method="box_faces", box_faces=("zmin", "ymin")
    )
    f, info = fixed_nodes(mesh.points, dict(mesh.interfaces), mesh.box, cfg, "prostate")
    on = (np.isclose(mesh.points[f, 2], mesh.box[0, 2])) | (np.isclose(mesh.points[f, 1], mesh.box[0, 1]))
    assert np.all(on) and len(f) > 20 and info["faces"] == ["zmin", "ymin"] and info["structures"] == []


def test_a_structure_crossing_the_box_is_an_error(sample_build):
    surfaces = sample_build.artifacts["tile"]
    moved = dataclasses.replace(surfaces.surfaces[2], vertices=surfaces.surfaces[2].vertices + [100.0, 0.0, 0.0])
    shifted = dataclasses.replace(surfaces, surfaces=surfaces.surfaces[:2] + (moved,))
    cfg = MeshConfig(sizes=(), surfaces=(), materials=(), inside=())
    with pytest.raises(MeshingError, match=r"structure 'rectum' crosses the box along x .*fix: set box.inplane"):
        box_bounds(shifted, cfg, [])
    warnings: list[str] = []
    box_bounds(surfaces, dataclasses.replace(cfg, box_inplane="structures"), warnings)
    assert warnings == []


@pytest.mark.slow
def test_needle_corridor_refines_only_inside_the_prostate(tmp_path):
    base = (sample_dir() / "scene.toml").read_text()
    plain = tmp_path / "plain.toml"
    plain.write_text(base + '\n[mesh]\nalgorithm = "delaunay"\n')
    corridor = tmp_path / "corridor.toml"
    corridor.write_text(base + '\n[mesh]\nalgorithm = "delaunay"\nneedle_corridor_size = 3.5\n')
    a = build(sample_dir(), scene_file=plain, outdir=tmp_path / "a").artifacts["renumber"]
    b_res = build(sample_dir(), scene_file=corridor, outdir=tmp_path / "b")
    b = b_res.artifacts["renumber"]
    info = b_res.artifacts["mesh"].surface_report["needle_corridor"]
    assert "D3" in info["holes"] and info["size_mm"] == 3.5
    pa, pb = np.sum(a.region == 1), np.sum(b.region == 1)
    assert pb > 1.5 * pa  # the prostate is refined ...
    ea = np.median(quality.metrics(a.points, a.tets)["max_edge"][a.region == 0])
    eb = np.median(quality.metrics(b.points, b.tets)["max_edge"][b.region == 0])
    assert abs(eb - ea) < 0.15 * ea  # ... the surrounding box is not
    # One placement for every stage: the corridor meshed, the K^-1 columns stored and the holes the
    # bundle offers are the same holes (they were placed three times, from different contours).
    placed = b_res.artifacts["template"]
    assert info["holes"] == sorted(placed.target_holes) and len(placed.target_holes) > 10
    with open_bundle(b_res.outdir / BUNDLE_FILE_NAME) as bun:
        assert [str(h) for h in bun.read("/template/holes_over_target")] == list(placed.target_holes)
        assert np.allclose(bun.attrs("/template")["row1_xy"], placed.grid.row1_xy)
    k = b_res.artifacts["kinv"]
    holes_xy = np.array(list(placed.target_xy().values()))
    d = np.linalg.norm(b.points[k.nodes][:, None, :2] - holes_xy[None], axis=2).min(axis=1)
    from brachyprep.pipeline.engine.build import resolve_scene

    reach = float(resolve_scene(sample_dir(), corridor).get("kinv")["reach"])
    assert d.max() <= reach + 1e-9  # kinv.reach around those holes, and no other


def test_a_patch_holding_no_triangle_is_an_error(sample_build):
    mesh = sample_build.artifacts["mesh"]
    cfg = MeshConfig(sizes=(), surfaces=(), materials=(), inside=(), fixed_method="prostate_patch", patch_radius=0.01)
    with pytest.raises(
        MeshingError,
        match=r"no triangle of the 'prostate' surface has its centroid within fixed.patch_radius = 0.01 mm .*"
        r"must hold an area.*fix: set fixed.patch_radius >= \d+ mm",
    ):
        fixed_nodes(mesh.points, dict(mesh.interfaces), mesh.box, cfg, "prostate")


def test_remeshed_surfaces_keep_their_volume_and_report_their_deviation(tmp_path):
    """Remeshing at the element size cuts corners (4% of the prostate at 7 mm, 9% of the urethra at
    3.5 mm, measured); the normal-offset correction gives that back to within 2%, as the remeshing target asks."""
    over = {"structures": {n: {"surface": "remesh"} for n in ("prostate", "urethra", "rectum")}}
    res = build(sample_dir(), outdir=tmp_path / "o", until="mesh", scene_overrides=over)
    m = res.artifacts["mesh"]
    for name in ("prostate", "urethra", "rectum"):
        rep = m.surface_report[name]
        assert 0 < rep["hausdorff_mm"] < 3.5, name
        assert abs(rep["volume_change_pct"]) <= 2.0, name
    assert not any("remeshing changed its volume" in w for w in m.warnings)
    assert all(
        quality.conformity(m.tets, m.region, dict(m.interfaces), {"prostate": 1, "urethra": 2, "rectum": 3})[n][
            "conforming"
        ]
        for n in ("prostate", "urethra", "rectum")
    )


def test_a_surface_gmsh_cannot_parametrise_is_one_line_naming_the_structure(tmp_path):
    """The Eclipse phantom's tiled rectum is not a union of disks at gmsh's 40 degree feature angle:
    its remeshing fails inside gmsh (measured: 'Wrong topology of boundary mesh for parametrization').
    That is a MeshingError naming the structure and the way out, not an internal failure."""
    with pytest.raises(
        MeshingError, match=r"structure 'rectum': surface = \"remesh\": gmsh could not parametrise"
    ) as exc:
        build_eclipse(tmp_path, 'required = false\nsurface = "remesh"\n', until="mesh")
    assert exc.value.hint == 'set structures.rectum.surface = "keep" (the tiled triangles)'


@pytest.mark.slow
def test_the_eclipse_phantom_culled_at_2_mm_meets_every_quality_target(tmp_path):
    """Clinical contours (PTV and rectum 1.3 mm apart).  At the thesis's 5 mm culling 51 tets stay poor,
    mostly between a kept surface and its neighbour or a box face (measured: 10 span the gap); at 2 mm the
    surfaces have the nodes the space needs, and the repaired mesh meets every mesh quality target."""
    res = build_eclipse(tmp_path, "required = false\n[cull]\nthreshold = 2.0\n")
    m = res.artifacts["renumber"]
    s = quality.summary(m.points, m.tets)
    assert s["dihedral_min_deg"] >= 15.0 and s["dihedral_max_deg"] <= 150.0 and s["aspect_ratio_max"] <= 10.0
    assert s["inverted"] == 0 and all(c["conforming"] for c in m.conformity.values())
    assert not any("repair window" in w for w in res.artifacts["mesh"].warnings)
    assert 2000 < len(m.points) < 4000  # measured 3056: the price of the finer contours


def test_the_patch_at_6_mm_culling_holds_triangles_and_left_poor_tets_are_warned(tmp_path):
    """Culled at 6 mm, the thesis's node patch held 3 nodes (a near-point support whose displacements were
    3.9 times the 5 mm build's); as an area of triangles it holds whole facets whatever the culling.  With
    the surfaces as tiled (mesh.adapt = "never") one tet keeps an aspect ratio over the repair's aim: a
    warning naming the fix; at the default MMG remeshes the surfaces and none is left."""
    over = {"cull": {"threshold": 6.0}, "fixed": {"method": "prostate_patch", "structures": []}}
    res = build(sample_dir(), outdir=tmp_path / "c6d", until="mesh", scene_overrides=over)
    assert not [w for w in res.artifacts["mesh"].warnings if "repair window" in w]
    assert res.artifacts["mesh"].surface_report["adapt"]["kept"]
    over["mesh"] = {"adapt": "never"}
    res = build(sample_dir(), outdir=tmp_path / "c6", until="mesh", scene_overrides=over)
    m = res.artifacts["mesh"]
    support = m.surface_report["support"]
    assert support["triangles"] >= 1 and support["area_mm2"] > 20.0 and len(m.fixed) >= 3
    [poor] = [w for w in m.warnings if "repair window" in w]
    assert (
        poor.startswith("1 tet is still outside")
        and "aspect ratio up to 10.5" in poor
        and 'mesh.adapt = "auto"' in poor
        and "lower cull.threshold" in poor
    )


def test_a_crash_inside_the_mesher_is_a_meshing_error_not_the_end_of_the_build():
    """A child that dies of SIGSEGV (as gmsh has on touching surfaces) is a MeshingError in the parent.
    Run in a fresh interpreter, so the test runner's own process never forks a crashing child."""
    import subprocess
    import sys

    code = (
        "import os, signal\n"
        "from brachyprep.pipeline.adapters import gmshio\n"
        "from brachyprep.runtime.errors import MeshingError\n"
        "assert gmshio.run_isolated(sorted, [3, 1, 2]) == [1, 2, 3]\n"
        "def crash():\n"
        "    os.kill(os.getpid(), signal.SIGSEGV)\n"
        "import __main__; __main__.crash = crash\n"
        "try:\n"
        "    gmshio.run_isolated(crash, what='meshing the volume (frontal)')\n"
        "except MeshingError as e:\n"
        "    print('refused:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "refused: gmsh crashed while meshing the volume (frontal)" in out.stdout


def test_a_gmsh_session_leaves_the_process_signal_handling_as_python_set_it():
    """gmsh.initialize resets SIGPIPE and SIGINT to the default.  With SIGPIPE at the default, the parent's write
    to the pipe of a child gmsh had crashed killed the build (exit -13, seen in CI on the touching bladder of
    seed 3); with SIGINT at the default, Ctrl-C ends a build without removing its temporary files.  After a
    session, in the main thread and in another: a write to a closed pipe is a BrokenPipeError and SIGINT is a
    KeyboardInterrupt.  In a fresh interpreter, so the test runner's signal handling is not touched."""
    import subprocess
    import sys

    code = (
        "import os, signal, threading\n"
        "from brachyprep.pipeline.adapters import gmshio\n"
        "def one():\n"
        "    with gmshio.session():\n"
        "        pass\n"
        "one()\n"
        "t = threading.Thread(target=one); t.start(); t.join()\n"
        "r, w = os.pipe(); os.close(r)\n"
        "try:\n"
        "    os.write(w, b'x')\n"
        "except BrokenPipeError:\n"
        "    print('pipe: BrokenPipeError')\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    import time; time.sleep(1)\n"
        "except KeyboardInterrupt:\n"
        "    print('sigint: KeyboardInterrupt')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    assert out.stdout.split("\n")[:2] == ["pipe: BrokenPipeError", "sigint: KeyboardInterrupt"]
