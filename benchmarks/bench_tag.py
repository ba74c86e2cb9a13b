"""Voxel-element tagging of the sample's slices: plane rasteriser vs VTK's static cell locator.

    python benchmarks/bench_tag.py [--repeats 3] [--strides 1,2,4]

The sample (12 slices of 640 x 480 at stride 1 = 3,686,400 voxels) is built up
to ``renumber`` once; each method is then timed ``repeats`` times (median).
The VTK locator is the baseline in the same run.  Accuracy columns: pixels
inside the mesh, the largest position reconstruction error from the element's
nodes and weights (mm), the most negative weight, and the share of pixels on
which the two methods pick a different (face-sharing) element.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine_info, median_time, table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--strides", default="1,2,4")
    args = ap.parse_args(argv)
    from brachyprep.pipeline.engine.build import build
    from brachyprep.pipeline.stages.tag import TagConfig, tag
    from brachyprep.samples.generate import sample_dir

    r = build(sample_dir(), outdir=Path(tempfile.mkdtemp()), until="renumber")
    m, cs = r.artifacts["renumber"], r.artifacts["extract"]
    print(machine_info())
    print(
        f"mesh: {len(m.points)} nodes, {len(m.tets)} tets; slices: {len(cs.images.geometry.slice_z)} of "
        f"{cs.images.geometry.columns} x {cs.images.geometry.rows}"
    )
    rows = []
    for stride in (int(s) for s in args.strides.split(",")):
        res = {}
        for method in ("vtk", "raster"):
            res[method] = median_time(lambda: tag(m, cs, TagConfig(stride=stride, method=method)), args.repeats)
        base = res["vtk"][0]
        for method in ("vtk", "raster"):
            t, out = res[method]
            other = res["raster" if method == "vtk" else "vtk"][1]
            rows.append(
                [
                    stride,
                    out.element.size,
                    method,
                    t,
                    base / t,
                    int((out.element >= 0).sum()),
                    out.checks["reconstruction_error_mm"],
                    out.checks["weight_min"],
                    float(np.mean(out.element != other.element)),
                ]
            )
    print(
        table(
            [
                "stride",
                "voxels",
                "method",
                "median s",
                "x faster than vtk",
                "inside",
                "recon err mm",
                "min weight",
                "share differing",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
