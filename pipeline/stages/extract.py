"""Stage ``extract``: DICOM-RT contours and reference image geometry (thesis 3.1.2).

Input: the parsed patient files.  Output: a :class:`ContourSet` in the scene
frame (:mod:`brachyprep.pipeline.geometry.frames`) with, per scene structure, its planes,
each holding outer loops (counter-clockwise) and holes (clockwise), plus the
reference image slices.  Oddities are handled by the scene's
``input.strictness`` (:class:`~brachyprep.pipeline.engine.strictness.Issues`).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np

from brachyprep.pipeline.adapters.dicomio import DicomFile, PatientFiles
from brachyprep.pipeline.engine.dag import SOURCE, register_stage
from brachyprep.pipeline.engine.scene import Scene, normalise_name
from brachyprep.pipeline.engine.strictness import Issues
from brachyprep.pipeline.geometry import frames
from brachyprep.pipeline.geometry.contours import (
    ContourSet,
    ImageGeometry,
    Loop,
    Plane,
    ReferenceImages,
    Structure,
    signed_area,
    uid_digest,
)
from brachyprep.runtime.errors import ContourError, DicomInputError
from brachyprep.runtime.tolerances import tol

__all__ = ["ExtractConfig", "StructureSpec", "extract", "configure", "RTSTRUCT_SOP_CLASS", "IMAGE_MODALITIES"]

log = logging.getLogger(__name__)

RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"
#: Modalities accepted as the reference image series.
IMAGE_MODALITIES = ("US", "CT", "MR")
_SURFACE_TYPES = ("CLOSED_PLANAR",)
_MARKER_TYPES = ("POINT", "OPEN_PLANAR", "OPEN_NONPLANAR", "CLOSEDPLANAR_XOR")


@dataclass(frozen=True)
class StructureSpec:
    name: str
    aliases: tuple[str, ...]  # normalised ROI names
    required: bool


@dataclass(frozen=True)
class ExtractConfig:
    structures: tuple[StructureSpec, ...]
    rtstruct: str = ""
    series: str = ""
    strictness: str = "warn"


def configure(scene: Scene) -> ExtractConfig:
    specs = tuple(
        StructureSpec(name=name, aliases=tuple(normalise_name(a) for a in s["aliases"]), required=bool(s["required"]))
        for name, s in scene.get("structures").items()
    )
    inp = scene.get("input")
    return ExtractConfig(structures=specs, rtstruct=inp["rtstruct"], series=inp["series"], strictness=inp["strictness"])


# ----------------------------------------------------------------------------- discovery


def _modality(ds: Any) -> str:
    return str(getattr(ds, "Modality", "") or "").upper()


def _is_rtstruct(f: DicomFile) -> bool:
    return _modality(f.dataset) == "RTSTRUCT" or str(getattr(f.dataset, "SOPClassUID", "")) == RTSTRUCT_SOP_CLASS


def _is_image(f: DicomFile) -> bool:
    return _modality(f.dataset) in IMAGE_MODALITIES and "PixelData" in f.dataset


def _pick_rtstruct(files: PatientFiles, cfg: ExtractConfig) -> DicomFile:
    rts = [f for f in files.files if _is_rtstruct(f)]
    if cfg.rtstruct:
        chosen = [
            f for f in rts if f.relpath == cfg.rtstruct or str(getattr(f.dataset, "SOPInstanceUID", "")) == cfg.rtstruct
        ]
        if not chosen:
            names = ", ".join(f.relpath for f in rts) or "none"
            raise DicomInputError(
                f"{files.root}: input.rtstruct = '{cfg.rtstruct}' matches no RTSTRUCT; RTSTRUCTs found: {names}",
                hint="give a file name relative to PATIENT_DIR or a SOPInstanceUID",
            )
        return chosen[0]
    if not rts:
        others = sorted({_modality(f.dataset) or "?" for f in files.files})
        raise DicomInputError(
            f"{files.root}: no RTSTRUCT found ({len(files.files)} DICOM files, modalities: "
            f"{', '.join(others) or 'none'}; "
            f"{len(files.skipped)} non-DICOM files skipped)",
            hint="add the structure set (RTSTRUCT) exported with the images",
        )
    if len(rts) > 1:
        names = ", ".join(
            f"{f.relpath} (StructureSetLabel '{getattr(f.dataset, 'StructureSetLabel', '')}')" for f in rts
        )
        raise DicomInputError(
            f"{files.root}: {len(rts)} RTSTRUCTs found: {names}",
            hint='name one in scene.toml: [input] rtstruct = "<file name>"',
        )
    return rts[0]


def _referenced_series(rt: Any) -> tuple[set[str], set[str]]:
    """(series UIDs, image SOP instance UIDs) the RTSTRUCT references."""
    series, sops = set(), set()
    for fr in getattr(rt, "ReferencedFrameOfReferenceSequence", []) or []:
        for st in getattr(fr, "RTReferencedStudySequence", []) or []:
            for se in getattr(st, "RTReferencedSeriesSequence", []) or []:
                if "SeriesInstanceUID" in se:
                    series.add(str(se.SeriesInstanceUID))
                for ci in getattr(se, "ContourImageSequence", []) or []:
                    if "ReferencedSOPInstanceUID" in ci:
                        sops.add(str(ci.ReferencedSOPInstanceUID))
    for rc in getattr(rt, "ROIContourSequence", []) or []:
        for c in getattr(rc, "ContourSequence", []) or []:
            for ci in getattr(c, "ContourImageSequence", []) or []:
                if "ReferencedSOPInstanceUID" in ci:
                    sops.add(str(ci.ReferencedSOPInstanceUID))
    return series, sops


def _pick_series(files: PatientFiles, rt: DicomFile, cfg: ExtractConfig, issues: Issues) -> list[DicomFile] | None:
    by_series: dict[str, list[DicomFile]] = defaultdict(list)
    for f in files.files:
        if _is_image(f):
            by_series[str(getattr(f.dataset, "SeriesInstanceUID", ""))].append(f)
    if cfg.series:
        if cfg.series not in by_series:
            raise DicomInputError(
                f"{files.root}: input.series = '{cfg.series}' is not among the image series found: "
                f"{', '.join(sorted(by_series)) or 'none'}"
            )
        return by_series[cfg.series]
    if not by_series:
        return None
    ref_series, ref_sops = _referenced_series(rt.dataset)
    hits = [uid for uid in by_series if uid in ref_series]
    if not hits:
        hits = [
            uid
            for uid, fs in by_series.items()
            if any(str(getattr(f.dataset, "SOPInstanceUID", "")) in ref_sops for f in fs)
        ]
    if len(hits) == 1:
        return by_series[hits[0]]
    if len(by_series) == 1:
        uid = next(iter(by_series))
        if ref_series and uid not in ref_series:
            issues.repairable(
                f"{rt.relpath}: the RTSTRUCT references {len(ref_series)} other image series than the only one "
                f"found ({len(by_series[uid])} files); using it",
                DicomInputError,
            )
        return by_series[uid]
    listing = "; ".join(f"{uid} ({_modality(fs[0].dataset)}, {len(fs)} files)" for uid, fs in sorted(by_series.items()))
    raise DicomInputError(
        f"{files.root}: several image series and the RTSTRUCT references none of them uniquely: {listing}",
        hint='name one in scene.toml: [input] series = "<SeriesInstanceUID>"',
    )


# ----------------------------------------------------------------------------- image geometry


_REEXPORT = "re-export the image series (the header is damaged or wrong)"


def _float_list(value: Any, n: int, what: str, where: str) -> np.ndarray:
    try:
        arr = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise DicomInputError(f"{where}: {what} = {value!r} is not numeric", hint=_REEXPORT) from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise DicomInputError(f"{where}: {what} = {value!r} must hold {n} finite numbers", hint=_REEXPORT)
    return arr


def _check_plausible_image(where: str, rows: int, cols: int, spacing: np.ndarray) -> None:
    """Refuse image geometry no TRUS, CT or MR has, before a stage spends minutes meshing it."""
    if rows < 1 or cols < 1:
        raise DicomInputError(f"{where}: image of {rows} x {cols} pixels", hint="re-export the image series")
    if spacing.min() < tol.min_pixel_spacing or spacing.max() > tol.max_pixel_spacing:
        raise DicomInputError(
            f"{where}: PixelSpacing {spacing.tolist()} mm is outside {tol.min_pixel_spacing:g}-"
            f"{tol.max_pixel_spacing:g} mm (damaged or wrong header)",
            hint="re-export the image series with its true pixel spacing",
        )
    extent = max(rows * spacing[0], cols * spacing[1])
    if extent > tol.max_image_extent:
        raise DicomInputError(
            f"{where}: the image is {extent:.0f} mm across ({rows} x {cols} pixels of {spacing.tolist()} mm); no "
            f"TRUS, CT or MR field of view exceeds {tol.max_image_extent:g} mm",
            hint="re-export the image series with its true pixel spacing",
        )


def _pixels(f: DicomFile) -> np.ndarray:
    """The slice's pixel array; pixel data that does not match its header is damage."""
    try:
        return np.asarray(f.dataset.pixel_array)
    except Exception as exc:  # noqa: BLE001 - pydicom's pixel handlers raise many types on bad data
        raise DicomInputError(
            f"{f.relpath}: the pixel data cannot be read ({type(exc).__name__}: {str(exc)[:160]})",
            hint="re-export the image series (the file is damaged, or its Rows/Columns/Bits header is wrong)",
        ) from None


