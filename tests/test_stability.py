"""Numerical stability on hard inputs: each case succeeds within a stated bound or fails with a
clear error, never NaN or a silent wrong answer.  FEM and needle cases live in test_kinv.py,
test_working.py and test_needle.py; these are the contour and meshing cases, built end to end."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import circle, make_patient

from brachyprep.pipeline.engine.build import build
from brachyprep.runtime.errors import ContourError
from brachyprep.samples.generate import sample_dir

ZS = (0.0, 5.0, 10.0, 15.0, 20.0)


def _build(tmp_path, rois, until="renumber", scene=None):
    root = make_patient(tmp_path / "patient", rois)
    scene_file = None
    if scene is not None:
        scene_file = tmp_path / "scene.toml"
        scene_file.write_text(scene)
    return build(root, outdir=tmp_path / "out", until=until, scene_file=scene_file)


def test_nearly_coincident_contour_planes_are_merged_and_united_not_holed(tmp_path):
    """Planes 0.01 mm apart: one slice contoured twice.  The second drawing lies inside the first; nesting it
    would punch a 0.5 mm-wide ring out of the prostate.  It is united instead, with a warning."""
    rois = {"prostate": {**{z: [circle(40, 40, 15)] for z in ZS}, 10.01: [circle(40, 40, 14.5)]}}
    r = _build(tmp_path, rois, until="extract")
    s = r.artifacts["extract"].structures[0]
    assert len(s.planes) == 5
    merged = [p for p in s.planes if abs(p.z - 10.005) < 1e-9]
    assert merged and not any(l.hole for l in merged[0].loops)
    assert merged[0].area == pytest.approx(s.planes[0].area, rel=1e-9)
    assert any("10.000, 10.010 mm are closer than" in w for w in r.records["extract"].warnings)
    with pytest.raises(ContourError, match=r"ROI 'prostate': contour planes at z = 10.000, 10.010 mm"):
        _build(tmp_path / "strict", rois, until="extract", scene='[input]\nstrictness = "raise"\n')


def test_a_2_mm_urethra_meshed_at_7_mm_stays_a_conforming_region(tmp_path):
    rois = {"prostate": {z: [circle(40, 40, 15)] for z in ZS}, "urethra": {z: [circle(40, 40, 1.0, 12)] for z in ZS}}
    scene = (sample_dir() / "scene.toml").read_text()
    assert scene.count("element_size = 3.5\n") == 1  # the urethra's
    r = _build(tmp_path, rois, scene=scene.replace("element_size = 3.5\n", "element_size = 7.0\n"))
    assert r.records["mesh"].status == "ran"
    m = r.artifacts["renumber"]
    assert m.region_names == ("box", "prostate", "urethra")
    assert all(c["conforming"] for c in m.conformity.values())
    ure = m.tets[m.region == 2]
    assert len(ure) >= 10
    p = m.points[ure]
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6
    assert (vol > 0).all()
    surf = r.artifacts["tile"].surface("urethra")
    tiled = abs(
        float(
            np.einsum(
                "ij,ij->i",
                surf.vertices[surf.faces[:, 0]],
                np.cross(surf.vertices[surf.faces[:, 1]], surf.vertices[surf.faces[:, 2]]),
            ).sum()
            / 6
        )
    )
    assert vol.sum() == pytest.approx(tiled, rel=0.02)  # the meshed urethra keeps its tiled volume


def test_structures_0_5_mm_apart_on_a_plane_mesh_without_overlap(tmp_path):
    rois = {
        "prostate": {z: [circle(40, 40, 15)] for z in ZS},
        "rectum": {z: [circle(40, 40 + 15 + 0.5 + 6, 6)] for z in ZS},
    }
    r = _build(tmp_path, rois)
    cons = r.records["tile"].summary["consistency"]["prostate / rectum"]
    assert cons["overlap_mm3"] == 0.0 and cons["min_gap_mm"] > 0.0
    m = r.artifacts["renumber"]
    assert m.region_names == ("box", "prostate", "rectum")
    assert all(c["conforming"] for c in m.conformity.values())
    # no element of one structure touches the other: the two share no node
    pro = set(m.tets[m.region == 1].ravel().tolist())
    rec = set(m.tets[m.region == 2].ravel().tolist())
    assert not pro & rec


def test_two_lobes_of_one_roi_0_5_mm_apart_stay_two_bodies(tmp_path):
    """One ROI drawn as two loops 0.5 mm apart on every plane: two bodies, meshed apart (the gap is
    box tissue, not bridged by prostate elements), conforming."""
    rois = {"prostate": {z: [circle(30, 40, 9.75), circle(50, 40, 9.75)] for z in ZS}}
    r = _build(tmp_path, rois)
    assert r.records["tile"].summary["structures"]["prostate"]["bodies"] == 2
    m = r.artifacts["renumber"]
    assert all(c["conforming"] for c in m.conformity.values())
    pro = m.tets[m.region == 1]
    centres = m.points[pro].mean(axis=1)
    left, right = pro[centres[:, 0] < 40], pro[centres[:, 0] >= 40]
    assert len(left) > 20 and len(right) > 20
    assert not set(left.ravel().tolist()) & set(right.ravel().tolist())  # no prostate element spans the gap
