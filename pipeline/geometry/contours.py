"""Data types shared by the contour stages (extract, cull, tile): frozen dataclasses.

All coordinates are in the scene frame (see :mod:`brachyprep.pipeline.geometry.frames`), mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "uid_digest",
    "by_name",
    "Loop",
    "Plane",
    "Structure",
    "ImageGeometry",
    "ImageWindow",
    "ReferenceImages",
    "ContourSet",
    "signed_area",
    "perimeter",
    "distance_to_lines",
]

#: Lines of more segments than this are searched through an R-tree of their segments.
_TREE_FROM = 2000


def uid_digest(uid: str) -> str:
    """A DICOM UID as stored in artifacts: the first 32 hex digits of SHA-256("brachyprep-uid" NUL uid), or ""
    for none.  Equal UIDs keep equal digests (series, frame of reference and study comparisons still work),
    and nothing written (cache entries, bundle, build.json) holds the UID itself."""
    import hashlib

    return hashlib.sha256(b"brachyprep-uid\0" + uid.encode()).hexdigest()[:32] if uid else ""


def by_name(items, name: str):
    """The item of ``items`` whose ``.name`` is ``name`` (KeyError if none)."""
    for item in items:
        if item.name == name:
            return item
    raise KeyError(name)


def signed_area(xy: np.ndarray) -> float:
    """Shoelace area of a closed polygon (m, 2), mm^2; > 0 for counter-clockwise in scene x-y."""
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def perimeter(xy: np.ndarray) -> float:
    """Length of the closed polygon (m, 2), mm."""
    return float(np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1).sum())


def distance_to_lines(pts: np.ndarray, lines) -> np.ndarray:
    """Distance (mm) from each point (n, 2) to a shapely (Multi)LineString or LinearRing.

    shapely's ``distance`` walks every segment for every point: O(n m), minutes for a
    200,000-point contour.  Past ``_TREE_FROM`` segments the nearest segment comes from an
    STRtree over them (O(n log m)); the distance is the same exact point-segment distance."""
    import shapely

    parts = list(getattr(lines, "geoms", [lines]))
    n_segments = sum(len(g.coords) - 1 for g in parts)
    if n_segments <= _TREE_FROM:
        return shapely.distance(shapely.points(pts), lines)
    segments = np.concatenate(
        [np.stack([c[:-1], c[1:]], axis=1) for c in (np.asarray(g.coords)[:, :2] for g in parts) if len(c) > 1]
    )
    tree = shapely.STRtree(shapely.linestrings(segments))
    (which, _), dist = tree.query_nearest(shapely.points(pts), return_distance=True, all_matches=False)
    out = np.empty(len(pts))
    out[which] = dist
    return out


@dataclass(frozen=True)
class Loop:
    """One closed contour polygon on a plane.

    points : (m, 2) float64, mm, scene x-y; not closed (last != first).
        Outer loops are counter-clockwise (positive area), holes clockwise.
    hole : True for an inner boundary.
    origin : where it came from, e.g. ``"ROI 3 'Prostate' contour 7"``.
    """

    points: np.ndarray
    hole: bool = False
    origin: str = ""

    @property
    def area(self) -> float:
        """Unsigned area, mm^2."""
        return abs(signed_area(self.points))


@dataclass(frozen=True)
class Plane:
    """The loops of one structure on one contour plane z = const (mm, scene)."""

    z: float
    loops: tuple[Loop, ...]

    @property
    def n_points(self) -> int:
        return int(sum(len(l.points) for l in self.loops))

    @property
    def area(self) -> float:
        """Net area (outer minus holes), mm^2."""
        return float(sum(-l.area if l.hole else l.area for l in self.loops))


@dataclass(frozen=True)
class Structure:
    """A scene structure's contours, planes sorted by z.

    A structure with no planes carries markers only (an ROI of POINT / OPEN
    contours); the surface stages skip it.

    markers : (p, 3) float64, mm, scene frame: POINT / OPEN_* contour points kept as markers.
    """

    name: str
    roi_name: str
    roi_number: int
    planes: tuple[Plane, ...]
    markers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def n_points(self) -> int:
        return int(sum(p.n_points for p in self.planes))

    @property
    def z(self) -> np.ndarray:
        return np.array([p.z for p in self.planes])

    def stats(self) -> dict:
        """Counts, z range and spacing (what ``brachyprep inspect`` prints)."""
        z = self.z
        dz = np.diff(z)
        return {
            "roi": self.roi_name,
            "roi_number": self.roi_number,
            "planes": len(self.planes),
            "loops": int(sum(len(p.loops) for p in self.planes)),
            "holes": int(sum(l.hole for p in self.planes for l in p.loops)),
            "max_outer_loops_per_plane": int(max((sum(not l.hole for l in p.loops) for p in self.planes), default=0)),
            "points": self.n_points,
            "markers": int(len(self.markers)),
            "z_min": float(z.min()) if len(z) else None,
            "z_max": float(z.max()) if len(z) else None,
            "spacing_min": float(dz.min()) if len(dz) else None,
            "spacing_max": float(dz.max()) if len(dz) else None,
            "volume_stacked": float(stacked_volume(self)),
        }


def stacked_volume(structure: Structure) -> float:
    """Contour-stacked volume, mm^3: sum of net plane area x local spacing, half slabs at the ends.

    Each plane represents the slab between the mid-points to its neighbours; the
    first and last planes extend half their one-sided spacing beyond themselves.
    A single plane has no thickness and gives 0.
    """
    z = structure.z
    if len(z) < 2:
        return 0.0
    areas = np.array([p.area for p in structure.planes])
    dz = np.diff(z)
    thick = np.empty_like(z)
    thick[1:-1] = 0.5 * (dz[:-1] + dz[1:])
    thick[0], thick[-1] = dz[0], dz[-1]
    return float(np.dot(areas, thick))


@dataclass(frozen=True)
class ImageGeometry:
    """Geometry of the reference image series in the scene frame.

    rows, columns : image size in pixels.
    pixel_spacing : (row spacing, column spacing), mm (DICOM PixelSpacing order:
        distance between rows, then between columns).
    slice_z : (k,) float64, mm, ascending scene z of each slice.
    slice_offset : (k, 2) float64, mm, scene x-y of each slice's first pixel.
    patient_from_scene : (4, 4) float64 affine, scene mm -> DICOM patient mm.
    """

    modality: str
    series_uid: str
    frame_of_reference_uid: str
    rows: int
    columns: int
    pixel_spacing: tuple[float, float]
    slice_z: np.ndarray
    slice_offset: np.ndarray
    sop_instance_uids: tuple[str, ...]
    patient_from_scene: np.ndarray

    @property
    def extent_xy(self) -> tuple[float, float]:
        """In-plane field of view (x width, y height), mm, pixel centre to pixel centre."""
        return ((self.columns - 1) * self.pixel_spacing[1], (self.rows - 1) * self.pixel_spacing[0])

    def bounds(self) -> np.ndarray:
        """(2, 3) scene-frame min/max corner of the imaged volume, mm."""
        w, h = self.extent_xy
        lo = np.array([self.slice_offset[:, 0].min(), self.slice_offset[:, 1].min(), self.slice_z.min()])
        hi = np.array([self.slice_offset[:, 0].max() + w, self.slice_offset[:, 1].max() + h, self.slice_z.max()])
        return np.stack([lo, hi])


@dataclass(frozen=True)
class ImageWindow:
    """The part of an image series a model needs, as half-open index ranges of the series: slices
    ``slices[0] .. slices[1] - 1``, rows and columns likewise; ``source_shape`` is the series' (k, rows, columns)."""

    slices: tuple[int, int]
    rows: tuple[int, int]
    columns: tuple[int, int]
    source_shape: tuple[int, int, int]

    @property
    def whole(self) -> bool:
        return (
            self.slices[1] - self.slices[0],
            self.rows[1] - self.rows[0],
            self.columns[1] - self.columns[0],
        ) == tuple(self.source_shape)

    @property
    def start(self) -> tuple[int, int, int]:
        return (self.slices[0], self.rows[0], self.columns[0])