def _image_geometry(series: list[DicomFile], issues: Issues) -> ReferenceImages:
    first = series[0]
    where0 = first.relpath
    for f in series:
        ds = f.dataset
        if (
            "NumberOfFrames" in ds
            and ds.NumberOfFrames not in (None, "")
            and _int_value(ds, "NumberOfFrames", f.relpath) > 1
        ):
            raise DicomInputError(
                f"{f.relpath}: multi-frame {_modality(ds)} image ({ds.NumberOfFrames} frames) is not supported",
                hint="export the volume study as one single-frame image per slice",
            )
        for tag in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns"):
            if tag not in ds:
                raise DicomInputError(
                    f"{f.relpath}: image has no {tag}; brachyprep needs positioned slices",
                    hint="export the images with patient geometry "
                    "(ImagePositionPatient/ImageOrientationPatient/PixelSpacing)",
                )
    iop = _float_list(first.dataset.ImageOrientationPatient, 6, "ImageOrientationPatient", where0)
    for f in series[1:]:
        other = _float_list(f.dataset.ImageOrientationPatient, 6, "ImageOrientationPatient", f.relpath)
        if np.max(np.abs(other - iop)) > tol.orientation_orthonormal:
            raise DicomInputError(
                f"{f.relpath}: ImageOrientationPatient {other.tolist()} differs from {where0}'s {iop.tolist()}; slices "
                "must be parallel"
            )
    rows, cols = _int_value(first.dataset, "Rows", where0), _int_value(first.dataset, "Columns", where0)
    spacing = _float_list(first.dataset.PixelSpacing, 2, "PixelSpacing", where0)
    _check_plausible_image(where0, rows, cols, spacing)
    for f in series[1:]:
        if (_int_value(f.dataset, "Rows", f.relpath), _int_value(f.dataset, "Columns", f.relpath)) != (rows, cols):
            raise DicomInputError(
                f"{f.relpath}: image size {f.dataset.Rows}x{f.dataset.Columns} differs from {rows}x{cols} in {where0}"
            )
        sp = _float_list(f.dataset.PixelSpacing, 2, "PixelSpacing", f.relpath)
        if np.max(np.abs(sp - spacing)) > tol.pixel_spacing_match:
            raise DicomInputError(
                f"{f.relpath}: PixelSpacing {sp.tolist()} differs from {spacing.tolist()} in {where0}"
            )
    ipp = np.array([_float_list(f.dataset.ImagePositionPatient, 3, "ImagePositionPatient", f.relpath) for f in series])
    far = np.abs(ipp).max(axis=1) > tol.max_patient_coordinate
    if far.any():
        f = series[int(np.argmax(far))]
        raise DicomInputError(
            f"{f.relpath}: ImagePositionPatient {ipp[int(np.argmax(far))].tolist()} lies beyond "
            f"+-{tol.max_patient_coordinate:g} mm of the patient origin (damaged or wrong header)",
            hint="re-export the image series",
        )
    normal = np.cross(iop[:3], iop[3:])
    along = ipp @ normal
    order = np.argsort(along, kind="stable")
    series = [series[i] for i in order]
    ipp, along = ipp[order], along[order]
    dup = np.nonzero(np.diff(along) < tol.plane_merge)[0]
    if len(dup):
        i = int(dup[0])
        raise DicomInputError(
            f"{series[i + 1].relpath}: slice at {along[i + 1]:.3f} mm along the normal duplicates {series[i].relpath}",
            hint="remove the duplicate slice or keep one series per folder",
        )
    if len(along) > 1 and along[-1] - along[0] > tol.max_image_extent:
        raise DicomInputError(
            f"{where0}: the {len(series)} slices span {along[-1] - along[0]:.0f} mm along the slice normal; no "
            f"image series is longer than {tol.max_image_extent:g} mm (a wrong ImagePositionPatient)",
            hint="check the slices' ImagePositionPatient, or keep one series per folder",
        )
    pfs = frames.frame_from_orientation(iop, ipp[0], where=f"{where0}: ")
    local = frames.to_scene(ipp, pfs)
    frames_uid = {str(getattr(f.dataset, "FrameOfReferenceUID", "")) for f in series}
    if len(frames_uid) > 1:
        issues.repairable(f"{first.relpath}: image series has {len(frames_uid)} frames of reference", DicomInputError)
    pixels = np.stack([_pixels(f) for f in series])
    if pixels.ndim == 4:  # colour US: keep luminance
        pixels = pixels[..., :3].mean(axis=-1).astype(np.uint8) if pixels.shape[-1] in (3, 4) else pixels[..., 0]
    slope = float(getattr(first.dataset, "RescaleSlope", 1.0) or 1.0)
    intercept = float(getattr(first.dataset, "RescaleIntercept", 0.0) or 0.0)
    geom = ImageGeometry(
        modality=_modality(first.dataset),
        series_uid=uid_digest(str(getattr(first.dataset, "SeriesInstanceUID", ""))),
        frame_of_reference_uid=uid_digest(str(getattr(first.dataset, "FrameOfReferenceUID", ""))),
        rows=rows,
        columns=cols,
        pixel_spacing=(float(spacing[0]), float(spacing[1])),
        slice_z=local[:, 2].copy(),
        slice_offset=local[:, :2].copy(),
        sop_instance_uids=tuple(uid_digest(str(getattr(f.dataset, "SOPInstanceUID", ""))) for f in series),
        patient_from_scene=pfs,
    )
    return ReferenceImages(geometry=geom, pixels=pixels, rescale=(slope, intercept))


