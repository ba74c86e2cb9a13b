"""The one error hierarchy of brachyprep.

Every error raised for bad input, bad configuration or a bad bundle derives from
:class:`BrachyprepError`.  Messages say *what* is wrong, *where* (file, ROI,
plane, key path) and *how to fix it*; the CLI prints ``str(error)`` as one line
and exits with :attr:`BrachyprepError.exit_code`.

This module lives in ``brachyprep.runtime`` because the runtime is the
dependency-light base of the package (numpy, scipy, h5py only): the pipeline
imports it, never the reverse.
"""

from __future__ import annotations

__all__ = [
    "BrachyprepError",
    "ConfigError",
    "DicomInputError",
    "ContourError",
    "SurfaceError",
    "MeshingError",
    "FemError",
    "BundleFormatError",
    "CacheError",
    "OutputError",
    "InternalError",
    "Interrupted",
]


class BrachyprepError(Exception):
    """Base class; ``exit_code`` 2 means bad input or configuration."""

    exit_code = 2

    def __init__(self, message: str, *, hint: str | None = None):
        self.message = message
        self.hint = hint
        super().__init__(message if hint is None else f"{message} (fix: {hint})")


class ConfigError(BrachyprepError):
    """The scene configuration is invalid (names the key path and allowed values)."""


class DicomInputError(BrachyprepError):
    """The patient directory or a DICOM file in it cannot be used."""


class ContourError(BrachyprepError):
    """A contour (ROI, plane, loop) is unusable under the chosen strictness."""


class SurfaceError(BrachyprepError):
    """A tiled surface is not a closed, oriented, self-intersection-free 2-manifold."""


class MeshingError(BrachyprepError):
    """The volume mesh could not be made or fails its checks."""


class FemError(BrachyprepError):
    """The finite-element system is singular, ill-posed or numerically unsafe."""


class BundleFormatError(BrachyprepError):
    """A bundle file violates its schema or fails integrity checks."""


class CacheError(BrachyprepError):
    """The stage cache cannot be used (permissions, disk)."""


class OutputError(BrachyprepError):
    """An output cannot be written: the folder is read-only or locked by another build, the disk is full."""


class InternalError(BrachyprepError):
    """A bug in brachyprep, not in the input: exit code 1."""

    exit_code = 1


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived (raised by the CLI's handler); the exit code is 128 + the signal number.

    A KeyboardInterrupt, so ``except Exception`` never swallows it and every temporary file is removed
    on the way out."""

    def __init__(self, signum: int):
        import signal

        self.signum = int(signum)
        self.exit_code = 128 + self.signum
        super().__init__(f"interrupted by {signal.Signals(self.signum).name}")