@dataclass(frozen=True)
class ReferenceImages:
    """The reference image slices: pixels (k, rows, columns), in ``geometry.slice_z`` order."""

    geometry: ImageGeometry
    pixels: np.ndarray
    rescale: tuple[float, float] = (1.0, 0.0)  # (slope, intercept) to modality units

    def cropped(self, w: ImageWindow) -> ReferenceImages:
        """The images of window ``w`` only: pixel (i, j) of the crop is the series' (rows[0] + i,
        columns[0] + j), and each slice's offset moves to the crop's first pixel (mm, scene frame)."""
        if w.whole:
            return self
        g = self.geometry
        s = slice(*w.slices)
        offset = np.asarray(g.slice_offset[s], float) + [
            w.columns[0] * g.pixel_spacing[1],
            w.rows[0] * g.pixel_spacing[0],
        ]
        geom = ImageGeometry(
            modality=g.modality,
            series_uid=g.series_uid,
            frame_of_reference_uid=g.frame_of_reference_uid,
            rows=w.rows[1] - w.rows[0],
            columns=w.columns[1] - w.columns[0],
            pixel_spacing=g.pixel_spacing,
            slice_z=np.asarray(g.slice_z[s], float),
            slice_offset=offset,
            sop_instance_uids=tuple(g.sop_instance_uids[s]),
            patient_from_scene=g.patient_from_scene,
        )
        return ReferenceImages(
            geom, np.ascontiguousarray(self.pixels[s, slice(*w.rows), slice(*w.columns)]), self.rescale
        )


@dataclass(frozen=True)
class ContourSet:
    """The output of ``extract`` (and, with fewer points, of ``cull``).

    patient_from_scene : (4, 4) float64 affine, scene mm -> DICOM patient mm.
    images : the reference images, or None when the patient dir has only an RTSTRUCT.
    """

    structures: tuple[Structure, ...]
    patient_from_scene: np.ndarray
    images: ReferenceImages | None
    rtstruct: str  # relative path of the RTSTRUCT used
    roi_names: tuple[str, ...]  # every ROI name in the RTSTRUCT
    study_uids: tuple[str, ...] = ()  # uid_digest of the StudyInstanceUID(s), for the salted study_hash
    warnings: tuple[str, ...] = ()
    notices: tuple[str, ...] = ()

    def structure(self, name: str) -> Structure:
        return by_name(self.structures, name)

    def summary(self) -> dict:
        return {
            "rtstruct": self.rtstruct,
            "image_series": None
            if self.images is None
            else {
                "modality": self.images.geometry.modality,
                "slices": int(len(self.images.geometry.slice_z)),
                "rows": self.images.geometry.rows,
                "columns": self.images.geometry.columns,
                "pixel_spacing": list(self.images.geometry.pixel_spacing),
            },
            "structures": {s.name: s.stats() for s in self.structures},
        }
