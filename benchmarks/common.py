"""Shared helpers of the benchmark scripts: machine info, medians, Markdown tables."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["machine", "machine_info", "median_time", "table"]

#: Headless Chromium for the viewer's bench and browser test: Debian's (Playwright cannot download its own
#: here), SwiftShader for WebGL without a GPU, the page composited on the CPU directly (not through
#: SwiftShader's GL), and, as the machine notes say, no background networking (the closed network
#: refuses Chromium's connections many at a time).
CHROMIUM = os.environ.get("BRACHYPREP_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-gpu-compositing",
]

#: The packages a benchmark script names in its header line.
VERSIONED = ("brachyprep", "numpy", "scipy", "gmsh", "mmgpy", "trimesh", "manifold3d", "vtk")


def median_time(fn, repeats: int = 5) -> tuple[float, object]:
    """Median wall time (s) of ``repeats`` calls of ``fn``, and its last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _blas() -> str:
    try:
        import threadpoolctl

        return ", ".join(f"{i['internal_api']} {i.get('num_threads')}t" for i in threadpoolctl.threadpool_info())
    except Exception:  # noqa: BLE001 - optional
        return "?"


def machine() -> dict:
    """The machine, thread settings and package versions a benchmark ran with (for its JSON); the
    versions are the ones a build records in its ``build.json``."""
    from brachyprep.pipeline.engine.runner import package_versions

    return {
        "platform": platform.platform(),
        "processor": platform.machine(),
        "cpus": os.cpu_count(),
        "blas": _blas(),
        **package_versions(),
    }


def machine_info() -> str:
    """:func:`machine` as the two lines a benchmark script prints above its table."""
    m = machine()
    versions = ", ".join(f"{n} {m[n]}" for n in VERSIONED if n in m)
    return (
        f"machine: {m['platform']}, {m['processor']}, {m['cpus']} cores, python {m['python']}, "
        f"BLAS: {m['blas']}\nversions: {versions}"
    )


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    def fmt(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def emit(headers: list, rows: list, results: dict, json_path: Path | None) -> None:
    """Print a bench's table, and write its numbers as JSON where asked (sorted keys, one line per value)."""
    print(table(headers, rows))
    if json_path is not None:
        json_path.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")


def rtstruct_points(patient: Path, names: Sequence[str]) -> np.ndarray | None:
    """(m, 3) DICOM patient (LPS) mm: every ContourData point of the first ROI whose name (lower case) is
    one of ``names``, read straight from the RTSTRUCT under ``patient`` with pydicom (not through
    brachyprep's extraction: an independent check of where exported geometry lands); None if none."""
    import pydicom

    for f in sorted(Path(patient).rglob("*")):
        if not f.is_file():
            continue
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True)
        except Exception:  # noqa: BLE001 - not a DICOM file
            continue
        if ds.get("Modality") != "RTSTRUCT":
            continue
        roi = {int(r.ROINumber): str(r.ROIName).lower() for r in ds.StructureSetROISequence}
        for rc in ds.ROIContourSequence:
            if roi.get(int(rc.ReferencedROINumber)) in names:
                return np.concatenate([np.asarray(c.ContourData, float).reshape(-1, 3) for c in rc.ContourSequence])
    return None
