"""``brachyprep bench [PATIENT_DIR] -o OUT [--quick]``: cost against error over scene variants (see
:mod:`brachyprep.benchmarks.report`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "patient_dir", type=Path, nargs="?", default=None, help="patient directory (default: the bundled sample)"
    )
    p.add_argument(
        "-o", "--out", type=Path, default=Path("brachyprep-bench"), help="report folder (default ./brachyprep-bench)"
    )
    p.add_argument("--quick", action="store_true", help="two variants per sweep (minutes instead of tens of minutes)")
    p.add_argument("--repeats", type=int, default=5, help="timing repeats (medians)")
    p.add_argument(
        "--scene", type=Path, default=None, help="scene file for every variant (default: PATIENT_DIR/scene.toml)"
    )


def run(args: argparse.Namespace) -> int:
    from brachyprep.benchmarks.report import run_bench
    from brachyprep.samples.generate import sample_dir

    patient = args.patient_dir or sample_dir()
    data = run_bench(patient, args.out, quick=args.quick, repeats=args.repeats, scene=args.scene)
    if args.json:
        print(json.dumps(data, indent=1, default=float))
    elif not args.quiet:
        best = [s for s in data["element_size"] if s["pareto"]]
        print(
            f"wrote {args.out / 'bench.md'}: {len(data['culling'])} culling and {len(data['element_size'])} "
            "element-size "
            f"variants, {len(data['box_grading'])} box gradings, {len(data['meshers'])} meshers, "
            f"{len(data['stability'])} stability "
            "cases; Pareto element sizes " + ", ".join(f"{s['prostate_element_mm']:g} mm" for s in best)
        )
    return 0
