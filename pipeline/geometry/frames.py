"""The scene frame and its relation to DICOM patient coordinates (LPS).

Scene frame (right-handed, mm), fixed once at extraction:

* With a reference image series: ``e_x`` = the image row direction (first
  ImageOrientationPatient triplet: pixel column index increases), ``e_y`` = the
  image column direction (second triplet: row index increases, i.e. down the
  image), ``e_z = e_x x e_y`` = the slice normal.  Contour planes are z = const
  and z runs along the probe (and needle) axis; for a transverse TRUS or an axial
  CT with the usual orientation that is patient Left, Posterior, Superior, so z
  goes from apex to base.  The origin is the ImagePositionPatient (centre of the
  first transmitted pixel) of the slice with the smallest z.  Pixel (row i,
  column j) of a slice lies at ``(j * dc, i * dr, z_k)`` plus that slice's
  in-plane offset (zero for a stack acquired with a stepper).
* Without an image series (RTSTRUCT only): ``e_z`` = the mean contour-plane
  normal, turned to point patient-superior; ``e_x`` = patient x made
  perpendicular to it; ``e_y = e_z x e_x``; origin = the patient origin.

``patient_from_scene`` is the 4x4 affine ``[R | o; 0 0 0 1]`` with the axes as
columns of R: ``p_patient = R @ p_scene + o``.
"""

from __future__ import annotations

import numpy as np

from brachyprep.runtime.errors import DicomInputError
from brachyprep.runtime.tolerances import tol

__all__ = ["frame_from_orientation", "frame_from_normal", "to_scene", "to_patient", "newell_normal"]


def frame_from_orientation(iop: np.ndarray, origin: np.ndarray, where: str = "") -> np.ndarray:
    """``patient_from_scene`` (4, 4) from ImageOrientationPatient (6,) and an origin (3,), patient mm."""
    iop = np.asarray(iop, dtype=np.float64).reshape(6)
    ex, ey = iop[:3], iop[3:]
    nx, ny = np.linalg.norm(ex), np.linalg.norm(ey)
    if abs(nx - 1) > tol.orientation_orthonormal or abs(ny - 1) > tol.orientation_orthonormal:
        raise DicomInputError(f"{where}ImageOrientationPatient {iop.tolist()} is not made of unit vectors")
    ex, ey = ex / nx, ey / ny
    if abs(float(ex @ ey)) > tol.orientation_orthonormal:
        raise DicomInputError(
            f"{where}ImageOrientationPatient {iop.tolist()}: row and column directions are not orthogonal"
        )
    ey = ey - (ex @ ey) * ex
    ey /= np.linalg.norm(ey)
    ez = np.cross(ex, ey)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = ex, ey, ez, np.asarray(origin, dtype=np.float64)
    return m


def frame_from_normal(normal: np.ndarray) -> np.ndarray:
    """``patient_from_scene`` for contours without an image series (see module doc)."""
    ez = np.asarray(normal, dtype=np.float64)
    ez = ez / np.linalg.norm(ez)
    if ez[2] < 0:
        ez = -ez
    ref = np.array([1.0, 0.0, 0.0])
    if abs(ref @ ez) > 0.9:
        ref = np.array([0.0, 1.0, 0.0])
    ex = ref - (ref @ ez) * ez
    ex /= np.linalg.norm(ex)
    ey = np.cross(ez, ex)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = ex, ey, ez
    return m


def to_scene(points: np.ndarray, patient_from_scene: np.ndarray) -> np.ndarray:
    """(n, 3) patient mm -> (n, 3) scene mm."""
    r, o = patient_from_scene[:3, :3], patient_from_scene[:3, 3]
    return (np.asarray(points, dtype=np.float64) - o) @ r


def to_patient(points: np.ndarray, patient_from_scene: np.ndarray) -> np.ndarray:
    """(n, 3) scene mm -> (n, 3) patient mm."""
    r, o = patient_from_scene[:3, :3], patient_from_scene[:3, 3]
    return np.asarray(points, dtype=np.float64) @ r.T + o


def newell_normal(points: np.ndarray) -> np.ndarray:
    """Unnormalised Newell normal of a closed polygon (n, 3); its length is twice the area."""
    p = np.asarray(points, dtype=np.float64)
    q = np.roll(p, -1, axis=0)
    return np.array(
        [
            np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
            np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
            np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1])),
        ]
    )