# ----------------------------------------------------------------------------- contours


@dataclass
class _RawContour:
    points: np.ndarray  # (m, 3) patient mm
    kind: str
    origin: str


def _int_value(item: Any, keyword: str, where: str) -> int:
    """An IS/US value as an int; a value that is not an integer is damage (DicomInputError)."""
    value = getattr(item, keyword)
    try:
        number = float(value)
        if not number.is_integer():
            raise ValueError(value)
        return int(number)
    except (TypeError, ValueError, OverflowError):
        raise DicomInputError(
            f"{where}: {keyword} = {str(value)[:40]!r} is not an integer (damaged file)",
            hint="re-export the file from the planning system",
        ) from None


def _contour_values(data: Any, origin: str, issues: Issues) -> np.ndarray | None:
    """ContourData as floats; None (dropped, under ``ignore``) if it is damaged.

    A value pydicom could not read as DS (e.g. an over-long ContourData written as UN) arrives
    as bytes: it is decoded as the backslash-separated decimal strings DS holds."""
    if isinstance(data, bytes):
        data = data.decode("ascii", "replace").strip(" \0").split("\\")
    elif isinstance(data, str):
        data = [data]
    try:
        flat = np.array([float(v) for v in data], dtype=np.float64)
    except (TypeError, ValueError):
        issues.damaged(f"{origin}: ContourData holds values that are not numbers", DicomInputError)
        return None
    return flat


