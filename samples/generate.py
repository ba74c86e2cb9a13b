"""Deterministic generator of the synthetic TRUS sample patient ``trus_phantom``.

It imitates the thesis's data (3.1.1, 3.1.3, 4.1): a transverse TRUS volume
study of 12 slices 5 mm apart, 640 x 480 8-bit B-mode images at 55.3 pixels/cm,
stored as a DICOM US series (ImagePositionPatient, ImageOrientationPatient,
PixelSpacing, one frame of reference), and an RTSTRUCT with prostate, urethra
and rectum contours "clicked" on those slices: clicked pixels 1-4 mm apart,
denser at apex and base (about as many clicks on the short apical contours as
mid-gland), some double clicks < 0.5 mm apart, the prostate 3-4.5 cm wide with a
flattened posterior side, the urethra a small loop inside it, the rectum below
it around the probe.

Geometry, in the scene frame of :mod:`brachyprep.pipeline.geometry.frames` (x = image
columns, y = image rows = posterior, z = slice normal = patient superior): the
probe axis is at (57.85, 78.0) mm; slice k is at z = 5 k mm, k = 0 (apex) ...
11 (past the base, showing the bladder).  Images are synthesised from an
echogenicity map times fully developed speckle (Rayleigh envelope of band-
limited complex noise), log-compressed to 8 bits, inside a 170 degree fan.

Usage::

    python -m brachyprep.samples.generate OUT_DIR     # writes OUT_DIR/*.dcm

The same seed gives byte-identical files (a test checks the committed copy).
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from brachyprep.samples.dicomwriter import RTSTRUCT_STORAGE, US_IMAGE_STORAGE, file_dataset, uid

__all__ = ["SampleSpec", "generate", "SAMPLE_NAME", "sample_dir", "main"]

log = logging.getLogger(__name__)

SAMPLE_NAME = "trus_phantom"

DETACHED_STUDY = "1.2.840.10008.3.1.2.3.1"


@dataclass(frozen=True)
class SampleSpec:
    seed: int = 20070101
    n_slices: int = 12
    slice_spacing: float = 5.0  # mm
    rows: int = 480
    columns: int = 640
    pixels_per_cm: float = 55.3
    probe_axis: tuple[float, float] = (57.85, 78.0)  # scene x, y, mm
    probe_radius: float = 9.0  # mm
    prostate_slices: tuple[int, int] = (0, 10)  # first, last slice index (apex, base)
    prostate_half_width: float = 21.0  # mm, mid-gland (42 mm wide)
    prostate_half_height: float = 15.0  # mm, mid-gland
    prostate_centre_y: float = 46.0  # mm
    urethra_radius: float = 2.6  # mm
    rectum_edge_margin: float = 5.0  # mm between the rectum contour and the image's bottom edge
    patient_origin: tuple[float, float, float] = (-57.85, -60.0, -25.0)  # IPP of slice 0, patient mm
    patient_name: str = "PHANTOM^TRUS SAMPLE"  # synthetic; never copied into bundles

    @property
    def pixel_spacing(self) -> float:
        return 10.0 / self.pixels_per_cm


def sample_dir() -> Path:
    """The committed sample patient directory shipped with the package."""
    return Path(__file__).resolve().parent / SAMPLE_NAME


# ----------------------------------------------------------------------------- anatomy


def _profile(k: int, spec: SampleSpec) -> float:
    """Relative prostate size on slice k: small at apex, largest a little above mid-gland."""
    k0, k1 = spec.prostate_slices
    t = (k - k0 + 0.5) / (k1 - k0 + 1.0)  # (0, 1) apex -> base
    return float(0.35 + 0.65 * np.sin(np.pi * t) ** 0.7 * (1.0 - 0.15 * t))


def _prostate_radius(theta: np.ndarray, k: int, spec: SampleSpec, wobble: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prostate boundary (x, y) offsets from its centre for angles theta; y > 0 is posterior."""
    s = _profile(k, spec)
    a, b = spec.prostate_half_width * s, spec.prostate_half_height * s
    c, sn = np.cos(theta), np.sin(theta)
    # Anterior half: ellipse; posterior half: flattened (superellipse-like, 0.72 of the height).
    post = sn > 0
    x = a * np.sign(c) * np.abs(c) ** np.where(post, 0.7, 1.0)
    y = b * sn * np.where(post, 0.72 * np.abs(sn) ** -0.35, 1.0)
    y = np.where(post, np.minimum(y, 0.72 * b), y)
    r = 1.0 + wobble
    return x * r, y * r


