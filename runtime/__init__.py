"""brachyprep.runtime: the embedded runtime (bundle loader, simulator, TRUS synthesis).

Depends only on numpy, scipy and h5py, so a simulator can embed it without the
build stack (gmsh, pydicom, pyvista, VTK, trimesh).  It also holds the pieces
every part of brachyprep shares: the error hierarchy and the named tolerances.
"""

from brachyprep.runtime.errors import (
    BrachyprepError,
    BundleFormatError,
    CacheError,
    ConfigError,
    ContourError,
    DicomInputError,
    FemError,
    InternalError,
    MeshingError,
    SurfaceError,
)
from brachyprep.runtime.tolerances import tol
from brachyprep.runtime.version import __version__

__all__ = [
    "BrachyprepError",
    "BundleFormatError",
    "CacheError",
    "ConfigError",
    "ContourError",
    "DicomInputError",
    "FemError",
    "InternalError",
    "MeshingError",
    "SurfaceError",
    "tol",
    "__version__",
]
