"""Stage tile: optimal tiling, topology cases, caps, fallback, consistency and accuracy."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import circle, testdata

from brachyprep.pipeline.adapters.dicomio import PatientDir
from brachyprep.pipeline.engine.scene import load_scene, scene_from_mapping
from brachyprep.pipeline.geometry import surfcheck
from brachyprep.pipeline.geometry.contours import ContourSet, Loop, Plane, Structure
from brachyprep.pipeline.geometry.tiling import optimal_strip
from brachyprep.pipeline.stages.cull import CullConfig, CullResult, cull
from brachyprep.pipeline.stages.extract import configure as extract_cfg
from brachyprep.pipeline.stages.extract import extract
from brachyprep.pipeline.stages.tile import TileConfig, reslice_accuracy, tile, tile_structure
from brachyprep.pipeline.stages.tile import configure as tile_cfg
from brachyprep.runtime.errors import SurfaceError
from brachyprep.samples.generate import sample_dir

CFG = TileConfig()


def S(planes, name="s") -> Structure:
    return Structure(
        name,
        name,
        1,
        tuple(Plane(float(z), tuple(Loop(np.asarray(l, float), h) for l, h in loops)) for z, loops in planes),
    )


def contour_set(*structures) -> ContourSet:
    return ContourSet(
        structures=tuple(structures), patient_from_scene=np.eye(4), images=None, rtstruct="x", roi_names=()
    )


def as_cull(cs: ContourSet) -> CullResult:
    return CullResult(contours=cs, original=cs, config=CullConfig(), stats={})


def ok(surf):
    c = surfcheck.check_surface(surf.vertices, surf.faces)
    assert c.ok, c.problems()
    return c


# ----------------------------------------------------------------------------- primitives


def test_optimal_strip_of_two_squares_is_minimal_and_offset_invariant():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    p = np.c_[sq, np.zeros(4)]
    q = np.c_[sq, np.ones(4)]
    tris, area = optimal_strip(p, q, cost="area")
    assert len(tris) == 8 and area == pytest.approx(4.0)  # four unit walls
    tris2, area2 = optimal_strip(p, np.roll(q, 2, axis=0), cost="area")  # any start offset on q is found
    assert area2 == pytest.approx(area)


def test_self_intersection_detector_finds_a_pushed_through_vertex():
    import trimesh

    s = trimesh.creation.icosphere(2)
    assert len(surfcheck.self_intersections(s.vertices, s.faces)) == 0
    v = s.vertices.copy()
    v[0] *= -1.3
    assert len(surfcheck.self_intersections(v, s.faces)) > 0


# ----------------------------------------------------------------------------- topology

lob = [(circle(-6, 0, 5, 14), False), (circle(7, 0, 5, 14), False)]
big = [(circle(0, 0, 12, 30), False)]
t_c = np.linspace(0.3, 2 * np.pi - 0.3, 30)
C_SHAPE = np.vstack([np.c_[12 * np.cos(t_c), 12 * np.sin(t_c)], np.c_[7 * np.cos(t_c[::-1]), 7 * np.sin(t_c[::-1])]])

CASES = {
    "stack": [(z, [(circle(0, 0, 10, 20), False)]) for z in (0, 5, 10)],
    "one-to-two (bilobed base)": [(0, big), (5, big), (10, lob), (15, lob)],
    "two-to-one": [(0, lob), (5, big)],
    "one-to-three": [
        (0, [(circle(0, 0, 14, 36), False)]),
        (5, [(circle(-9, 0, 4, 12), False), (circle(0, 3, 4, 12), False), (circle(9, 0, 4, 12), False)]),
    ],
    "hole tube": [(z, [(circle(0, 0, 12, 30), False), (circle(0, 0, 4, 12)[::-1], True)]) for z in (0, 5, 10)],
    "hole on one plane": [(0, big), (5, big + [(circle(0, 0, 4, 12)[::-1], True)]), (10, big)],
    "very different sizes": [
        (0, [(circle(0, 0, 2, 6), False)]),
        (5, [(circle(0, 0, 15, 40), False)]),
        (10, [(circle(3, 2, 6, 16), False)]),
    ],
    "C-shaped": [(z, [(C_SHAPE, False)]) for z in (0, 5, 10)],
    "non-uniform spacing": [(z, [(circle(0, 0, 10, 20), False)]) for z in (0, 2, 7, 15)],
}


@pytest.mark.parametrize("name", list(CASES))
def test_topologies_tile_to_valid_surfaces_through_the_contours(name):
    s = S(CASES[name])
    slice_z = np.array([p.z for p in s.planes])  # every image slice contoured: no gaps
    surf, warnings = tile_structure(s, CFG, slice_z=slice_z)
    check = ok(surf)
    assert not warnings
    assert surf.method == "optimal" and surf.n_contour_nodes == s.n_points
    acc = reslice_accuracy(surf, s, s)
    assert acc["hausdorff_culled_mm"] <= 0.1, acc["planes"]
    expected_bodies = 2 if name == "hole on one plane" else 1  # a solid with an internal (lens) void
    assert check.n_bodies == expected_bodies


def test_a_gap_is_bridged_by_default_or_capped_on_both_sides_and_warns():
    s = S([(z, [(circle(0, 0, 10, 20), False)]) for z in (0, 5, 20, 25)])
    surf, warnings = tile_structure(s, CFG, slice_z=np.arange(0, 26, 5.0))
    assert ok(surf).n_bodies == 1
    assert warnings == [
        "structure 's' between z = 5.00 and 20.00 mm: gap of 15.00 mm (missing slices); tiled across it, taking the "
        'structure to continue (tile.gaps = "cap" makes two pieces instead)'
    ]
    surf, warnings = tile_structure(s, dataclasses.replace(CFG, gaps="cap"), slice_z=np.arange(0, 26, 5.0))
    assert ok(surf).n_bodies == 2
    assert warnings == [
        "structure 's' between z = 5.00 and 20.00 mm: gap of 15.00 mm (missing slices); both sides capped, not tiled "
        "across"
    ]
    # the two caps facing the gap dome by at most half the usual 5 mm spacing: the pieces keep 10 mm apart
    v = surf.vertices
    assert v[v[:, 2] < 12.5, 2].max() <= 7.5 + 1e-9 and v[v[:, 2] > 12.5, 2].min() >= 17.5 - 1e-9


def test_dome_and_flat_caps_and_extra_cap_nodes():
    s = S([(z, [(circle(0, 0, 15, 30), False)]) for z in (0, 5, 10)])
    dome, _ = tile_structure(s, dataclasses.replace(CFG, caps="dome", extra_cap_nodes=(5, 4)))
    flat, _ = tile_structure(s, dataclasses.replace(CFG, caps="flat", extra_cap_nodes=(5, 4)))
    ok(dome), ok(flat)
    z = dome.vertices[:, 2]
    assert z.min() == pytest.approx(-2.5, abs=0.3) and z.max() == pytest.approx(12.5, abs=0.3)  # half a slab beyond
    assert flat.vertices[:, 2].min() == 0 and flat.vertices[:, 2].max() == 10
    assert surfcheck.volume(dome.vertices, dome.faces) > surfcheck.volume(flat.vertices, flat.faces)
    # apex (z = 0) and base (z = 10) caps carry at least the requested extra nodes
    interior = dome.vertices[dome.n_contour_nodes :]
    assert np.sum(interior[:, 2] < 0) >= 4 and np.sum(interior[:, 2] > 10) >= 5
    # quality triangulation, not a fan: cap triangles keep a decent minimum angle
    caps = np.all(np.isin(flat.faces, np.nonzero(np.isin(flat.vertices[:, 2], [0.0, 10.0]))[0]), axis=1)
    cap_faces = flat.faces[caps & (np.ptp(flat.vertices[flat.faces][:, :, 2], axis=1) == 0)]
    assert surfcheck.triangle_min_angles(flat.vertices, cap_faces).min() > 20.0


def test_many_to_many_falls_back_to_levelset_or_raises():
    s = S([(0, lob), (5, [(circle(0, -6, 5, 14), False), (circle(0, 7, 5, 14), False)])])
    res = tile(as_cull(contour_set(s)), CFG)
    surf = res.surface("s")
    assert surf.method == "levelset" and "many-to-many" in surf.reason
    ok(surf)
    assert any("level-set surface used" in w for w in res.warnings)
    assert res.accuracy["s"]["mean_original_mm"] < 0.5
    with pytest.raises(
        SurfaceError, match=r"structure 's' between z = 0\.00 and 5\.00 mm: 2 loops branch into 2 \(many-to-many\)"
    ):
        tile(as_cull(contour_set(s)), dataclasses.replace(CFG, method="optimal"))


def test_overlapping_structures_are_cut_or_raise():
    a = S([(z, [(circle(0, 0, 10, 20), False)]) for z in (0, 5, 10)], "a")
    b = S([(z, [(circle(15, 0, 8, 20), False)]) for z in (0, 5, 10)], "b")
    res = tile(as_cull(contour_set(a, b)), CFG)
    rep = res.consistency["a / b"]
    assert rep["overlap_mm3"] > 100
    assert "overlap with 'a' cut away" in res.surface("b").reason
    ma, mb = (surfcheck.to_manifold(s.vertices, s.faces) for s in res.surfaces)
    assert (ma ^ mb).volume() < 1e-3
    ok(res.surface("b"))
    with pytest.raises(SurfaceError, match=r"structures 'a' and 'b' overlap by \d+\.\d mm\^3"):
        tile(as_cull(contour_set(a, b)), dataclasses.replace(CFG, overlap="raise"))


def test_inside_structure_is_checked_and_clipped():
    outer = S([(z, [(circle(0, 0, 10, 24), False)]) for z in (0, 5, 10)], "prostate")
    inner = S([(z, [(circle(0, 0, 3, 10), False)]) for z in (0, 5, 10)], "urethra")
    cfg = dataclasses.replace(CFG, inside=(("urethra", "prostate"),))
    res = tile(as_cull(contour_set(outer, inner)), cfg)
    assert res.consistency["urethra in prostate"]["min_clearance_mm"] > 0
    assert res.consistency["urethra in prostate"]["volume_outside_mm3"] == 0
    # the inner structure gets flat caps, so it stays inside the container's domes
    assert res.surface("urethra").vertices[:, 2].min() == 0.0
    poking = S([(z, [(circle(8, 0, 4, 10), False)]) for z in (0, 5, 10)], "urethra")
    with pytest.raises(SurfaceError, match=r"structure 'urethra' is not strictly inside 'prostate'"):
        tile(as_cull(contour_set(outer, poking)), dataclasses.replace(cfg, overlap="raise"))
    # by default (leaves = "extend") it keeps its tiled surface, and both surfaces as tiled go to the mesh
    # stage for shared interfaces; leaves = "clip" cuts it at the capsule
    res = tile(as_cull(contour_set(outer, poking)), cfg)
    assert res.consistency["urethra in prostate"]["leaves"] == "extend"
    assert "clipped" not in res.surface("urethra").reason
    assert any("meshed as its own region where it leaves 'prostate'" in w for w in res.warnings)
    assert [u.name for u in res.unresolved] == ["prostate", "urethra"]
    tiled = surfcheck.volume(res.surface("urethra").vertices, res.surface("urethra").faces)
    res = tile(as_cull(contour_set(outer, poking)), dataclasses.replace(cfg, leaves=(("urethra", "clip"),)))
    assert "clipped to 'prostate'" in res.surface("urethra").reason
    clipped = surfcheck.volume(res.surface("urethra").vertices, res.surface("urethra").faces)
    assert clipped < tiled - res.consistency["urethra in prostate"]["volume_outside_mm3"] + 1e-6
    assert surfcheck.volume(res.unresolved[1].vertices, res.unresolved[1].faces) == pytest.approx(tiled)
    # structures strictly inside and apart hand nothing unresolved to the mesh stage
    assert not tile(as_cull(contour_set(outer, inner)), cfg).unresolved


# ----------------------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def sample_surfaces():
    scene = load_scene(sample_dir() / "scene.toml")
    cs = extract(PatientDir(sample_dir()).load(), extract_cfg(scene))
    return {
        m: tile(cull(cs, CullConfig(method=m, threshold=5.0, max_deviation=1.0)), tile_cfg(scene))
        for m in ("thesis", "bounded")
    }


def test_sample_surfaces_are_optimal_watertight_and_accurate(sample_surfaces):
    res = sample_surfaces["thesis"]
    assert [s.name for s in res.surfaces] == ["prostate", "urethra", "rectum"]
    for s in res.surfaces:
        assert s.method == "optimal"
        ok(s)
        acc = res.accuracy[s.name]
        assert acc["hausdorff_culled_mm"] <= 0.1
    pro = res.surface("prostate")
    assert pro.n_contour_nodes == 116 and len(pro.vertices) == 116 + 9  # the thesis's 5 + 4 cap nodes
    # culling at 5 mm (thesis rule) is what moves the surface off the clicked contour
    assert 2.0 < res.accuracy["prostate"]["hausdorff_original_mm"] < 3.0
    assert abs(res.accuracy["prostate"]["volume_error_pct"]) < 10
    assert res.consistency["urethra in prostate"]["min_clearance_mm"] > 0.5
    assert (
        res.consistency["prostate / rectum"]["overlap_mm3"] == 0
        and res.consistency["prostate / rectum"]["min_gap_mm"] > 2
    )


def test_sample_meets_the_original_contour_target_with_bounded_culling(sample_surfaces):
    for name, acc in sample_surfaces["bounded"].accuracy.items():
        assert acc["hausdorff_culled_mm"] <= 0.1
        assert acc["hausdorff_original_mm"] <= 1.0, name


@pytest.mark.parametrize("roi", ["PTV", "Rectum", "Bladder"])
def test_eclipse_structures(roi):
    scene = scene_from_mapping({"structures": {"s": {"aliases": [roi], "material": "tissue"}}})
    cs = extract(PatientDir(testdata("eclipse_prostate_phantom")).load(), extract_cfg(scene))
    res = tile(cull(cs, CullConfig(method="bounded", threshold=5.0, max_deviation=1.0)), tile_cfg(scene))
    acc = res.accuracy["s"]
    assert acc["method"] == "optimal"
    assert acc["hausdorff_culled_mm"] <= 0.1 and acc["hausdorff_original_mm"] <= 1.0
    ok(res.surface("s"))


def test_eclipse_ptv_bladder_overlap_is_resolved():
    scene = scene_from_mapping(
        {
            "structures": {
                "ptv": {"aliases": ["PTV"], "material": "prostate"},
                "bladder": {"aliases": ["Bladder"], "material": "tissue"},
            }
        }
    )
    cs = extract(PatientDir(testdata("eclipse_prostate_phantom")).load(), extract_cfg(scene))
    res = tile(cull(cs, CullConfig()), tile_cfg(scene))
    assert 0.5 < res.consistency["ptv / bladder"]["overlap_mm3"] < 5.0
    assert any("cut away from 'bladder'" in w for w in res.warnings)
    ok(res.surface("bladder"))


def test_oncentra_sigmoid_branching_is_tiled():
    scene = scene_from_mapping({"structures": {"s": {"aliases": ["Sigmoid"], "material": "tissue"}}})
    cs = extract(PatientDir(testdata("oncentra_gyn")).load(), extract_cfg(scene))
    assert max(sum(not l.hole for l in p.loops) for p in cs.structure("s").planes) == 3
    res = tile(cull(cs, CullConfig()), tile_cfg(scene))
    assert res.accuracy["s"]["method"] == "optimal" and res.accuracy["s"]["hausdorff_culled_mm"] <= 0.1
    ok(res.surface("s"))


def test_breast_lung_holes():
    scene = scene_from_mapping({"structures": {"lung": {"aliases": ["Lt Lung"], "material": "tissue"}}})
    cs = extract(PatientDir(testdata("dicompyler_breast")).load(), extract_cfg(scene))
    lung = cs.structure("lung")
    # planes -156 .. -144 mm: up to 3 holes per plane, holes starting and ending, two outer loops
    part = dataclasses.replace(lung, planes=tuple(p for p in lung.planes if -157 < p.z < -143))
    assert sum(l.hole for p in part.planes for l in p.loops) == 11
    culled = cull(dataclasses.replace(cs, structures=(part,)), CullConfig())
    res = tile(culled, tile_cfg(scene))
    assert res.accuracy["lung"]["method"] == "optimal"
    assert res.accuracy["lung"]["hausdorff_culled_mm"] <= 0.1
    ok(res.surface("lung"))
    # where holes branch, the tiler hands over to the level-set surface with the reason
    branchy = dataclasses.replace(lung, planes=tuple(p for p in lung.planes if -196 < p.z < -185))
    res = tile(cull(dataclasses.replace(cs, structures=(branchy,)), CullConfig()), tile_cfg(scene))
    assert res.surface("lung").method == "levelset" and "branching holes" in res.surface("lung").reason
    ok(res.surface("lung"))
