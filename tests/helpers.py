"""Test helpers: the one path to shared test data, and small DICOM cases built in code."""

from __future__ import annotations

import shutil
from pathlib import Path

from brachyprep.samples.synthetic import (  # the synthetic cases live in the package (bench uses them)
    circle,
    make_patient,
)

__all__ = [
    "REPO",
    "TESTDATA",
    "testdata",
    "copy_case",
    "pydicom_rtstruct",
    "circle",
    "make_patient",
    "SLOW_BUNDLE_WRITER",
]

REPO = Path(__file__).resolve().parents[1]
#: the real vendors' RTSTRUCT files, in the repository (origin, licence and SHA-256 beside them)
TESTDATA = REPO / "tests" / "data" / "rtstruct"


#: ``python -c SLOW_BUNDLE_WRITER <brachyprep CLI arguments>``: runs the CLI with a bundle writer that
#: prints WRITING and sleeps once it is about to write K^-1, so a test can signal or kill it mid-write
SLOW_BUNDLE_WRITER = """
import sys, time
from brachyprep.pipeline.stages import bundle as b
from brachyprep.cli.main import main
real = b.write_bundle
def slow(*a, **k):
    def progress(p):
        if p == "/fem/kinv/block":
            print("WRITING", flush=True)
            time.sleep(600)
    return real(*a, **{**k, "progress": progress})
b.write_bundle = slow
sys.exit(main(sys.argv[1:]))
"""


def testdata(*parts: str) -> Path:
    """Path inside ``tests/data/rtstruct`` (the real vendors' files)."""
    path = TESTDATA.joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"test data missing: {path} (it is part of the repository: check the clone)")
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


#: The Eclipse phantom's structures by their RTSTRUCT names: the PTV as the prostate, and its rectum.
ECLIPSE_SCENE = '[structures.prostate]\naliases = ["PTV"]\n[structures.rectum]\naliases = ["Rectum"]\n'


def build_eclipse(tmp_path: Path, extra: str = "", until: str = "renumber"):
    """Build the Eclipse phantom (tests/data) with :data:`ECLIPSE_SCENE` plus ``extra`` scene TOML lines."""
    from brachyprep.pipeline.engine.build import build

    scene = tmp_path / "scene.toml"
    scene.write_text(ECLIPSE_SCENE + extra)
    return build(testdata("eclipse_prostate_phantom"), scene_file=scene, outdir=tmp_path / "o", until=until)
