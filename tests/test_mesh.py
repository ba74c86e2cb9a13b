"""Stages mesh and renumber, and the quality metrics module."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from brachyprep.pipeline import quality
from brachyprep.pipeline.build import build
from brachyprep.pipeline.mesh import MeshConfig, box_bounds, fixed_nodes
from brachyprep.pipeline.renumber import bandwidth, node_elements, rcm_order, right_handed
from brachyprep.runtime.errors import MeshingError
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
        assert idx[indptr[node]:indptr[node + 1]].tolist() == expect.tolist()


# ----------------------------------------------------------------------------- the sample

@pytest.fixture(scope="module")
def sample_build(tmp_path_factory):
    return build(sample_dir(), outdir=tmp_path_factory.mktemp("mesh"))


def test_sample_mesh_is_conforming_right_handed_and_beats_the_thesis_quality(sample_build):
    m = sample_build.artifacts["renumber"]
    assert m.region_names == ("box", "prostate", "urethra", "rectum")
    assert all(np.sum(m.region == i) > 50 for i in range(4))
    assert all(c["conforming"] for c in m.conformity.values())
    assert np.all(quality.signed_volumes(m.points, m.tets) > 0)
    s = quality.summary(m.points, m.tets)
    # the thesis's GiD mesh: 9.94 / 159.49 degrees, aspect ratio up to 15
    assert s["dihedral_min_deg"] > 9.94 and s["dihedral_max_deg"] < 150.0
    assert s["aspect_ratio_max"] < 10.0
    assert m.bandwidth_after < m.bandwidth_before / 3
    # the tiled prostate surface is kept: its nodes are the culled contour nodes
    assert sample_build.artifacts["mesh"].surface_report["prostate"]["hausdorff_mm"] == 0.0


def test_sample_box_and_fixed_patch(sample_build):
    m = sample_build.artifacts["renumber"]
    g = sample_build.artifacts["extract"].images.geometry
    assert np.allclose(m.box[:, :2], g.bounds()[:, :2])
    assert m.box[0, 2] == pytest.approx(-10.0) and m.box[1, 2] == pytest.approx(65.0)  # planes 0..55 mm +- 10 mm
    fixed = m.points[m.fixed]
    prostate = m.points[np.unique(dict(m.interfaces)["prostate"])]
    assert 3 <= len(fixed) <= 30
    assert np.all(np.isin(m.fixed, np.unique(dict(m.interfaces)["prostate"])))
    z0, z1 = prostate[:, 2].min(), prostate[:, 2].max()
    assert np.all(fixed[:, 2] <= z0 + 0.5 * (z1 - z0))  # apical
    assert np.median(fixed[:, 1]) < np.median(prostate[:, 1])  # anterior (-y)


def test_box_faces_fixed_method(sample_build):
    mesh = sample_build.artifacts["mesh"]
    cfg = MeshConfig(sizes=(), surfaces=(), materials=(), inside=(), fixed_method="box_faces", box_faces=("zmin", "ymin"))
    f = fixed_nodes(mesh.points, dict(mesh.interfaces), mesh.box, cfg, "prostate")
    on = (np.isclose(mesh.points[f, 2], mesh.box[0, 2])) | (np.isclose(mesh.points[f, 1], mesh.box[0, 1]))
    assert np.all(on) and len(f) > 20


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


def test_too_few_fixed_nodes_is_an_error(sample_build):
    mesh = sample_build.artifacts["mesh"]
    cfg = MeshConfig(sizes=(), surfaces=(), materials=(), inside=(), patch_radius=0.01)
    with pytest.raises(MeshingError, match=r"fixed.method = prostate_patch: only 1 fixed node\(s\), not enough .*fix: enlarge fixed.patch_radius"):
        fixed_nodes(mesh.points, dict(mesh.interfaces), mesh.box, cfg, "prostate")


def test_remeshed_surfaces_report_their_deviation(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text((sample_dir() / "scene.toml").read_text().replace('surface = "keep"', 'surface = "remesh"'))
    res = build(sample_dir(), scene_file=scene, outdir=tmp_path / "o", until="mesh")
    rep = res.artifacts["mesh"].surface_report["prostate"]
    assert 0 < rep["hausdorff_mm"] < 3.5 and rep["volume_change_pct"] < 0
    assert any("remeshing changed its volume" in w for w in res.artifacts["mesh"].warnings)