def _roi_tables(
    rt: DicomFile, issues: Issues
) -> tuple[dict[int, tuple[str, str]], dict[int, list[_RawContour]], list[str]]:
    """ROI number -> (name, frame of reference UID), ROI number -> raw contours, problems.

    A structure set without its Type 1 sequences, a ROI contour that names no ROI, or fewer ROI
    contours than ROIs is damage (a file cut short, or written by a broken exporter): an error
    whatever ``input.strictness`` says, since building from it leaves structures out."""
    ds = rt.dataset
    problems: list[str] = []
    hint = "re-export the structure set from the planning system"
    for seq in ("StructureSetROISequence", "ROIContourSequence", "RTROIObservationsSequence"):
        if seq not in ds:
            raise DicomInputError(f"{rt.relpath}: RTSTRUCT has no {seq}, a Type 1 sequence (damaged file)", hint=hint)
    rois: dict[int, tuple[str, str]] = {}
    for k, item in enumerate(ds.StructureSetROISequence):
        where = f"{rt.relpath}: StructureSetROISequence item {k + 1}"
        if "ROINumber" not in item:
            raise DicomInputError(f"{where} has no ROINumber, a Type 1 attribute (damaged file)", hint=hint)
        num = _int_value(item, "ROINumber", where)
        rois[num] = (
            str(getattr(item, "ROIName", f"ROI {num}")),
            str(getattr(item, "ReferencedFrameOfReferenceUID", "")),
        )
    if len(ds.ROIContourSequence) < len(rois):
        raise DicomInputError(
            f"{rt.relpath}: {len(rois)} ROIs but {len(ds.ROIContourSequence)} ROIContourSequence items "
            "(damaged file: cut short, or contours lost)",
            hint=hint,
        )
    contours: dict[int, list[_RawContour]] = defaultdict(list)
    for r, rc in enumerate(ds.ROIContourSequence):
        where = f"{rt.relpath}: ROIContourSequence item {r + 1}"
        if "ReferencedROINumber" not in rc:
            raise DicomInputError(f"{where} has no ReferencedROINumber, a Type 1 attribute (damaged file)", hint=hint)
        num = _int_value(rc, "ReferencedROINumber", where)
        if num not in rois:
            problems.append(
                f"{rt.relpath}: ROIContourSequence references ROI number {num}, which StructureSetROISequence does not "
                "define; ignored"
            )
            continue
        name = rois[num][0]
        for k, c in enumerate(getattr(rc, "ContourSequence", []) or []):
            origin = f"{rt.relpath}: ROI {num} '{name}' contour {k + 1}"
            data = getattr(c, "ContourData", None)
            if data is None:
                problems.append(f"{origin}: no ContourData; dropped")
                continue
            flat = _contour_values(data, origin, issues)
            if flat is None:
                continue
            if len(flat) % 3:
                problems.append(f"{origin}: ContourData holds {len(flat)} values, not a multiple of 3; dropped")
                continue
            declared = getattr(c, "NumberOfContourPoints", None)
            if declared is not None and _int_value(c, "NumberOfContourPoints", origin) != len(flat) // 3:
                problems.append(
                    f"{origin}: NumberOfContourPoints = {int(declared)} but ContourData holds {len(flat) // 3} points; "
                    "using ContourData"
                )
            kind = str(getattr(c, "ContourGeometricType", "CLOSED_PLANAR") or "CLOSED_PLANAR").upper()
            contours[num].append(_RawContour(points=flat.reshape(-1, 3), kind=kind, origin=origin))
    return rois, contours, problems


