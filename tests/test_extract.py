"""Stage extract on real vendors' files and on synthetic cases for every validation rule."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from helpers import circle, make_patient, pydicom_rtstruct, testdata

from brachyprep.pipeline.adapters.dicomio import PatientDir
from brachyprep.pipeline.engine.scene import load_scene, scene_from_mapping
from brachyprep.pipeline.geometry.contours import signed_area, stacked_volume
from brachyprep.pipeline.inspection import inspect_patient
from brachyprep.pipeline.stages.extract import configure, extract
from brachyprep.runtime.errors import ContourError, DicomInputError
from brachyprep.samples.generate import sample_dir


def run(root, structures=None, strictness="warn", required=None, **inp):
    structures = structures or {"prostate": ["Prostate"]}
    req = {} if required is None else {"required": required}
    scene = scene_from_mapping(
        {
            "structures": {n: {"aliases": a, "material": "prostate", **req} for n, a in structures.items()},
            "input": {"strictness": strictness, **inp},
        }
    )
    return extract(PatientDir(root).load(), configure(scene))


def disc_planes(zs, r=10.0, cx=40.0, cy=40.0, n=24):
    return {z: [circle(cx, cy, r, n)] for z in zs}


# ----------------------------------------------------------------------------- real files


def test_eclipse_phantom_planes_and_spacing():
    scene = scene_from_mapping(
        {
            "structures": {
                "ptv": {"aliases": ["PTV"], "material": "prostate"},
                "rectum": {"aliases": ["Rectum"]},
                "bladder": {"aliases": ["Bladder"], "material": "tissue"},
            }
        }
    )
    cs = extract(PatientDir(testdata("eclipse_prostate_phantom")).load(), configure(scene))
    counts = {s.name: len(s.planes) for s in cs.structures}
    assert counts == {"ptv": 20, "rectum": 40, "bladder": 21}
    for s in cs.structures:
        assert np.allclose(np.diff(s.z), 2.5, atol=0.01)
        assert all(not l.hole and signed_area(l.points) > 0 for p in s.planes for l in p.loops)
    assert cs.images is None
    assert any("no image series" in w for w in cs.warnings)
    # RTSTRUCT only: the scene frame's z is the contour normal, patient-superior (axial here)
    assert np.allclose(cs.patient_from_scene[:3, 2], [0, 0, 1])


def test_eclipse_inspect_lists_empty_rois():
    r = inspect_patient(testdata("eclipse_prostate_phantom"), load_scene(None))
    assert r["rois"]["PROS"]["empty"] and r["rois"]["CTV"]["empty"]
    assert r["rois"]["PTV"]["planes"] == 20 and r["rois"]["PTV"]["uniform_spacing"]
    assert r["rois"]["Rectum"]["scene_structure"] == "rectum"


def test_breast_holes_and_multiple_loops_are_preserved():
    r = inspect_patient(testdata("dicompyler_breast"), load_scene(None))
    lung = r["rois"]["Lt Lung"]
    assert lung["holes"] == 77 and lung["loops"] == 165 and lung["max_outer_loops_per_plane"] == 3
    assert r["rois"]["BODY"]["max_outer_loops_per_plane"] == 4 and r["rois"]["BODY"]["branching"]
    cs = run(testdata("dicompyler_breast"), {"lung": ["Lt Lung"]})
    lung_s = cs.structure("lung")
    for plane in lung_s.planes:
        outers = [l for l in plane.loops if not l.hole]
        for hole in (l for l in plane.loops if l.hole):
            assert signed_area(hole.points) < 0  # clockwise
            from shapely.geometry import Point, Polygon

            assert any(Polygon(o.points).contains(Point(hole.points[0])) for o in outers)
    # The incomplete series (1 of 98 CT slices): planes off the slices are reported once per ROI.
    off = [w for w in cs.warnings if "not on an image slice" in w]
    assert len(off) == 1 and "80 of 80 contour planes" in off[0]


def test_mim_contours_land_on_their_ct_slices():
    r = inspect_patient(testdata("mim_ct5"), load_scene(None))
    assert r["image_series"]["modality"] == "CT" and r["image_series"]["slices"] == 5
    slices = set(r["image_series"]["slice_z_mm"])
    for name in ("ROI-1", "ROI-2", "ROI-3", "ROI-4"):
        roi = r["rois"][name]
        assert roi["planes"] == 3
        assert not any("not on an image slice" in w for w in roi["warnings"])
        assert {roi["z_min"], roi["z_max"]} <= slices
    assert any("ROI 4 'ROI-4' contour 2 (z = 5.00 mm): 1 exact duplicate point(s) removed" in n for n in r["notices"])


def test_oncentra_branching_is_preserved():
    r = inspect_patient(testdata("oncentra_gyn"), load_scene(None))
    assert r["rois"]["Sigmoid"]["max_outer_loops_per_plane"] == 3 and r["rois"]["Sigmoid"]["branching"]
    assert r["rois"]["Bowel"]["max_outer_loops_per_plane"] == 4
    assert r["rois"]["HR-CTV"]["spacing_min"] == pytest.approx(2.0, abs=0.01)
    assert r["rois"]["Bladder"]["scene_structure"] is None


def test_pydicom_meta_less_rtstruct_is_read(tmp_path):
    shutil.copy(pydicom_rtstruct(), tmp_path / "rtstruct.dcm")
    r = inspect_patient(tmp_path, load_scene(None))
    assert r["rois"]["patient"]["planes"] == 3 and r["rois"]["patient"]["points"] == 14
    assert r["rois"]["Isocenter 1"]["markers"] == 1  # POINT contour kept as a marker


def test_sample_patient_extracts_in_the_documented_frame():
    cs = extract(PatientDir(sample_dir()).load(), configure(load_scene(sample_dir() / "scene.toml")))
    g = cs.images.geometry
    assert (g.rows, g.columns) == (480, 640) and g.modality == "US"
    assert g.pixel_spacing == pytest.approx((10 / 55.3, 10 / 55.3), abs=1e-4)
    assert np.allclose(g.slice_z, np.arange(12) * 5.0)
    assert np.allclose(cs.patient_from_scene[:3, 3], [-57.85, -60.0, -25.0])
    assert [len(s.planes) for s in cs.structures] == [11, 11, 12]
    assert cs.images.pixels.shape == (12, 480, 640) and cs.images.pixels.dtype == np.uint8
    assert not cs.warnings  # the sample is clean; its double clicks are notices
    assert any("near-duplicate" in n and "Prostate" in n for n in cs.notices)


# ----------------------------------------------------------------------------- frames


def test_oblique_acquisition_keeps_shapes_and_puts_planes_on_slices(tmp_path):
    a = np.radians(20.0)
    iop = (1, 0, 0, 0, np.cos(a), np.sin(a))  # tilted 20 degrees about patient x
    make_patient(tmp_path, {"Prostate": disc_planes([0.0, 5.0, 10.0])}, iop=iop, slice_z=[0.0, 5.0, 10.0])
    cs = run(tmp_path)
    s = cs.structure("prostate")
    assert np.allclose(s.z, [0.0, 5.0, 10.0], atol=1e-3)
    area = abs(signed_area(s.planes[1].loops[0].points))
    assert area == pytest.approx(abs(signed_area(circle(40, 40, 10.0))), rel=1e-5)  # DS rounding
    assert np.allclose(s.planes[1].loops[0].points.mean(axis=0), [40, 40], atol=1e-3)
    assert not cs.warnings


def test_non_uniform_slice_spacing(tmp_path):
    zs = [0.0, 5.0, 8.0, 15.0]
    make_patient(tmp_path, {"Prostate": disc_planes(zs)}, slice_z=zs)
    s = run(tmp_path).structure("prostate")
    assert np.allclose(s.z, zs, atol=1e-3)
    # extent 15 mm plus half slabs of 5/2 and 7/2 mm beyond the end planes
    assert stacked_volume(s) == pytest.approx(abs(signed_area(s.planes[0].loops[0].points)) * 21.0, rel=1e-9)


def test_nested_loops_become_holes_whatever_their_winding(tmp_path):
    outer, inner = circle(40, 40, 15), circle(40, 40, 5)  # both counter-clockwise
    island = circle(40, 40, 2)[::-1]
    make_patient(tmp_path, {"Prostate": {5.0: [outer, inner, island]}})
    p = run(tmp_path).structure("prostate").planes[0]
    assert [l.hole for l in p.loops] == [False, True, False]
    assert [signed_area(l.points) > 0 for l in p.loops] == [True, False, True]


def test_rtstruct_only_uses_contour_normal_and_warns(tmp_path):
    make_patient(tmp_path, {"Prostate": disc_planes([0.0, 5.0])}, slice_z=None)
    cs = run(tmp_path)
    assert cs.images is None and any("no image series" in w for w in cs.warnings)
    with pytest.raises(DicomInputError, match="no image series"):
        run(tmp_path, strictness="raise")


# ----------------------------------------------------------------------------- validation rules


def test_missing_or_empty_roi_lists_the_rois_that_exist(tmp_path):
    make_patient(tmp_path, {"Prostate": disc_planes([0.0]), "Bladder": {}})
    with pytest.raises(
        ContourError, match=r"structure 'gland' is not in the structure set.*ROIs: 'Prostate', 'Bladder' \(empty\)"
    ):
        run(tmp_path, {"gland": ["gland"]})
    with pytest.raises(ContourError, match=r"structure 'bladder' is empty"):
        run(tmp_path, {"bladder": ["Bladder"]})


@pytest.mark.parametrize(
    "loops, match",
    [
        (
            [np.array([[30.0, 30.0], [35.0, 30.0]])],
            r"contour 3 \(z = 5.00 mm\): 2 distinct point\(s\), a closed contour needs 3; dropped",
        ),
        (
            [np.array([[30.0, 30.0], [45.0, 30.0], [30.0, 40.0], [40.0, 42.0]])],
            r"contour 3 \(z = 5.00 mm\): self-intersecting contour .* repaired",
        ),
        (
            [np.array([[30.0, 30.0], [40.0, 30.0], [50.0, 30.0]])],
            r"contour 3 \(z = 5.00 mm\): zero-area contour; dropped",
        ),
    ],
)
def test_bad_loops_warn_or_raise(tmp_path, loops, match):
    make_patient(tmp_path, {"Prostate": {0.0: [circle(40, 40, 12)], 5.0: [circle(40, 40, 12)] + loops}})
    cs = run(tmp_path)
    assert any(__import__("re").search(match, w) for w in cs.warnings), cs.warnings
    with pytest.raises(ContourError, match=match):
        run(tmp_path, strictness="raise")


def test_nan_coordinates(tmp_path):
    bad = circle(40, 40, 8)
    bad[3, 0] = np.nan
    make_patient(tmp_path, {"Prostate": {0.0: [circle(40, 40, 12)], 5.0: [bad]}})
    for strictness in ("warn", "raise"):  # damage, not an oddity: an error unless ignored
        with pytest.raises(ContourError, match=r"contour 2 \(plane z = 5.00 mm\): NaN or infinite coordinates"):
            run(tmp_path, strictness=strictness)
    w = run(tmp_path, strictness="ignore").warnings
    assert any("contour 2 (plane z = 5.00 mm): NaN or infinite" in x and "(dropped: input" in x for x in w), w


def test_far_outside_the_image_and_off_slice_planes(tmp_path):
    make_patient(
        tmp_path, {"Prostate": {0.0: [circle(40, 40, 10)], 2.5: [circle(40, 40, 10)], 5.0: [circle(300, 40, 10)]}}
    )
    w = run(tmp_path).warnings
    assert any("1 of 3 contour planes are not on an image slice (worst z = 2.50 mm, 2.50 mm" in x for x in w), w
    assert any("1 of 3 contour planes lie outside the reference image" in x for x in w), w


def test_frame_of_reference_mismatch(tmp_path):
    make_patient(tmp_path, {"Prostate": disc_planes([0.0, 5.0])}, roi_frame_uid="1.2.3.4")
    w = run(tmp_path).warnings
    assert any("ROI 'Prostate' has another frame of reference (FrameOfReferenceUID) than the image" in x for x in w)
    assert not any("1.2.3.4" in x for x in w), w  # warnings are written (build.json, cache): no UID in them
    with pytest.raises(DicomInputError, match="has another frame of reference"):
        run(tmp_path, strictness="raise")


def test_exact_and_near_duplicates(tmp_path):
    loop = circle(40, 40, 10, n=20)
    loop = np.insert(loop, 5, loop[4], axis=0)  # exact duplicate
    loop = np.insert(loop, 10, loop[9] + [0.2, 0.1], axis=0)  # double click
    loop = np.vstack([loop, loop[:1]])  # repeated closing point
    make_patient(tmp_path, {"Prostate": {0.0: [loop], 5.0: [circle(40, 40, 10)]}})
    cs = run(tmp_path, strictness="raise")  # duplicates are repaired silently even under "raise"
    assert len(cs.structure("prostate").planes[0].loops[0].points) == 21
    assert any("contour 1 (z = 0.00 mm): 2 exact duplicate point(s) removed" in n for n in cs.notices)
    assert any("1 near-duplicate point pair(s)" in n for n in cs.notices)


def test_gaps_are_reported(tmp_path):
    zs = [0.0, 5.0, 10.0, 15.0, 20.0]
    make_patient(tmp_path, {"Prostate": disc_planes([0.0, 5.0, 20.0])}, slice_z=zs)
    assert any(
        "gap between z = 5.00 and 20.00 mm (15.00 mm, 3.0x the 5.00 mm spacing)" in w for w in run(tmp_path).warnings
    )


def test_damaged_sequences(tmp_path):
    def damage(rs):
        rs.ROIContourSequence[0].ContourSequence[0].NumberOfContourPoints = 10
        extra = type(rs.ROIContourSequence[0])()
        extra.ReferencedROINumber = 99
        rs.ROIContourSequence.append(extra)

    make_patient(tmp_path, {"Prostate": disc_planes([0.0, 5.0])}, extra_rs=damage)
    w = run(tmp_path).warnings
    assert any("NumberOfContourPoints = 10 but ContourData holds 24 points; using ContourData" in x for x in w)
    assert any("references ROI number 99, which StructureSetROISequence does not define" in x for x in w)
    with pytest.raises(DicomInputError, match="NumberOfContourPoints = 10"):
        run(tmp_path, strictness="raise")


def test_missing_sequences_are_errors(tmp_path):
    make_patient(tmp_path, {"Prostate": disc_planes([0.0])}, extra_rs=lambda rs: delattr(rs, "ROIContourSequence"))
    with pytest.raises(DicomInputError, match=r"RS\.dcm: RTSTRUCT has no ROIContourSequence, a Type 1 sequence"):
        run(tmp_path)


def test_open_and_point_contours_are_markers(tmp_path):
    make_patient(tmp_path, {"Seeds": disc_planes([0.0, 5.0], n=4)}, contour_type="POINT")
    cs = run(tmp_path, {"seeds": ["Seeds"]}, required=False)
    assert cs.structure("seeds").planes == () and len(cs.structure("seeds").markers) == 8
    with pytest.raises(ContourError, match=r"has no usable closed contour \(only 8 marker points\)"):
        run(tmp_path, {"seeds": ["Seeds"]}, required=True)


def test_discovery_two_rtstructs_non_dicom_and_no_rtstruct(tmp_path):
    make_patient(tmp_path / "p", {"Prostate": disc_planes([0.0, 5.0])})
    (tmp_path / "p" / "notes.txt").write_text("not dicom")
    shutil.copy(tmp_path / "p" / "RS.dcm", tmp_path / "p" / "RS_copy.dcm")
    with pytest.raises(
        DicomInputError, match=r"2 RTSTRUCTs found: RS\.dcm .*RS_copy\.dcm.*fix: name one in scene\.toml"
    ):
        run(tmp_path / "p")
    cs = run(tmp_path / "p", rtstruct="RS_copy.dcm")
    assert cs.rtstruct == "RS_copy.dcm"
    assert any("skipped notes.txt" in n for n in cs.notices)
    with pytest.raises(DicomInputError, match="input.rtstruct = 'nope.dcm' matches no RTSTRUCT"):
        run(tmp_path / "p", rtstruct="nope.dcm")
    (tmp_path / "p" / "RS.dcm").unlink()
    (tmp_path / "p" / "RS_copy.dcm").unlink()
    with pytest.raises(
        DicomInputError, match=r"no RTSTRUCT found \(5 DICOM files, modalities: US; 1 non-DICOM files skipped\)"
    ):
        run(tmp_path / "p")


def test_empty_and_missing_directories(tmp_path):
    with pytest.raises(DicomInputError, match="holds no files"):
        PatientDir(tmp_path).manifest()
    with pytest.raises(DicomInputError, match="does not exist"):
        PatientDir(tmp_path / "nope")
