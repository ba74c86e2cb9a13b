"""Tiling: method (optimal edge / optimal area / level-set) x culling threshold -> vertices, triangles,
time, Hausdorff, volume error, minimum triangle angle.

    python benchmarks/bench_tiling.py [--repeats N]

Runs on the sample's prostate and the Eclipse phantom's PTV (from tests/data, if the checkout is
there).  The baseline in the same run is the level-set surface (the fallback)
at the same culling threshold: the "x faster" column is its time over the
optimal tiler's.  Times are medians of --repeats runs (2 noisy cores).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from brachyprep.benchmarks.common import machine_info, median_time, table
from brachyprep.pipeline.adapters.dicomio import PatientDir
from brachyprep.pipeline.engine.scene import scene_from_mapping
from brachyprep.pipeline.stages.cull import CullConfig, cull
from brachyprep.pipeline.stages.extract import configure as extract_cfg
from brachyprep.pipeline.stages.extract import extract
from brachyprep.pipeline.stages.tile import configure as tile_cfg
from brachyprep.pipeline.stages.tile import tile
from brachyprep.samples.generate import sample_dir


def cases():
    yield "sample prostate", sample_dir(), "Prostate"
    eclipse = Path(__file__).resolve().parents[1] / "tests/data/rtstruct/eclipse_prostate_phantom"
    if eclipse.exists():
        yield "Eclipse PTV", eclipse, "PTV"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(machine_info())
    rows = []
    for label, folder, roi in cases():
        scene = scene_from_mapping({"structures": {"s": {"aliases": [roi], "material": "prostate"}}})
        cs = extract(PatientDir(folder).load(), extract_cfg(scene))
        for threshold in (2.0, 3.0, 4.0, 5.0, 6.0):
            culled = cull(cs, CullConfig(threshold=threshold))
            res = {}
            for label_m, method, cost in (
                ("levelset", "levelset", "edge"),
                ("optimal edge", "optimal", "edge"),
                ("optimal area", "optimal", "area"),
            ):
                cfg = dataclasses.replace(tile_cfg(scene), method=method, cost=cost, node_spacing=threshold)
                t, out = median_time(lambda: tile(culled, cfg), args.repeats)
                res[label_m] = (t, out.accuracy["s"])
            for label_m in ("optimal edge", "optimal area", "levelset"):
                t, a = res[label_m]
                rows.append(
                    [
                        label,
                        threshold,
                        label_m,
                        a["vertices"],
                        a["triangles"],
                        t,
                        res["levelset"][0] / t,
                        a["hausdorff_culled_mm"],
                        a["hausdorff_original_mm"],
                        a["mean_original_mm"],
                        a["volume_error_pct"],
                        a["min_triangle_angle_deg"],
                    ]
                )
    print(
        table(
            [
                "case",
                "cull mm",
                "method",
                "vertices",
                "triangles",
                "time s (median)",
                "x faster than level-set",
                "Hausdorff to culled mm",
                "Hausdorff to original mm",
                "mean to original mm",
                "volume vs stacked %",
                "min triangle angle deg",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