def _clean_loop(xy: np.ndarray, origin: str, issues: Issues) -> np.ndarray | None:
    """Drop exact duplicate and closing points; repair self-intersections; None if unusable."""
    keep = np.ones(len(xy), dtype=bool)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep[1:] = step > tol.duplicate_point
    xy = xy[keep]
    ndup = int((~keep).sum())
    if len(xy) > 1 and np.linalg.norm(xy[-1] - xy[0]) <= tol.duplicate_point:
        xy = xy[:-1]  # a repeated closing point
        ndup += 1
    if ndup:
        issues.notice(f"{origin}: {ndup} exact duplicate point(s) removed")
    if len(xy) < 3:
        issues.repairable(f"{origin}: {len(xy)} distinct point(s), a closed contour needs 3; dropped")
        return None
    if abs(signed_area(xy)) < tol.degenerate_area:
        issues.repairable(f"{origin}: zero-area contour; dropped")
        return None
    from shapely.geometry import Polygon
    from shapely.validation import explain_validity

    poly = Polygon(xy)
    if poly.is_valid:
        return xy
    why = explain_validity(poly)
    fixed = poly.buffer(0)
    parts = list(getattr(fixed, "geoms", [fixed]))
    parts = [p for p in parts if p.area > tol.degenerate_area]
    if not parts:
        issues.repairable(f"{origin}: self-intersecting contour ({why}) cannot be repaired; dropped")
        return None
    best = max(parts, key=lambda p: p.area)
    lost = sum(p.area for p in parts) - best.area
    issues.repairable(
        f"{origin}: self-intersecting contour ({why}) repaired"
        + (f"; {len(parts) - 1} lobe(s) of {lost:.1f} mm^2 dropped" if len(parts) > 1 else "")
    )
    out = np.asarray(best.exterior.coords)[:-1]
    return out


def _group_planes(loops: list[tuple[float, np.ndarray, str]]) -> list[list[tuple[float, np.ndarray, str]]]:
    """Cluster loops (z, xy, origin) by z: a gap > tol.plane_merge starts a new plane."""
    loops = sorted(loops, key=lambda t: t[0])
    planes: list[list[tuple[float, np.ndarray, str]]] = []
    for item in loops:
        if planes and item[0] - planes[-1][-1][0] <= tol.plane_merge:
            planes[-1].append(item)
        else:
            planes.append([item])
    return planes


def _sources(group: list[tuple[float, np.ndarray, str]]) -> list[tuple[float, list[tuple[np.ndarray, str]]]]:
    """The group's loops split by source plane (z within tol.duplicate_point): (z, loops) per slice."""
    out: list[tuple[float, list[tuple[np.ndarray, str]]]] = []
    last = None
    for z, xy, o in group:  # sorted by z
        if last is None or z - last > tol.duplicate_point:
            out.append((z, []))
        out[-1][1].append((xy, o))
        last = z
    return out


