"""Test helpers: the one path to shared test data, and small DICOM cases built in code."""

from __future__ import annotations

import shutil
from pathlib import Path

from brachyprep.samples.synthetic import (  # the synthetic cases live in the package (bench uses them)
    circle,
    make_patient,
)

__all__ = ["REPO", "SHARED", "testdata", "copy_case", "pydicom_rtstruct", "circle", "make_patient"]

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def testdata(*parts: str) -> Path:
    """Path inside ``../shared/data/rtstruct`` (the real vendors' files)."""
    path = SHARED.joinpath("data", "rtstruct", *parts)
    if not path.exists():
        raise FileNotFoundError(f"shared test data missing: {path} (the repo expects ../shared beside it)")
    return path


def copy_case(name: str, dest: Path) -> Path:
    """Copy one shared case folder to ``dest`` (a writable patient dir)."""
    shutil.copytree(testdata(name), dest)
    return dest


def pydicom_rtstruct() -> Path:
    """pydicom's own meta-less ``rtstruct.dcm`` test file."""
    from pydicom.data import get_testdata_file

    return Path(get_testdata_file("rtstruct.dcm"))


testdata.__test__ = False  # a helper, not a test
