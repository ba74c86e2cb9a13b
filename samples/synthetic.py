"""Small synthetic patient directories written in code: an image series and an RTSTRUCT with
the contours given (DICOM via pydicom).  The tests' hard cases and ``brachyprep bench``'s
stability section both build from these.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from brachyprep.samples.dicomwriter import RTSTRUCT_STORAGE, US_IMAGE_STORAGE, file_dataset, uid

__all__ = ["circle", "make_patient"]


def circle(cx: float, cy: float, r: float, n: int = 24, phase: float = 0.0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.c_[cx + r * np.cos(t), cy + r * np.sin(t)]


def _uid(*parts) -> str:
    return uid("brachyprep-tests", *parts)


def make_patient(
    root: Path,
    rois: dict[str, dict[float, list[np.ndarray]]],
    *,
    slice_z: Iterable[float] | None = (0.0, 5.0, 10.0, 15.0, 20.0),
    iop=(1, 0, 0, 0, 1, 0),
    origin=(-40.0, -40.0, 0.0),
    spacing: float = 0.5,
    size: tuple[int, int] = (160, 160),
    frame_uid: str | None = None,
    roi_frame_uid: str | None = None,
    patient_name: str = "TEST^PATIENT",
    contour_type: str = "CLOSED_PLANAR",
    extra_rs=None,
    modality: str = "US",
) -> Path:
    """Write a small image series + RTSTRUCT.

    rois : ROI name -> {slice-plane offset along the normal (mm): [loops]}, each
        loop (m, 2) in-plane mm relative to ``origin`` along the row/column directions,
        or (m, 3) already in patient mm.
    slice_z : slice offsets along the normal (mm); None writes no image series.
    """
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    iop = np.asarray(iop, dtype=float)
    ex, ey = iop[:3], iop[3:]
    ez = np.cross(ex, ey)
    o = np.asarray(origin, dtype=float)
    study, series, frame = _uid("study", root), _uid("series", root), frame_uid or _uid("frame", root)

    def fds(sop_class, sop_uid):
        ds = file_dataset(sop_class, sop_uid)
        ds.PatientName, ds.PatientID, ds.StudyInstanceUID = patient_name, "ID-0001", study
        return ds

    sops = []
    if slice_z is not None:
        for k, z in enumerate(slice_z):
            sop = _uid("img", root, k)
            sops.append((z, sop))
            ds = fds(US_IMAGE_STORAGE, sop)
            ds.Modality = modality
            ds.SeriesInstanceUID, ds.FrameOfReferenceUID = series, frame
            ds.ImagePositionPatient = [f"{v:.4f}" for v in o + z * ez]
            ds.ImageOrientationPatient = [f"{v:.6f}" for v in iop]
            ds.PixelSpacing = [f"{spacing}", f"{spacing}"]
            ds.Rows, ds.Columns = size
            ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
            ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
            ds.PixelData = np.full(size, 100, dtype=np.uint8).tobytes()
            ds.save_as(root / f"IMG_{k:03d}.dcm", enforce_file_format=True)
    rs = fds(RTSTRUCT_STORAGE, _uid("rs", root))
    rs.Modality = "RTSTRUCT"
    rs.SeriesInstanceUID = _uid("rs-series", root)
    ref_series = Dataset()
    ref_series.SeriesInstanceUID = series
    ref_study = Dataset()
    ref_study.RTReferencedSeriesSequence = Sequence([ref_series])
    ref_frame = Dataset()
    ref_frame.FrameOfReferenceUID = frame
    ref_frame.RTReferencedStudySequence = Sequence([ref_study])
    rs.ReferencedFrameOfReferenceSequence = Sequence([ref_frame])
    ssroi, roic = [], []
    for num, (name, planes) in enumerate(rois.items(), start=1):
        item = Dataset()
        item.ROINumber, item.ROIName = num, name
        item.ReferencedFrameOfReferenceUID = roi_frame_uid or frame
        ssroi.append(item)
        rc = Dataset()
        rc.ReferencedROINumber = num
        cs = []
        for z, loops in planes.items():
            for loop in loops:
                loop = np.asarray(loop, dtype=float)
                pts = loop if loop.shape[1] == 3 else o + z * ez + loop[:, :1] * ex + loop[:, 1:2] * ey
                c = Dataset()
                c.ContourGeometricType = contour_type
                c.NumberOfContourPoints = len(pts)
                c.ContourData = [f"{v:.4f}" if np.isfinite(v) else "nan" for v in pts.ravel()]
                cs.append(c)
        rc.ContourSequence = Sequence(cs)
        roic.append(rc)
    rs.StructureSetROISequence = Sequence(ssroi)
    rs.ROIContourSequence = Sequence(roic)
    if extra_rs is not None:
        extra_rs(rs)
    rs.save_as(root / "RS.dcm", enforce_file_format=True)
    return root
