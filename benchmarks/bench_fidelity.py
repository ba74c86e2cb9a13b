"""The needle loop against the thesis where it says something specific (issue 24): the tip located in the
deformed mesh (Alg. 4.2-4.3) against the earlier estimate, and node addition by relocation against the
exact remeshing (2.5-2.6), on the sample.

    python -m brachyprep.benchmarks.bench_fidelity [--holes C3 D4 c3.5 E5]

The sample is built twice into a temporary folder: at its defaults (tet10, footprint contact) and with
``kinv.element = "tet4"`` (the exact remeshing updates linear tets element by element).  Each hole is
inserted to 60 mm at 0.25 mm per step with:

* footprint contact points (the default), the tip located in the deformed mesh, and, as the baseline
  in the same run, with ``tip_location="contact"`` (the tip less the nearest contact's displacement);
* node contacts on the tet4 build, relocated (K unchanged), and exactly remeshed with the thesis's
  target (the tip's nominal image by the deformed element's basis functions) and, as the earlier
  target, the tip less the node's displacement (``tip_location="contact"``).

Reported per run: the depth at which the prostate is punctured (mm; empty if the path misses it), the
nodes moved in the mesh, the largest relocation (mm), the largest distance between the two tip
locations (``tip_location_shift``, mm), the axial base force at 20/40/60 mm and the median step
(ms); per hole, the mean and largest base-force difference of each run from the exact remeshing with
the thesis's target (N), and the tip location's own time inside the step (us, median).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine_info, table

HOLES = ("C3", "D4", "c3.5", "E5")
#: (label, bundle, Simulator keywords); the reference of the force differences is "node, exact"
RUNS = (
    ("footprint (default)", "default", {}),
    ("footprint, tip from contact", "default", {"tip_location": "contact"}),
    ("node, relocate", "tet4", {"contact": "node"}),
    ("node, exact", "tet4", {"contact": "node", "remesh": "exact"}),
    ("node, exact, target tip - u(node)", "tet4", {"contact": "node", "remesh": "exact", "tip_location": "contact"}),
)


def _insert(bundle, hole: str, **kw) -> dict:
    from brachyprep.runtime.simulate import Simulator

    sim = Simulator(bundle, **kw)
    F, ts, puncture, loc = [], [], None, []
    located = sim._locate_tip

    def timed(tip, events):  # the tip location's own time, inside the step
        t0 = time.perf_counter()
        got = located(tip, events)
        loc.append(time.perf_counter() - t0)
        return got

    sim._locate_tip = timed  # type: ignore[method-assign]
    for d in np.arange(1, 241) * 0.25:
        base, R = sim.pose(hole, float(d))
        t0 = time.perf_counter()
        r = sim.step(base, R, depth=float(d))
        ts.append(time.perf_counter() - t0)
        F.append(r.axial_force)
        if puncture is None and any(e.startswith("punctured prostate") for e in r.events):
            puncture = float(d)
    return {
        "F": np.array(F),
        "puncture": puncture,
        "moved": sum(c.remeshed for c in sim.contacts),
        "relocation": max((c.relocation for c in sim.contacts), default=0.0),
        "shift": sim.tip_location_shift,
        "step_ms": statistics.median(ts) * 1e3,
        "locate_us": statistics.median(loc) * 1e6,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--holes", nargs="+", default=list(HOLES))
    args = ap.parse_args(argv)
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
    from brachyprep.samples.generate import sample_dir

    print(machine_info())
    rows = []
    with tempfile.TemporaryDirectory() as td:
        paths = {
            "default": build(sample_dir(), outdir=Path(td) / "default").outdir / BUNDLE_FILE_NAME,
            "tet4": build(sample_dir(), outdir=Path(td) / "tet4", scene_overrides={"kinv": {"element": "tet4"}}).outdir
            / BUNDLE_FILE_NAME,
        }
        bundles = {k: open_bundle(p) for k, p in paths.items()}
        try:
            for hole in args.holes:
                got = {label: _insert(bundles[which], hole, **kw) for label, which, kw in RUNS}
                ref = got["node, exact"]["F"]
                for label, _, _ in RUNS:
                    g = got[label]
                    dF = np.abs(g["F"] - ref)
                    rows.append(
                        [
                            hole,
                            label,
                            "" if g["puncture"] is None else g["puncture"],
                            g["moved"],
                            g["relocation"],
                            g["shift"],
                            g["F"][79],
                            g["F"][159],
                            g["F"][239],
                            f"{dF.mean():.4f} / {dF.max():.3f}",
                            g["step_ms"],
                            g["locate_us"],
                        ]
                    )
        finally:
            for b in bundles.values():
                b.close()
    print(
        "The sample, insertions to 60 mm at 0.25 mm/step, flexible needle; tip location: the tet whose deformed image "
        "holds the tip (Alg. 4.2) unless 'tip from contact'; force differences from 'node, exact' (the thesis's target)"
    )
    print(
        table(
            [
                "hole",
                "contact",
                "prostate punctured at mm",
                "nodes moved",
                "max relocation mm",
                "tip location shift mm",
                "axial N at 20 mm",
                "at 40 mm",
                "at 60 mm",
                "|dF| vs node, exact: mean / max N",
                "step ms (median)",
                "tip location us (median)",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
