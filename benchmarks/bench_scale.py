"""Scale: cold builds of the sample and of a CT-sized patient, stage by stage, with what they store and cost.

    python benchmarks/bench_scale.py [--repeats 3] [--ct-slices 160] [--no-ct-baseline] [--json FILE]

Sections (each prints a Markdown table; ``--json`` also writes the numbers):

1. **Cold builds**, one job (so each stage's peak memory is its own), a fresh cache: the sample
   (``samples/trus_phantom``) and a generated planning-CT-sized patient
   (``samples.synthetic.ct_patient``: 160 slices of 512 x 512 at 1.5 / 0.9 mm, prostate, bladder,
   rectum); per stage seconds and peak RSS, the build's wall time, the bundle's size by group, the
   cache's size and a bundle load (open, mesh, materials; median).  Baselines in the same run: the
   sample with the previous bundle layout (``bundle.tag_weights = "stored"``) and, unless
   ``--no-ct-baseline``, the CT patient with the previous default box (``box.inplane = "image"``:
   the CT's whole field of view).  Also the sample with the default jobs (the free cores).
2. **BLAS threads**: the sample's ``kinv`` stage with 1 BLAS thread and with one per core, on the
   idle machine and with one competing busy process (a Python loop), medians of ``repeats``.
3. **TRUS frames per second** on the sample (640 x 480) and on the CT patient (its cropped window):
   at a fixed plane, with the plane following the needle tip during an insertion (the CLI's
   ``--trus-every 1``), and swept along z 0.5 mm a frame (a probe on its stepper: every frame a new
   plane); medians.  The image time is the synthesiser's; the displacements every node's from the
   simulator's after its ``keep_block`` (as ``brachyprep simulate`` does): from the contact points'
   response fields, made from K^-1's edge rows where they fit ``tol.sim_field_bytes`` and otherwise
   by edge solves (a point's first frame: one solve with the other new points'); the CLI's per-frame
   time holds both.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine, machine_info, median_time, table


def _du_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file()) / 2**20


def _load_s(bundle: Path, repeats: int) -> float:
    from brachyprep.runtime.bundle import open_bundle

    def load():
        with open_bundle(bundle) as b:
            b.points, b.tets, b.region, b.region_names, b.read("/regions/youngs_modulus")

    return median_time(load, max(repeats, 5))[0]


def _build_row(name: str, patient: Path, work: Path, repeats: int, overrides: dict | None = None, jobs=1) -> dict:
    from brachyprep.pipeline.engine.build import build

    out = work / name
    t0 = time.perf_counter()
    r = build(patient, outdir=out, jobs=jobs, scene_overrides=overrides, force=True)
    wall = time.perf_counter() - t0
    rec = json.loads(r.build_json.read_text())
    stages = {n: {"s": s["seconds"], "peak_mb": s.get("peak_rss_mb")} for n, s in rec["stages"].items()}
    info = r.artifacts["bundle"]
    mesh = r.artifacts["renumber"]
    return {
        "name": name,
        "wall_s": wall,
        "stages": stages,
        "peak_mb": rec.get("peak_rss_mb"),
        "threads": rec.get("threads"),
        "nodes": len(mesh.points),
        "kinv_columns": int(r.artifacts["kinv"].block.shape[1]),
        "bundle_mb": info.size_bytes / 2**20,
        "bundle_groups_mb": info.sizes_mb,
        "cache_mb": _du_mb(out / ".cache"),
        "load_s": _load_s(out / "bundle.vtkhdf", repeats),
        "outdir": str(out),
    }


def _busy() -> subprocess.Popen:
    """One competing CPU-bound process (as another build or the user's editor would be)."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def _kinv_threads(sample_out: Path, repeats: int) -> list[dict]:
    from threadpoolctl import threadpool_limits

    from brachyprep.pipeline.engine.build import build, resolve_scene
    from brachyprep.pipeline.stages import kinv as kinv_stage
    from brachyprep.samples.generate import sample_dir

    r = build(sample_dir(), outdir=sample_out, until="kinv", jobs=1)  # all cached: the sample build's folder
    m, placement = r.artifacts["renumber"], r.artifacts["template"]
    cfg = kinv_stage.configure(resolve_scene(sample_dir(), None))
    cores = os.cpu_count() or 1
    rows = []
    for load in ("idle", "one busy process"):
        proc = _busy() if load != "idle" else None
        try:
            time.sleep(0.5 if proc else 0.0)
            for threads in (1, cores):
                with threadpool_limits(limits=threads):
                    t, _ = median_time(lambda: kinv_stage.kinv(m, placement, cfg), repeats)
                rows.append({"load": load, "blas_threads": threads, "kinv_s": t})
        finally:
            if proc is not None:
                proc.kill()
                proc.wait()
    return rows


def _trus_rows(name: str, bundle_path: Path, repeats: int) -> list[dict]:
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.runtime.trus import TrusSynthesizer

    rows = []
    with open_bundle(bundle_path) as b:
        sim = Simulator(b)
        hole = (
            "D4"
            if "D4" in list(b.read("/template/holes_over_target"))
            else str(b.read("/template/holes_over_target")[0])
        )
        synth = TrusSynthesizer(b)
        shape = synth.shape
        box = sim.box
        depth = float(min(40.0, 0.8 * (box[1, 2] - box[0, 2])))
        # what brachyprep simulate makes before its loop (the block, the edge rows while they fit)
        warm = sim.keep_block()
        # following the tip: a frame every step of an insertion at 0.25 mm a step (a new slice every few)
        times, recover = [], []
        for r in sim.insert(hole, depth, 0.25):
            z = synth.plane_behind(float(r.tip[2]))
            t0 = time.perf_counter()
            u = sim.displacements()  # every node's: the response fields, or the block and one edge solve
            t1 = time.perf_counter()
            synth.image(z, u, needle=r.knots, nominal=sim.nominal_points())
            times.append(time.perf_counter() - t1)
            recover.append(t1 - t0)
        u, nominal, knots = sim.displacements(), sim.nominal_points(), r.knots
        zf = synth.plane_behind(float(r.tip[2]) - 5.0)
        fixed = [median_time(lambda: synth.image(zf, u, needle=knots, nominal=nominal), 1)[0] for _ in range(20)]
        zs = np.arange(box[0, 2] + 2.0, box[1, 2] - 2.0, 0.5)
        sweep = []
        for z in zs[: max(repeats * 20, 40)]:
            t0 = time.perf_counter()
            synth.image(float(z), u, needle=knots, nominal=nominal)
            sweep.append(time.perf_counter() - t0)
        synth.close()
    for mode, ts, extra in (
        ("fixed plane", fixed, None),
        ("following the tip", times, recover),
        ("probe sweep, 0.5 mm a frame", sweep, None),
    ):
        med = float(np.median(ts))
        rows.append(
            {
                "case": name,
                "pixels": f"{shape[1]} x {shape[0]}",
                "mode": mode,
                "frames": len(ts),
                "ms_median": 1e3 * med,
                "ms_p95": 1e3 * float(np.percentile(ts, 95)),
                "fps": 1.0 / med,
                "displacements_ms_median": None if extra is None else 1e3 * float(np.median(extra)),
                "displacements_ms_p95": None if extra is None else 1e3 * float(np.percentile(extra, 95)),
                "warm_s": None if extra is None else warm,
                "fields": None if extra is None else sim._edge_block is not None or sim.n_fe == len(sim.points),
            }
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ct-slices", type=int, default=160)
    ap.add_argument("--no-ct-baseline", action="store_true", help="skip the CT build with the previous default box")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    from brachyprep.samples.generate import sample_dir
    from brachyprep.samples.synthetic import ct_patient

    print(machine_info())
    results: dict = {"machine": machine()}
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        ct = ct_patient(work / "ct_patient", slices=args.ct_slices)
        builds = [
            _build_row("sample", sample_dir(), work, args.repeats),
            _build_row(
                "sample, tag weights stored (before)",
                sample_dir(),
                work,
                args.repeats,
                {"bundle": {"tag_weights": "stored"}},
            ),
            _build_row("sample, default jobs", sample_dir(), work, args.repeats, jobs=None),
            _build_row("CT patient", ct, work, args.repeats),
        ]
        if not args.no_ct_baseline:
            builds.append(
                _build_row("CT patient, box = image (before)", ct, work, args.repeats, {"box": {"inplane": "image"}})
            )
        results["builds"] = builds
        stage_names = list(builds[0]["stages"])
        print(f"\nCT patient: {args.ct_slices} slices of 512 x 512 (1.5 mm apart, 0.9 mm pixels)\n")
        print("## Cold builds (one job unless said; seconds, peak RSS MiB per stage)\n")
        print(
            table(
                ["build", "nodes", "K^-1 columns", "wall s", "peak MiB"] + stage_names,
                [
                    [b["name"], b["nodes"], b["kinv_columns"], b["wall_s"], b["peak_mb"] or 0.0]
                    + [
                        f"{b['stages'][n]['s']:.2f} / {b['stages'][n]['peak_mb']:.0f}"
                        if b["stages"][n]["peak_mb"]
                        else f"{b['stages'][n]['s']:.2f}"
                        for n in stage_names
                    ]
                    for b in builds
                ],
            )
        )
        groups = sorted(
            {g for b in builds for g in b["bundle_groups_mb"]}, key=lambda g: -builds[0]["bundle_groups_mb"].get(g, 0)
        )
        print("\n## What a build stores (MB) and a bundle load (open, mesh, materials)\n")
        print(
            table(
                ["build", "bundle MB", "cache MB", "load ms"] + groups[:6],
                [
                    [b["name"], b["bundle_mb"], b["cache_mb"], 1e3 * b["load_s"]]
                    + [b["bundle_groups_mb"].get(g, 0.0) for g in groups[:6]]
                    for b in builds
                ],
            )
        )
        print("\n## BLAS threads: the sample's kinv stage (medians)\n")
        kt = _kinv_threads(Path(builds[0]["outdir"]), args.repeats)
        results["kinv_threads"] = kt
        print(
            table(["machine load", "BLAS threads", "kinv s"], [[r["load"], r["blas_threads"], r["kinv_s"]] for r in kt])
        )
        print("\n## TRUS frames (one synthesiser, its default threads)\n")
        tr = _trus_rows("sample", Path(builds[0]["outdir"]) / "bundle.vtkhdf", args.repeats)
        tr += _trus_rows("CT patient", Path(builds[3]["outdir"]) / "bundle.vtkhdf", args.repeats)
        results["trus"] = tr
        print(
            table(
                [
                    "case",
                    "pixels",
                    "plane",
                    "frames",
                    "image ms median",
                    "image ms p95",
                    "frames/s",
                    "+ displacements ms median / p95",
                    "from",
                    "warm-up s",
                ],
                [
                    [r["case"], r["pixels"], r["mode"], r["frames"], r["ms_median"], r["ms_p95"], r["fps"]]
                    + [
                        "-"
                        if r["displacements_ms_median"] is None
                        else f"{r['displacements_ms_median']:.3g} / {r['displacements_ms_p95']:.3g}"
                    ]
                    + (
                        ["-", "-"]
                        if r["warm_s"] is None
                        else [
                            "response fields" if r["fields"] else "response fields by edge solves",
                            r["warm_s"],
                        ]
                    )
                    for r in tr
                ],
            )
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
