"""Shared interfaces for structures that touch, overlap or leave their container
(pipeline/geometry/arrangement.py and gmshio.mesh_arrangement), on solids whose volumes are known."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from brachyprep.pipeline.adapters import gmshio
from brachyprep.pipeline.geometry import arrangement, quality, surfcheck
from brachyprep.pipeline.stages.mesh import _complex
from brachyprep.runtime.geometry import signed_volumes

GLAND = trimesh.creation.icosphere(3, radius=20.0)
BLADDER = trimesh.creation.icosphere(3, radius=15.0).apply_translation([0.0, 0.0, 28.0])


def _tube(radius=3.0, z0=-30.0, z1=30.0, sides=12, planes=13, x=0.0):
    """A straight tube tiled like contours: ``planes`` rings of ``sides`` nodes, plane above plane (the
    ring nodes lie on straight lines along z, which a boolean's clean-up drops)."""
    th = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    zs = np.linspace(z0, z1, planes)
    v = np.array([[x + radius * np.cos(t), radius * np.sin(t), z] for z in zs for t in th])
    f = []
    for k in range(planes - 1):
        for i in range(sides):
            a, b = k * sides + i, k * sides + (i + 1) % sides
            f += [[a, b, b + sides], [a, b + sides, a + sides]]
    v = np.vstack([v, [[x, 0, z0], [x, 0, z1]]])
    n = len(v)
    for i in range(sides):
        f.append([n - 2, (i + 1) % sides, i])
        f.append([n - 1, (planes - 1) * sides + i, (planes - 1) * sides + (i + 1) % sides])
    return v, np.array(f)


def _region_volumes(arr):
    return {n: v for n, v in zip(arr.region_names, arr.region_volumes()) if v}


def test_a_touching_bladder_shares_its_contact_patch_with_the_gland():
    arr = arrangement.arrange(
        [("prostate", GLAND.vertices, GLAND.faces), ("bladder", BLADDER.vertices, BLADDER.faces)], {}
    )
    labels = {(p.origin, p.inner, p.outer) for p in arr.patches}
    # the gland's surface: facing the box, and facing the bladder (the shared patch); the bladder's: the box
    assert labels == {("prostate", 1, 0), ("prostate", 1, 2), ("bladder", 2, 0)}
    g, b = surfcheck.to_manifold(GLAND.vertices, GLAND.faces), surfcheck.to_manifold(BLADDER.vertices, BLADDER.faces)
    vols = _region_volumes(arr)
    assert vols["prostate"] == pytest.approx(g.volume(), rel=1e-9)
    assert vols["bladder"] == pytest.approx((b - g).volume(), rel=1e-6)  # the earlier structure takes precedence
    assert vols["box"] == pytest.approx(-(g + b).volume(), rel=1e-6)


@pytest.mark.parametrize("leaves", ["extend", "clip"])
def test_a_urethra_leaving_the_gland_extends_or_is_cut_at_the_capsule(leaves):
    tv, tf = _tube()
    arr = arrangement.arrange(
        [("prostate", GLAND.vertices, GLAND.faces), ("urethra", tv, tf)], {"urethra": "prostate"}, {"urethra": leaves}
    )
    g, u = surfcheck.to_manifold(GLAND.vertices, GLAND.faces), surfcheck.to_manifold(tv, tf)
    vols = _region_volumes(arr)
    assert vols["prostate"] == pytest.approx((g - u).volume(), rel=1e-6)  # a hole of its container either way
    want = u.volume() if leaves == "extend" else (u ^ g).volume()
    assert vols["urethra"] == pytest.approx(want, rel=1e-6)
    # no tiled node is lost: the tube's ring nodes inside the gland lie on straight lines along z, which
    # manifold3d's clean-up drops (60 mm needles); they are put back
    inside = tv[np.abs(tv[:, 2]) < 15.0]
    d = np.min(np.linalg.norm(arr.points[None, :, :] - inside[:, None, :], axis=2), axis=1)
    assert d.max() < 1e-6


def test_a_structure_of_several_bodies_is_several_volumes_and_several_holes():
    a, b = _tube(2.0, -8, 8, x=-6.0, planes=5), _tube(2.0, -8, 8, x=6.0, planes=5)
    v = np.vstack([a[0], b[0]])
    f = np.vstack([a[1], b[1] + len(a[0])])
    tv, tf = _tube(3.0, -30, 30)  # a third, crossing body keeps the pair of the arrangement interesting
    arr = arrangement.arrange(
        [("prostate", GLAND.vertices, GLAND.faces), ("seeds", v, f), ("urethra", tv, tf)],
        {"seeds": "prostate", "urethra": "prostate"},
        {"urethra": "clip"},
    )
    pieces, orphans = arr.volumes(arr.region_names.index("prostate"))
    # one piece: its outer shell is the capsule and the urethra's wall (the urethra runs through it, cut at
    # the capsule), and the two seeds are its holes
    assert len(pieces) == 1 and len(pieces[0]) == 1 + 2 and len(pieces[0][0]) == 2 and not orphans
    seeds, orphans = arr.volumes(arr.region_names.index("seeds"))
    assert len(seeds) == 2 and all(len(p) == 1 for p in seeds) and not orphans


def test_clean_mends_the_cut_slivers_and_keeps_every_region_volume():
    tv, tf = _tube()
    arr = arrangement.arrange(
        [("prostate", GLAND.vertices, GLAND.faces), ("urethra", tv, tf), ("bladder", BLADDER.vertices, BLADDER.faces)],
        {"urethra": "prostate"},
        {"urethra": "extend"},
    )
    before = _region_volumes(arr)
    out, rep = arrangement.clean(arr, [14.0, 7.0, 3.5, 10.0])
    after = _region_volumes(out)
    # the cut leaves a 0.03-degree corner; mended without moving any region's volume it is 1.5 degrees
    assert rep["min_angle_before_deg"] < 0.1 and rep["min_angle_after_deg"] > 1.0
    assert rep["flips"] + rep["collapses"] + rep["curve_collapses"] > 0
    for name, v in before.items():
        assert after[name] == pytest.approx(v, rel=5e-3), name


def test_a_bladder_pressed_into_the_gland_meshes_conforming_with_both_volumes(tmp_path):
    arr = arrangement.arrange(
        [("prostate", GLAND.vertices, GLAND.faces), ("bladder", BLADDER.vertices, BLADDER.faces)], {}
    )
    arr, _ = arrangement.clean(arr, [12.0, 6.0, 8.0])
    box = np.array([[-40.0, -40.0, -35.0], [40.0, 40.0, 60.0]])
    grading = gmshio.Grading(points=arr.points, near=12.0, far=12.0, start=5.0, end=30.0)
    pts, patches, loops, of = _complex(arr, gmshio.box_surface(box, grading))
    vols = [gmshio.VolumeSpec(n, 0, (), s) for n, s in zip(arr.region_names, (12.0, 6.0, 8.0))]
    p, t, region, tris = gmshio.mesh_arrangement(pts, patches, loops, vols, volume_region=of, size_max=12.0)
    interfaces = {
        n: np.concatenate([tris[1 + k] for k, q in enumerate(arr.patches) if q.origin == n])
        for n in ("prostate", "bladder")
    }
    conf = quality.conformity(t, region, interfaces, {"prostate": 1, "bladder": 2})
    assert all(c["conforming"] for c in conf.values()), conf
    # the shared patch has the gland on one side and the bladder on the other: one face of each
    shared = tris[1 + next(k for k, q in enumerate(arr.patches) if (q.inner, q.outer) == (1, 2))]
    own = quality.face_owners(t, shared)
    assert np.all(np.sort(region[own], axis=1) == [1, 2])
    vol = np.abs(signed_volumes(p, t))
    ref = _region_volumes(arr)
    assert vol[region == 1].sum() == pytest.approx(ref["prostate"], rel=1e-6)
    assert vol[region == 2].sum() == pytest.approx(ref["bladder"], rel=1e-6)


@pytest.mark.parametrize("offset", [0.2, -0.8])
def test_a_urethra_grazing_its_capsule_from_either_side_is_pulled_in_to_the_structure_gap(offset):
    """A small gland's urethra runs 0.1-0.3 mm inside its capsule, or out of it by less than a millimetre: the
    film of prostate between them (or of urethra outside) had 96 tets of 1-5 deg.  Its vertices within that band
    are pulled in to tol.min_structure_gap; the rest of the tube stays where it was drawn."""
    from brachyprep.runtime.tolerances import tol

    tv, tf = _tube(radius=3.0, z0=-4.0, z1=4.0, planes=5)
    for _ in range(3):  # move it along x until its nearest vertex lies `offset` mm inside the capsule
        d0 = surfcheck.clearance_inside(tv, GLAND.vertices, GLAND.faces)
        tv = tv + [d0.min() - offset, 0.0, 0.0]
    d0 = surfcheck.clearance_inside(tv, GLAND.vertices, GLAND.faces)
    assert d0.min() == pytest.approx(offset, abs=0.05)
    surfs, _ = arrangement.close_wedges(
        [("prostate", GLAND.vertices, GLAND.faces), ("urethra", tv, tf)], {"urethra": "prostate"}, {}
    )
    v = surfs[1][1]
    d1 = surfcheck.clearance_inside(v, GLAND.vertices, GLAND.faces)
    band = (d0 > -tol.arrangement_graze) & (d0 < tol.min_structure_gap)
    assert band.sum() >= 2 and d1.min() > 0.9 * tol.min_structure_gap
    assert np.allclose(v[~band], tv[~band])  # only the band moved
    assert np.linalg.norm(v - tv, axis=1).max() <= tol.min_structure_gap - d0.min() + 1e-6


def test_a_urethra_well_out_of_its_capsule_keeps_its_exit():
    from brachyprep.runtime.tolerances import tol

    tv, tf = _tube(radius=3.0, z0=-4.0, z1=4.0, planes=5)
    for _ in range(3):  # 2.5 mm out
        d0 = surfcheck.clearance_inside(tv, GLAND.vertices, GLAND.faces)
        tv = tv + [d0.min() + 2.5, 0.0, 0.0]
    d0 = surfcheck.clearance_inside(tv, GLAND.vertices, GLAND.faces)
    surfs, _ = arrangement.close_wedges(
        [("prostate", GLAND.vertices, GLAND.faces), ("urethra", tv, tf)], {"urethra": "prostate"}, {}
    )
    v = surfs[1][1]
    far = d0 <= -tol.arrangement_graze
    assert far.sum() >= 3 and np.allclose(v[far], tv[far])
    assert surfcheck.clearance_inside(v, GLAND.vertices, GLAND.faces).min() < -2.0