def _plane(spec: StructureSpec, roi_name: str, group: list[tuple[float, np.ndarray, str]], issues: Issues) -> Plane:
    """One contour plane from a z cluster.  Loops of one source plane nest by depth parity (holes).
    Loops of source planes closer than tol.plane_merge are one slice contoured twice (or rounding):
    they are united, not nested, so that a second drawing inside the first never becomes a hole."""
    z = float(np.mean([g[0] for g in group]))
    sources = _sources(group)
    crossing = len(sources) == 1 and _loops_cross(sources[0][1])
    if len(sources) == 1 and not crossing:
        return Plane(z=z, loops=_nest(sources[0][1]))
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    if crossing:  # loops of one slice that cross each other nest into nothing: each is a drawing
        sources = [(z, [loop]) for loop in sources[0][1]]

    shapes = []
    for _, src in sources:
        nested = _nest(src)
        outers = [Polygon(l.points) for l in nested if not l.hole]
        holes = [Polygon(l.points) for l in nested if l.hole]
        shapes.append(unary_union(outers).difference(unary_union(holes)) if holes else unary_union(outers))
    union = unary_union(shapes)
    polys = list(getattr(union, "geoms", [union]))
    loops = []
    origin = "; ".join(o for _, src in sources for _, o in src)
    for poly in polys:
        if poly.is_empty:
            continue
        loops.append((np.asarray(poly.exterior.coords)[:-1], origin))
        loops += [(np.asarray(r.coords)[:-1], origin) for r in poly.interiors]
    if crossing:
        issues.repairable(
            f"ROI '{roi_name}': {len(sources)} contours on the plane z = {z:.3f} mm cross each other (neither "
            f"disjoint nor nested): united into {len(polys)} region(s)",
            hint="delete the overlapping contours in the planning system",
        )
    else:
        issues.repairable(
            f"ROI '{roi_name}': contour planes at z = {', '.join(f'{v:.3f}' for v, _ in sources)} mm are closer "
            f"than {tol.plane_merge} mm: one slice contoured {len(sources)} times; merged into one plane at "
            f"z = {z:.3f} mm, the drawings united ({len(polys)} region(s))",
            hint="delete the duplicate contours in the planning system",
        )
    return Plane(z=z, loops=_nest(loops))


def _loops_cross(loops: list[tuple[np.ndarray, str]]) -> bool:
    """Do two loops of one slice cross (overlap without one holding the other)?  An STRtree gives
    the pairs whose boxes meet, so a plane of many loops costs O(n log n), not O(n^2)."""
    if len(loops) < 2:
        return False
    from shapely import STRtree
    from shapely.geometry import Polygon

    polys = np.array([Polygon(xy) for xy, _ in loops], dtype=object)
    left, right = STRtree(polys).query(polys, predicate="intersects")
    for i, j in zip(left.tolist(), right.tolist(), strict=True):
        if i < j and not (polys[i].contains(polys[j]) or polys[j].contains(polys[i])):
            return True
    return False


def _nest(loops: list[tuple[np.ndarray, str]]) -> tuple[Loop, ...]:
    """Outer loops counter-clockwise, holes clockwise, by nesting depth parity."""
    from shapely.geometry import Point, Polygon

    polys = [Polygon(xy) for xy, _ in loops]
    out = []
    for i, (xy, origin) in enumerate(loops):
        probe = Point(xy[0])
        depth = sum(1 for j, p in enumerate(polys) if j != i and p.area > polys[i].area and p.covers(probe))
        hole = depth % 2 == 1
        ccw = signed_area(xy) > 0
        if ccw == hole:
            xy = xy[::-1].copy()
        out.append(Loop(points=np.ascontiguousarray(xy), hole=hole, origin=origin))
    return tuple(out)


