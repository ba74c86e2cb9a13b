"""The committed sample patient: reproducible from its generator and thesis-like."""

from __future__ import annotations

import numpy as np
import pydicom
import pytest
from shapely.geometry import Polygon

from brachyprep.samples.generate import SampleSpec, generate, sample_dir

SAMPLE = sample_dir()


def test_generator_reproduces_the_committed_files_byte_for_byte(tmp_path):
    written = generate(tmp_path)
    committed = sorted(p.name for p in SAMPLE.glob("*.dcm"))
    assert sorted(p.name for p in written) == committed
    for p in written:
        assert p.read_bytes() == (SAMPLE / p.name).read_bytes(), p.name


def test_sample_is_small():
    assert sum(p.stat().st_size for p in SAMPLE.iterdir()) < 5 * 2**20


@pytest.fixture(scope="module")
def series():
    return [pydicom.dcmread(p) for p in sorted(SAMPLE.glob("US_*.dcm"))]


@pytest.fixture(scope="module")
def rtstruct():
    return pydicom.dcmread(SAMPLE / "RS.dcm")


def test_us_series_looks_like_the_thesis_volume_study(series):
    assert len(series) == 12
    assert {ds.Modality for ds in series} == {"US"}
    assert {(ds.Rows, ds.Columns, ds.BitsAllocated) for ds in series} == {(480, 640, 8)}
    assert float(series[0].PixelSpacing[0]) == pytest.approx(10 / 55.3, abs=1e-4)
    z = np.array([float(ds.ImagePositionPatient[2]) for ds in series])
    assert np.allclose(np.diff(z), 5.0)
    assert len({ds.FrameOfReferenceUID for ds in series}) == 1
    assert series[0].pixel_array.dtype == np.uint8


def _contours(rs):
    names = {r.ROINumber: r.ROIName for r in rs.StructureSetROISequence}
    out = {}
    for rc in rs.ROIContourSequence:
        planes = {}
        for c in rc.ContourSequence:
            p = np.array(c.ContourData, dtype=float).reshape(-1, 3)
            planes[round(p[0, 2], 3)] = p[:, :2]
        out[names[rc.ReferencedROINumber]] = planes
    return out


def test_rtstruct_references_the_slices_and_has_the_three_structures(series, rtstruct):
    sops = {ds.SOPInstanceUID for ds in series}
    refs = {
        ci.ReferencedSOPInstanceUID
        for rc in rtstruct.ROIContourSequence
        for c in rc.ContourSequence
        for ci in c.ContourImageSequence
    }
    assert refs <= sops
    c = _contours(rtstruct)
    assert {k: len(v) for k, v in c.items()} == {"Prostate": 11, "Urethra": 11, "Rectum": 12}


def test_contours_are_clicked_like_the_thesis_describes(rtstruct):
    c = _contours(rtstruct)
    prostate = c["Prostate"]
    steps = {z: np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1) for z, p in prostate.items()}
    allsteps = np.concatenate(list(steps.values()))
    assert 1.0 <= np.median(allsteps) <= 4.0
    assert 5 <= np.sum(allsteps < 0.5) <= 40  # some double clicks
    zs = sorted(prostate)
    mid = zs[len(zs) // 2]
    assert np.median(steps[zs[0]]) < np.median(steps[mid]) and np.median(steps[zs[-1]]) < np.median(steps[mid])
    widths = {z: np.ptp(p[:, 0]) for z, p in prostate.items()}
    assert 30.0 <= max(widths.values()) <= 45.0
    for z, p in prostate.items():
        poly = Polygon(p)
        assert poly.is_valid
        cy = poly.centroid.y
        # flattened posterior (+y, toward the probe): the posterior half is shallower
        assert p[:, 1].max() - cy < cy - p[:, 1].min()
        assert poly.contains(Polygon(c["Urethra"][z]))
        rect = Polygon(c["Rectum"][z])
        assert not poly.intersects(rect) and rect.centroid.y > poly.centroid.y


def test_images_show_the_anatomy(series, rtstruct):
    from matplotlib.path import Path as MPath

    c = _contours(rtstruct)
    spec = SampleSpec()
    k = 5
    img = series[k].pixel_array.astype(float)
    z = float(series[k].ImagePositionPatient[2])
    origin = np.array([float(v) for v in series[k].ImagePositionPatient[:2]])
    yy, xx = np.mgrid[0:480, 0:640] * spec.pixel_spacing
    pts = np.c_[xx.ravel(), yy.ravel()] + origin
    inside = MPath(c["Prostate"][round(z, 3)]).contains_points(pts).reshape(img.shape)
    urethra = MPath(c["Urethra"][round(z, 3)]).contains_points(pts).reshape(img.shape)
    ring = np.zeros_like(inside)
    ring[150:200, 100:200] = True  # tissue anterior-lateral to the gland
    assert img[inside & ~urethra].mean() < img[ring & ~inside].mean() - 10  # hypoechoic gland
    assert img[urethra].mean() < img[inside & ~urethra].mean()
