"""Meshers on the same surfaces: gmsh Frontal / Delaunay / HXT (with and without optimisation and
brachyprep's repair), TetGen and fTetWild -> nodes, tets, time, dihedral range, aspect ratio,
conformity, and whether the mesh quality targets are met.

    pip install -e ".[bench]"           # optional: TetGen and fTetWild
    python benchmarks/bench_meshers.py [--repeats N]

The surfaces are the sample's tiled structures (kept, as the default scene does) and its box
faces graded from 14 mm near the structures to 60 mm (the default scene).  "interface kept" is
the fraction of the structures' interface triangles that are faces of the volume mesh (fTetWild
does not keep its input surface, only an envelope of it).  Times are medians of --repeats runs on
the 2-core machine; the baseline in the same run is gmsh Delaunay with repair.  The rows are made
by :func:`brachyprep.benchmarks.report.mesher_rows`, which ``brachyprep bench`` also reports.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from brachyprep.benchmarks.common import machine_info
from brachyprep.benchmarks.report import MESHERS, mesher_rows, mesher_table
from brachyprep.pipeline.engine.build import build
from brachyprep.pipeline.engine.scene import load_scene
from brachyprep.pipeline.stages.mesh import configure
from brachyprep.samples.generate import sample_dir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(machine_info())
    with tempfile.TemporaryDirectory() as tmp:
        res = build(sample_dir(), outdir=Path(tmp), until="tile")
        placed = build(sample_dir(), outdir=Path(tmp), until="template")
    cfg = configure(load_scene(sample_dir() / "scene.toml"))
    rows = mesher_rows(res.artifacts["tile"], placed.artifacts["template"], cfg, MESHERS["full"], repeats=args.repeats)
    print(mesher_table(rows, baseline="gmsh delaunay + repair"))
    print("thesis (GiD, advancing front): 570 nodes, 2801 tets, dihedral 9.94 / 159.49 deg, aspect ratio < 15")
    d = next(r for r in rows if "(default)" in r["mesher"])
    print(
        f"brachyprep default against the thesis: {d['nodes']} / 570 nodes ({d['nodes'] / 570:.2f}x), "
        f"min dihedral {d['dihedral_min_deg']:.2f} vs 9.94 deg ({d['dihedral_min_deg'] - 9.94:+.2f}), "
        f"max dihedral {d['dihedral_max_deg']:.2f} vs 159.49 deg ({d['dihedral_max_deg'] - 159.49:+.2f}), "
        f"max aspect ratio {d['aspect_ratio_max']:.2f} vs < 15; meshing {d['seconds']:.2f} s (median; target < 2 s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