def _wobble(rng: np.random.Generator, theta: np.ndarray, amp: float = 0.04) -> np.ndarray:
    out = np.zeros_like(theta)
    for h in (2, 3, 4):
        out += amp / h * rng.standard_normal() * np.cos(h * theta + rng.uniform(0, 2 * np.pi))
    return out


def _centre(k: int, spec: SampleSpec) -> tuple[float, float]:
    k0, k1 = spec.prostate_slices
    t = (k - k0) / max(1, k1 - k0)
    return spec.probe_axis[0] + 0.8 * np.sin(2.0 * t), spec.prostate_centre_y - 2.5 * np.sin(np.pi * t)


def _urethra_centre(k: int, spec: SampleSpec) -> tuple[float, float]:
    cx, cy = _centre(k, spec)
    s = _profile(k, spec)
    return cx + 0.4, cy - 0.3 * spec.prostate_half_height * s


def _rectum(theta: np.ndarray, k: int, spec: SampleSpec) -> tuple[np.ndarray, np.ndarray]:
    px, py = spec.probe_axis
    a, b = 17.0 + 0.3 * np.sin(0.6 * k), 12.0
    x = px + a * np.cos(theta)
    y = py + b * np.sin(theta) * np.where(np.sin(theta) < 0, 1.0, 1.25)
    bottom = (spec.rows - 1) * spec.pixel_spacing - spec.rectum_edge_margin
    return x, np.minimum(y, bottom)  # the rectum contour stops short of the image edge


def _click(rng: np.random.Generator, curve, n: int, spec: SampleSpec) -> np.ndarray:
    """Clicked points along a closed curve: n jittered angles, snapped to pixel centres, with double clicks.

    A double click lands 0.2-0.42 mm from the first, roughly on toward the next
    click (a hand that slipped, not one that went back).  Draws that happen to
    give a self-intersecting polygon (possible after pixel snapping) are redrawn,
    so the sample's contours are valid and its oddities are only the intended ones.
    """
    from shapely.geometry import Polygon

    px = spec.pixel_spacing
    while True:
        base = np.sort((np.arange(n) + rng.uniform(-0.3, 0.3, n)) / n * 2 * np.pi + rng.uniform(0, 2 * np.pi))
        x, y = curve(base)
        pts = np.c_[x, y]
        out = []
        for i, p in enumerate(pts):
            out.append(p)
            if rng.random() < 0.09:
                ahead = pts[(i + 1) % len(pts)] - p
                ang = np.arctan2(ahead[1], ahead[0]) + rng.uniform(-0.5, 0.5)
                out.append(p + rng.uniform(0.2, 0.42) * np.array([np.cos(ang), np.sin(ang)]))
        snapped = np.round(np.asarray(out) / px) * px
        keep = np.r_[True, np.linalg.norm(np.diff(snapped, axis=0), axis=1) > 0]
        snapped = snapped[keep]
        if Polygon(snapped).is_valid:
            return snapped


def contours(spec: SampleSpec) -> dict[str, dict[int, np.ndarray]]:
    """Scene-frame (x, y) clicked contours by structure and slice index."""
    rng = np.random.default_rng(spec.seed)
    out: dict[str, dict[int, np.ndarray]] = {"Prostate": {}, "Urethra": {}, "Rectum": {}}
    k0, k1 = spec.prostate_slices
    for k in range(spec.n_slices):
        if k0 <= k <= k1:
            cx, cy = _centre(k, spec)
            wob = (rng.standard_normal(3), rng.uniform(0, 2 * np.pi, 3))

            def prostate_curve(th, k=k, cx=cx, cy=cy, wob=wob):
                w = sum(0.035 / h * wob[0][i] * np.cos(h * th + wob[1][i]) for i, h in enumerate((2, 3, 4)))
                x, y = _prostate_radius(th, k, spec, w)
                return cx + x, cy + y

            s = _profile(k, spec)
            n = int(round(15 + 11 * s))
            out["Prostate"][k] = _click(rng, prostate_curve, n, spec)
            ux, uy = _urethra_centre(k, spec)
            r = spec.urethra_radius

            def urethra_curve(th, ux=ux, uy=uy, r=r):
                return ux + r * np.cos(th), uy + 0.85 * r * np.sin(th)

            out["Urethra"][k] = _click(rng, urethra_curve, 8, spec)
        out["Rectum"][k] = _click(rng, lambda th, k=k: _rectum(th, k, spec), 24, spec)
    return out


# ----------------------------------------------------------------------------- images


