"""Shared helpers of the benchmark scripts: machine info, medians, Markdown tables."""

from __future__ import annotations

import os
import platform
from importlib import metadata
from typing import Sequence

from brachyprep.benchmarks.report import median_time  # noqa: F401 - re-exported for the scripts

__all__ = ["machine_info", "median_time", "table"]


def machine_info() -> str:
    try:
        import threadpoolctl

        blas = ", ".join(f"{i['internal_api']} {i.get('num_threads')}t" for i in threadpoolctl.threadpool_info())
    except Exception:  # noqa: BLE001 - optional
        blas = "?"
    versions = []
    for name in ("brachyprep", "numpy", "scipy", "gmsh", "trimesh", "manifold3d", "vtk"):
        try:
            versions.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            pass
    return (f"machine: {platform.platform()}, {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
            f"BLAS: {blas}\nversions: {', '.join(versions)}")


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    def fmt(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)
