"""Everyday contour variations, built at the default scene: does each one mesh, and how well?

    python benchmarks/bench_anatomy.py [--seeds 1,2,3] [--json benchmarks/results_anatomy.json] [--override JSON]

Each patient comes from :func:`brachyprep.samples.synthetic.anatomy_patient` (a TRUS-like patient
made independently of the committed sample: the urethra touching the capsule or running out of the
gland, a bilobed base, a missing plane, uneven spacing, a 3-point apex, a rectum 1 mm away, a
touching bladder, noisy dense contours, oblique planes, tiny and huge glands) and is built up to
``renumber`` at the default scene (or with ``--override``'s keys over it) plus the variation's
structures.  A case that does not build shows the first line of its error.  Columns as in ``bench_mesh_cases.py``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from brachyprep.benchmarks.bench_mesh_cases import HEADERS, measure, row
from brachyprep.benchmarks.common import machine_info, table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1", help="comma-separated generator seeds")
    ap.add_argument("--json", type=Path, default=None, help="write the numbers here too")
    ap.add_argument(
        "--override", default="{}", help='scene keys over the defaults, as JSON, e.g. \'{"mesh": {"adapt": "off"}}\''
    )
    args = ap.parse_args(argv)
    overrides = json.loads(args.override)
    from brachyprep.samples.synthetic import VARIATIONS, anatomy_patient

    print(machine_info())
    if overrides:
        print(f"scene overrides: {json.dumps(overrides, sort_keys=True)}")
    results, rows = {}, []
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        for seed in (int(s) for s in args.seeds.split(",")):
            for v in VARIATIONS:
                name = f"{v} (seed {seed})"
                patient = anatomy_patient(work / f"{v}-{seed}", v, seed=seed)
                c = measure(patient, work / f"{v}-{seed}-build", overrides, None)
                results[name] = c
                rows.append(row(name, c))
    built = sum("error" not in c for c in results.values())
    clean = sum("error" not in c and c["outside_targets"] == 0 for c in results.values())
    print(table(HEADERS, rows))
    print(f"{built} of {len(results)} build; {clean} meet every quality target (dihedral 15-150 deg, aspect <= 10)")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