def _inside(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MPath

    pts = np.c_[px.ravel(), py.ravel()]
    return MPath(poly).contains_points(pts).reshape(px.shape)


def images(spec: SampleSpec, cont: dict[str, dict[int, np.ndarray]]) -> np.ndarray:
    """(n_slices, rows, columns) uint8 B-mode images."""
    from scipy import ndimage

    rng = np.random.default_rng(spec.seed + 1)
    ps = spec.pixel_spacing
    yy, xx = np.mgrid[0 : spec.rows, 0 : spec.columns].astype(np.float64) * ps
    pxa, pya = spec.probe_axis
    dx, dy = xx - pxa, yy - pya
    rad = np.hypot(dx, dy)
    ang = np.degrees(np.arctan2(dx, -dy))  # 0 = straight anterior (up)
    fan = (np.abs(ang) <= 85.0) & (rad >= spec.probe_radius) & (rad <= 95.0)
    stack = np.zeros((spec.n_slices, spec.rows, spec.columns), dtype=np.uint8)
    low = ndimage.gaussian_filter(rng.standard_normal((spec.rows, spec.columns)), 25.0)
    low /= np.abs(low).max()
    for k in range(spec.n_slices):
        echo = 0.6 + 0.12 * low
        if k in cont["Prostate"]:
            inner = _inside(xx, yy, cont["Prostate"][k])
            tex = ndimage.gaussian_filter(rng.standard_normal(inner.shape), 6.0)
            echo = np.where(inner, 0.24 + 0.5 * tex, echo)
            edge = ndimage.binary_dilation(inner, iterations=5) & ~ndimage.binary_erosion(inner, iterations=3)
            echo = np.where(edge, 1.1, echo)
            ur = _inside(xx, yy, cont["Urethra"][k])
            ring = ndimage.binary_dilation(ur, iterations=3) & ~ur
            echo = np.where(ring, 0.95, np.where(ur, 0.12, echo))
        z = k * spec.slice_spacing
        if z >= 40.0:  # bladder at and beyond the base: anechoic, anterior
            grow = (z - 35.0) / 20.0
            bx, by = pxa, spec.prostate_centre_y - 16.0 + 8.0 * grow
            blad = ((xx - bx) / (30.0 * grow + 8.0)) ** 2 + ((yy - by) / (14.0 * grow + 4.0)) ** 2 < 1.0
            if k in cont["Prostate"]:
                blad &= ~ndimage.binary_dilation(_inside(xx, yy, cont["Prostate"][k]), iterations=6)
            echo = np.where(blad, 0.06, echo)
        rect = _inside(xx, yy, cont["Rectum"][k])
        wall = rect & (rad > spec.probe_radius + 2.0)
        echo = np.where(wall, 0.9, echo)
        echo = np.where(rect & ~wall, 0.25, echo)
        echo = ndimage.gaussian_filter(echo, 1.2)
        noise = rng.standard_normal((2, spec.rows, spec.columns))
        field = ndimage.gaussian_filter(noise[0], (0.9, 1.6)) + 1j * ndimage.gaussian_filter(noise[1], (0.9, 1.6))
        env = np.abs(field)
        env /= np.sqrt(np.mean(env**2))
        atten = np.exp(-0.006 * np.clip(rad - spec.probe_radius, 0, None))
        amp = echo * env * atten
        db = 20.0 * np.log10(np.maximum(amp, 1e-4))
        img = np.clip((db + 30.0) / 36.0, 0.0, 1.0) * 255.0
        stack[k] = np.where(fan, img, 0.0).astype(np.uint8)
    return stack


# ----------------------------------------------------------------------------- DICOM


def _uid(*parts: object) -> str:
    return uid("brachyprep-sample", *parts)


def _ds(value: float) -> str:
    return f"{value:.4f}"


def _common(ds, spec: SampleSpec, study_uid: str, frame_uid: str) -> None:
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.PatientName = spec.patient_name
    ds.PatientID = "BP-SAMPLE-0001"
    ds.PatientBirthDate = "19450101"
    ds.PatientSex = "M"
    ds.StudyInstanceUID = study_uid
    ds.StudyDate = "20070101"
    ds.StudyTime = "090000"
    ds.StudyID = "1"
    ds.AccessionNumber = ""
    ds.ReferringPhysicianName = ""
    ds.Manufacturer = "brachyprep synthetic phantom"
    ds.FrameOfReferenceUID = frame_uid
    ds.PositionReferenceIndicator = ""


def generate(out_dir: Path, spec: SampleSpec | None = None) -> list[Path]:
    """Write the sample patient (US_000.dcm ... and RS.dcm) into ``out_dir``; return the paths."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    spec = spec or SampleSpec()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cont = contours(spec)
    stack = images(spec, cont)
    study_uid, frame_uid = _uid("study", spec.seed), _uid("frame", spec.seed)
    us_series, rs_series = _uid("us-series", spec.seed), _uid("rs-series", spec.seed)
    sop_uids = [_uid("us", spec.seed, k) for k in range(spec.n_slices)]
    ps = spec.pixel_spacing
    origin = np.asarray(spec.patient_origin)
    written = []
    for k in range(spec.n_slices):
        ds = file_dataset(US_IMAGE_STORAGE, sop_uids[k])
        _common(ds, spec, study_uid, frame_uid)
        ds.Modality = "US"
        ds.SeriesInstanceUID = us_series
        ds.SeriesNumber = 1
        ds.SeriesDescription = "TRUS volume study"
        ds.InstanceNumber = k + 1
        ds.ImageType = ["ORIGINAL", "PRIMARY"]
        ds.ImagePositionPatient = [_ds(v) for v in origin + [0.0, 0.0, k * spec.slice_spacing]]
        ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
        ds.PixelSpacing = [_ds(ps), _ds(ps)]
        ds.SliceLocation = _ds(origin[2] + k * spec.slice_spacing)
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.Rows, ds.Columns = spec.rows, spec.columns
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
        ds.PixelData = stack[k].tobytes()
        path = out_dir / f"US_{k:03d}.dcm"
        ds.save_as(path, enforce_file_format=True)
        written.append(path)

    rs = file_dataset(RTSTRUCT_STORAGE, _uid("rs", spec.seed))
    _common(rs, spec, study_uid, frame_uid)
    del rs.FrameOfReferenceUID, rs.PositionReferenceIndicator
    rs.Modality = "RTSTRUCT"
    rs.SeriesInstanceUID = rs_series
    rs.SeriesNumber = 2
    rs.InstanceNumber = 1
    rs.StructureSetLabel = "TRUS plan"
    rs.StructureSetDate, rs.StructureSetTime = "20070101", "093000"

    def image_ref(k: int) -> Dataset:
        ref = Dataset()
        ref.ReferencedSOPClassUID = US_IMAGE_STORAGE
        ref.ReferencedSOPInstanceUID = sop_uids[k]
        return ref

    series_ref = Dataset()
    series_ref.SeriesInstanceUID = us_series
    series_ref.ContourImageSequence = Sequence([image_ref(k) for k in range(spec.n_slices)])
    study_ref = Dataset()
    study_ref.ReferencedSOPClassUID = DETACHED_STUDY
    study_ref.ReferencedSOPInstanceUID = study_uid
    study_ref.RTReferencedSeriesSequence = Sequence([series_ref])
    frame_ref = Dataset()
    frame_ref.FrameOfReferenceUID = frame_uid
    frame_ref.RTReferencedStudySequence = Sequence([study_ref])
    rs.ReferencedFrameOfReferenceSequence = Sequence([frame_ref])

    colours = {"Prostate": [0, 255, 0], "Urethra": [255, 255, 0], "Rectum": [165, 80, 40]}
    rois, roi_contours, observations = [], [], []
    for number, (name, slices) in enumerate(cont.items(), start=1):
        roi = Dataset()
        roi.ROINumber = number
        roi.ReferencedFrameOfReferenceUID = frame_uid
        roi.ROIName = name
        roi.ROIGenerationAlgorithm = "MANUAL"
        rois.append(roi)
        rc = Dataset()
        rc.ROIDisplayColor = colours[name]
        rc.ReferencedROINumber = number
        seq = []
        for k, xy in sorted(slices.items()):
            c = Dataset()
            c.ContourImageSequence = Sequence([image_ref(k)])
            c.ContourGeometricType = "CLOSED_PLANAR"
            c.NumberOfContourPoints = len(xy)
            patient = np.c_[xy + origin[:2], np.full(len(xy), origin[2] + k * spec.slice_spacing)]
            c.ContourData = [_ds(v) for v in patient.ravel()]
            seq.append(c)
        rc.ContourSequence = Sequence(seq)
        roi_contours.append(rc)
        obs = Dataset()
        obs.ObservationNumber = number
        obs.ReferencedROINumber = number
        obs.RTROIInterpretedType = "ORGAN"
        obs.ROIInterpreter = ""
        observations.append(obs)
    rs.StructureSetROISequence = Sequence(rois)
    rs.ROIContourSequence = Sequence(roi_contours)
    rs.RTROIObservationsSequence = Sequence(observations)
    path = out_dir / "RS.dcm"
    rs.save_as(path, enforce_file_format=True)
    written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m brachyprep.samples.generate", description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    args = parser.parse_args(argv)
    generate(args.out_dir)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
