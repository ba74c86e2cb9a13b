"""TRUS frames in ``brachyprep simulate`` itself, as its ``run.json`` reports them, on the sample.

    python -m brachyprep.benchmarks.bench_simulate_trus [--depth 60]

D4 to ``--depth`` mm at 0.25 mm a step, the frames of: a fixed plane (``--probe-z``, every 4th step),
the plane behind the tip every 20th step (a new plane at most frames: the issue's stall) and every 4th
step, and a probe swept along z 0.5 mm a frame (``--probe-sweep``: every frame a new plane, mostly
between the acquired slices).  Each with what the frames need made before the loop (the default: the planes' tables,
``TrusSynthesizer.warm``; the K^-1 block read and a 10-node model's edge recovery factorised,
``Simulator.keep_block``) and, as the baseline in the same run, without (both replaced by no-ops: the
first frame, and each new plane's first frame, make them).  Every node's displacement per frame
comes from each contact point's kept response field (the default, ``tol.sim_field_bytes``) or, as the
baseline before it, from the whole K^-1 block's product and the edge recovery's sparse solve each
frame.  Reported: frames, median and slowest
frame (ms, as ``run.json``'s ``trus_ms_median`` and ``trus_ms_max``), the warm-up before the loop (s)
and frames/s at the median.  One process, the
synthesiser's default threads; the machine line says the rest.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from brachyprep.benchmarks.common import machine_info, table


def main(argv: list[str] | None = None) -> int:
    from dataclasses import replace

    from brachyprep.cli.main import main as cli
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime import simulate
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.runtime.tolerances import tol
    from brachyprep.runtime.trus import TrusSynthesizer
    from brachyprep.samples.generate import sample_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depth", type=float, default=60.0)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    print(machine_info())
    modes = [
        ("fixed plane z = 30 mm, every 4th step", ["--trus-every", "4", "--probe-z", "30"]),
        ("behind the tip, every 20th step", ["--trus-every", "20"]),
        ("behind the tip, every 4th step", ["--trus-every", "4"]),
        ("probe sweep 0.5 mm a frame, every 4th step", ["--trus-every", "4", "--probe-sweep", "0.5"]),
    ]
    rows, out = [], []
    warm, keep = TrusSynthesizer.warm, Simulator.keep_block
    variants = [  # (made before the loop, every node's displacement from)
        (True, "response fields"),
        (True, "block + edge solve (before)"),
        (False, "block + edge solve (before)"),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        bundle = build(sample_dir(), outdir=Path(tmp) / "sample").outdir / "bundle.vtkhdf"
        for label, extra in modes:
            for warmed, source in variants:
                TrusSynthesizer.warm = warm if warmed else (lambda self, planes=None: 0.0)
                Simulator.keep_block = keep if warmed else (lambda self: 0.0)
                simulate.tol = tol if source == "response fields" else replace(tol, sim_field_bytes=0)
                run = Path(tmp) / f"run-{len(rows)}"
                code = cli(
                    [
                        "simulate",
                        str(bundle),
                        "--hole",
                        "D4",
                        "--depth",
                        f"{args.depth:g}",
                        *extra,
                        "-o",
                        str(run),
                        "-q",
                    ]
                )
                TrusSynthesizer.warm = warm
                Simulator.keep_block = keep
                simulate.tol = tol
                assert code == 0, label
                r = json.loads((run / "run.json").read_text())
                row = [
                    label,
                    "made before the loop" if warmed else "made by the first frames",
                    source,
                    r["trus_frames"],
                    r["trus_ms_median"],
                    r["trus_ms_max"],
                    r["trus_warm_s"],
                    1e3 / r["trus_ms_median"],
                ]
                rows.append(row)
    headers = ["frames of", "plane tables, K^-1 block, edge recovery", "every node's u from", "frames"]
    headers += ["ms median", "ms max"]
    headers += ["warm-up s", "frames/s (median)"]
    print(f"D4 to {args.depth:g} mm, 0.25 mm a step")
    print(table(headers, rows))
    out = [dict(zip(headers, r)) for r in rows]
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": out}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