def _structure(
    spec: StructureSpec,
    rois: dict[int, tuple[str, str]],
    raw: dict[int, list[_RawContour]],
    pfs: np.ndarray,
    images: ReferenceImages | None,
    rt: DicomFile,
    issues: Issues,
) -> Structure | None:
    matches = [n for n, (name, _) in sorted(rois.items()) if normalise_name(name) in spec.aliases]
    available = ", ".join(f"'{name}'" + ("" if raw.get(n) else " (empty)") for n, (name, _) in sorted(rois.items()))
    nonempty = [n for n in matches if raw.get(n)]
    if not nonempty:
        what = "is empty" if matches else "is not in the structure set"
        msg = f"{rt.relpath}: structure '{spec.name}' {what} (aliases {list(spec.aliases)}); ROIs: {available}"
        if spec.required:
            raise ContourError(msg, hint=f"add the ROI name to structures.{spec.name}.aliases in scene.toml")
        issues.repairable(msg + "; left out of the scene")
        return None
    num = nonempty[0]
    if len(nonempty) > 1:
        issues.repairable(
            f"{rt.relpath}: structure '{spec.name}' matches ROIs {[rois[n][0] for n in nonempty]}; using "
            f"'{rois[num][0]}'"
        )
    roi_name, roi_for = rois[num]
    if (
        images is not None
        and roi_for
        and images.geometry.frame_of_reference_uid
        and uid_digest(roi_for) != images.geometry.frame_of_reference_uid
    ):
        issues.repairable(
            f"{rt.relpath}: ROI '{roi_name}' has another frame of reference (FrameOfReferenceUID) than the image "
            "series",
            DicomInputError,
            hint="export the structure set together with its images",
        )
    loops: list[tuple[float, np.ndarray, str]] = []
    markers: list[np.ndarray] = []
    n_near = 0
    for c in raw[num]:
        finite = np.isfinite(c.points).all(axis=1)
        plausible = finite & (np.abs(c.points) <= tol.max_patient_coordinate).all(axis=1)
        if not plausible.all():
            bad = int(np.argmax(~plausible))
            z = float(np.mean(frames.to_scene(c.points[plausible], pfs)[:, 2])) if plausible.any() else float("nan")
            what = (
                "NaN or infinite coordinates"
                if not finite.all()
                else f"coordinates beyond +-{tol.max_patient_coordinate:g} mm of the patient origin"
            )
            issues.damaged(
                f"{c.origin} (plane z = {z:.2f} mm): {what} (point {bad + 1} of {len(c.points)}: "
                f"{np.array2string(c.points[bad], precision=3)})",
                hint="correct or delete this contour in the planning system and re-export, or set "
                'input.strictness = "ignore" to build without it',
            )
            continue
        local = frames.to_scene(c.points, pfs)
        c = _RawContour(points=c.points, kind=c.kind, origin=f"{c.origin} (z = {float(np.mean(local[:, 2])):.2f} mm)")
        if c.kind not in _SURFACE_TYPES:
            if c.kind in _MARKER_TYPES:
                issues.notice(f"{c.origin}: {c.kind} contour kept as {len(local)} marker point(s), not a surface")
            else:
                issues.repairable(f"{c.origin}: unknown ContourGeometricType '{c.kind}'; kept as markers")
            markers.append(local)
            continue
        zspread = float(np.ptp(local[:, 2]))
        if zspread > tol.max_structure_extent:  # not an oblique contour: a wrong coordinate
            issues.damaged(
                f"{c.origin}: spans {zspread:.0f} mm along the slice normal; no contour is longer than "
                f"{tol.max_structure_extent:g} mm, so a coordinate is wrong",
                hint="correct or delete this contour in the planning system and re-export, or set "
                'input.strictness = "ignore" to build without it',
            )
            continue
        if zspread > tol.plane_merge:
            issues.repairable(
                f"{c.origin}: contour is not parallel to the image slices (spans {zspread:.2f} mm along the slice "
                "normal); dropped",
                hint="oblique contours need an image series of the same orientation",
            )
            continue
        xy = _clean_loop(local[:, :2], c.origin, issues)
        if xy is None:
            continue
        steps = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
        n_near += int(np.sum(steps < tol.near_duplicate_point))
        loops.append((float(np.mean(local[:, 2])), xy, c.origin))
    if n_near:
        issues.notice(
            f"ROI '{roi_name}': {n_near} near-duplicate point pair(s) closer than {tol.near_duplicate_point} mm "
            "(double clicks); culling removes them"
        )
    marker_pts = np.concatenate(markers) if markers else np.zeros((0, 3))
    if not loops:
        msg = f"{rt.relpath}: structure '{spec.name}' (ROI '{roi_name}') has no usable closed contour"
        if spec.required:
            raise ContourError(
                msg + (f" (only {len(marker_pts)} marker points)" if len(marker_pts) else ""),
                hint="check the ROI's ContourGeometricType and points",
            )
        if len(marker_pts):
            issues.notice(msg + f"; kept as {len(marker_pts)} marker point(s) only")
            return Structure(name=spec.name, roi_name=roi_name, roi_number=num, planes=(), markers=marker_pts)
        issues.repairable(msg + "; left out of the scene")
        return None
    _check_extent(spec, roi_name, loops, rt)
    groups = _group_planes(loops)
    if len(groups) == 1 and _loops_cross([(xy, o) for _, xy, o in loops]):
        raise ContourError(
            f"{rt.relpath}: structure '{spec.name}' (ROI '{roi_name}'): all {len(loops)} of its contours lie on "
            f"one plane, z = {groups[0][0][0]:.2f} mm, and overlap: a stack of slices with a wrong z coordinate",
            hint="check the contours' z coordinates in the planning system and re-export",
        )
    planes = [_plane(spec, roi_name, grp, issues) for grp in groups]
    _check_against_images(spec, roi_name, planes, images, rt, issues)
    _check_gaps(spec, roi_name, planes, images, rt, issues)
    return Structure(
        name=spec.name,
        roi_name=roi_name,
        roi_number=num,
        planes=tuple(planes),
        markers=marker_pts,
    )


def _check_extent(
    spec: StructureSpec, roi_name: str, loops: list[tuple[float, np.ndarray, str]], rt: DicomFile
) -> None:
    """A structure larger than any organ has a wrong coordinate: refused before tiling meshes it."""
    xy = np.concatenate([l[1] for l in loops])
    z = np.array([l[0] for l in loops])
    spans = (float(np.ptp(xy[:, 0])), float(np.ptp(xy[:, 1])), float(np.ptp(z)))
    worst = int(np.argmax(spans))
    if spans[worst] > tol.max_structure_extent:
        raise ContourError(
            f"{rt.relpath}: structure '{spec.name}' (ROI '{roi_name}') spans {spans[worst]:.0f} mm along "
            f"{'xyz'[worst]} (scene frame); no organ is larger than {tol.max_structure_extent:g} mm, so a "
            "contour coordinate is wrong",
            hint="find the stray contour point in the planning system and re-export",
        )


