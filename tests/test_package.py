"""Packaging: a real wheel holds the schemas, the sample and the entry point, and works alone;
the runtime imports without the build stack."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from helpers import REPO

HEAVY = (
    "gmsh",
    "pydicom",
    "pyvista",
    "vtk",
    "trimesh",
    "manifold3d",
    "meshio",
    "matplotlib",
    "shapely",
    "rich",
    "jsonschema",
)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "--no-build-isolation", "-q", "-w", str(out)],
        check=True,
        cwd=out,
    )
    (whl,) = out.glob("brachyprep-*.whl")
    return whl


def test_wheel_contains_schemas_sample_and_entry_point(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in (
        "brachyprep/schemas/scene.schema.json",
        "brachyprep/samples/trus_phantom/RS.dcm",
        "brachyprep/samples/trus_phantom/US_011.dcm",
        "brachyprep/samples/trus_phantom/scene.toml",
        "brachyprep/samples/generate.py",
        "brachyprep/pipeline/stages/extract.py",
        "brachyprep/runtime/errors.py",
        "brachyprep/cli/main.py",
        "brachyprep/cli/__main__.py",
        "brachyprep/cli/viewer/index.html",
        "brachyprep/cli/viewer/app.js",
        "brachyprep/cli/viewer/vendor/three.module.min.js",
        "brachyprep/cli/viewer/vendor/OrbitControls.min.js",
        "brachyprep/cli/viewer/vendor/LICENSE-three.txt",
    ):
        assert required in names, required
    assert not any(n.startswith(("tests/", "brachyprep/tests")) for n in names)
    ep = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(ep).decode()
    assert "brachyprep = brachyprep.cli.main:entry" in text


def test_the_wheel_alone_builds_the_sample_outside_the_repository(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "work"
    work.mkdir()
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(site)!r})
        sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
        import brachyprep.pipeline, brachyprep.cli.main
        assert brachyprep.pipeline.__file__.startswith({str(site)!r}), brachyprep.pipeline.__file__
        raise SystemExit(brachyprep.cli.main.main(["build", "-q"]))
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=work, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((work / "brachyprep-out" / "trus_phantom" / "build.json").read_text())
    assert record["status"] == "ok"
    assert "patient_dir" not in record and len(record["patient_dir_hash"]) == 64
    assert str(site) not in json.dumps(record)  # the sample lives in the wheel's folder: named nowhere


def test_runtime_imports_with_only_numpy_scipy_h5py():
    code = textwrap.dedent(f"""
        import importlib, pkgutil, sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {HEAVY!r}:
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import brachyprep.runtime as rt
        mods = [m.name for m in pkgutil.walk_packages(rt.__path__, "brachyprep.runtime.")]
        for m in mods:
            importlib.import_module(m)
        from brachyprep.runtime.needle import NeedleModel  # and the needle model assembles and solves
        NeedleModel.build(length=50.0, diameter=1.27, youngs_modulus=2e5, poissons_ratio=0.3, sections=5)
        assert not [m for m in sys.modules if m.split(".")[0] in {HEAVY!r}]
        print(len(mods))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout.strip()) >= 9  # errors, tolerances, bundle, working, fem, needle, simulate, trus, template


def test_the_blocker_really_blocks():
    code = (
        "import sys\nclass B:\n    def find_spec(self, n, p=None, t=None):\n"
        "        if n.split('.')[0] == 'pydicom': raise ImportError(n)\nsys.meta_path.insert(0, B())\n"
        "import brachyprep.pipeline.adapters.dicomio as d\nd.PatientDir('.').load()"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode != 0 and "ImportError" in proc.stderr