def _check_against_images(spec, roi_name, planes, images, rt, issues) -> None:
    """One message per ROI for planes off the image slices and for points outside the image."""
    if images is None:
        return
    g = images.geometry
    lo, hi = g.bounds()
    off, outside = [], []
    for p in planes:
        dz = float(np.min(np.abs(g.slice_z - p.z)))
        if dz > tol.slice_match:
            off.append((p.z, dz))
        pts = np.concatenate([l.points for l in p.loops])
        worst = max(float(np.maximum(lo[:2] - pts, pts - hi[:2]).max()), lo[2] - p.z, p.z - hi[2])
        if worst > tol.outside_image_margin:
            outside.append((p.z, worst))
    if off:
        z0, d0 = max(off, key=lambda t: t[1])
        issues.repairable(
            f"{rt.relpath}: ROI '{roi_name}': {len(off)} of {len(planes)} contour planes are not on an image slice "
            f"(worst z = {z0:.2f} mm, {d0:.2f} mm from the nearest of {len(g.slice_z)} slices)",
            hint="the contours were drawn on images that are not all in the patient dir",
        )
    if outside:
        z0, d0 = max(outside, key=lambda t: t[1])
        issues.repairable(
            f"{rt.relpath}: ROI '{roi_name}': {len(outside)} of {len(planes)} contour planes lie outside the "
            f"reference image (worst z = {z0:.2f} mm, {d0:.1f} mm beyond it)",
            hint="check that the RTSTRUCT belongs to this image series",
        )


def _check_gaps(spec, roi_name, planes, images, rt, issues) -> None:
    if len(planes) < 2:
        return
    z = np.array([p.z for p in planes])
    dz = np.diff(z)
    if images is not None and len(images.geometry.slice_z) > 1:
        ref = float(np.median(np.diff(images.geometry.slice_z)))
    else:
        ref = float(np.median(dz))
    for i in np.nonzero(dz > tol.gap_factor * ref)[0]:
        issues.repairable(
            f"{rt.relpath}: ROI '{roi_name}' has a gap between z = {z[i]:.2f} and {z[i + 1]:.2f} mm "
            f"({dz[i]:.2f} mm, {dz[i] / ref:.1f}x the {ref:.2f} mm spacing): missing slices",
            hint="contour the missing slices, or accept capped pieces (tile stage)",
        )


def _frame_without_images(raw: dict[int, list[_RawContour]]) -> np.ndarray:
    total = np.zeros(3)
    for cs in raw.values():
        for c in cs:
            if c.kind in _SURFACE_TYPES and len(c.points) >= 3 and np.all(np.isfinite(c.points)):
                n = frames.newell_normal(c.points)
                if total @ n < 0:
                    n = -n
                total += n
    if not np.any(total):
        total = np.array([0.0, 0.0, 1.0])
    return frames.frame_from_normal(total)


@register_stage("extract", inputs=(SOURCE,), configure=configure, version="1")
def extract(files: PatientFiles, cfg: ExtractConfig) -> ContourSet:
    """DICOM-RT contours + reference image geometry, in the scene frame."""
    issues = Issues(cfg.strictness)
    for rel, why in files.skipped:
        issues.notice(f"skipped {rel}: {why}")
    for note in files.notes:
        issues.notice(note)
    rt = _pick_rtstruct(files, cfg)
    series = _pick_series(files, rt, cfg, issues)
    rois, raw, problems = _roi_tables(rt, issues)
    for p in problems:
        issues.repairable(p, DicomInputError)
    if series is None:
        images = None
        pfs = _frame_without_images(raw)
        issues.repairable(
            f"{files.root}: no image series (US/CT/MR) found; scene frame from the contour planes, and tagging will "
            "have no voxels",
            DicomInputError,
            hint="add the TRUS/CT series the contours were drawn on",
        )
    else:
        images = _image_geometry(series, issues)
        pfs = images.geometry.patient_from_scene
    structures = []
    for spec in cfg.structures:
        s = _structure(spec, rois, raw, pfs, images, rt, issues)
        if s is not None:
            structures.append(s)
    study = sorted(
        {
            uid_digest(str(getattr(f.dataset, "StudyInstanceUID", "")))
            for f in ([rt] + (series or []))
            if "StudyInstanceUID" in f.dataset
        }
    )
    return ContourSet(
        structures=tuple(structures),
        patient_from_scene=pfs,
        images=images,
        rtstruct=rt.relpath,
        roi_names=tuple(name for _, (name, _) in sorted(rois.items())),
        study_uids=tuple(study),
        warnings=tuple(issues.warnings),
        notices=tuple(issues.notices),
    )
