"""Cohort builds: one process building the patients one after another against ``build-many`` on a Dask
LocalCluster of 1 and 2 workers and on a process pool of 2, in one run; and two workers given the same
patient at once.

    python -m brachyprep.benchmarks.bench_cohort [--patients 8] [--light] [--json PATH]

Patients: :func:`brachyprep.samples.synthetic.cohort` (generated, cycling through six contour
variations, seeds 100...; the default scenes unless ``--light``).  Every configuration starts from an
empty output folder and cache.  "sequential" is one Python process (a subprocess, so that it pays the
imports a worker pays) calling ``build`` for each patient with the default jobs (the cores); a cohort
worker gets cores / workers jobs.  Wall times include starting the cluster.  Peak memory per worker is
the largest ``peak_rss_mb`` of the builds it ran.  The bundles of every configuration are compared
(:func:`~brachyprep.runtime.bundlecheck.content_digest`).  "same patient twice": two folders with the
same files on 2 workers at once, against one of them alone: the second waits for the first's cache
entries (``build.json`` ``waited``) instead of making them again.  "cache entries per patient" is what
a per-stage task graph would ship between workers (the sum of the patient's stage cache entries).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from brachyprep.benchmarks.common import machine, machine_info, table

_SEQUENTIAL = """
import json, logging, sys, time
from pathlib import Path
logging.getLogger("brachyprep").setLevel(logging.ERROR)  # the builds' warnings are in their build.json
from brachyprep.pipeline.engine.build import build
from brachyprep.runtime.errors import BrachyprepError
out = Path(sys.argv[1])
t0 = time.perf_counter()
failed = {}
for p in sys.argv[2:]:
    try:
        build(Path(p), outdir=out / Path(p).name, cache_dir=out / ".cache", jobs=None)
    except BrachyprepError as exc:  # recorded and the loop goes on, as build-many does
        failed[Path(p).name] = str(exc)
print(json.dumps({"seconds": time.perf_counter() - t0, "failed": failed}))
"""


def _build_rows(out: Path, labels: list[str]) -> dict[str, dict]:
    from brachyprep.pipeline.engine.cohort import summarise

    return {n: summarise(out / n) for n in labels}


def _entry_mib(out: Path, label: str) -> float:
    rec = json.loads((out / label / "build.json").read_text())
    cache = out / ".cache"
    return sum((cache / n / f"{r['key']}.art").stat().st_size for n, r in rec["stages"].items()) / 2**20


def main(argv: list[str] | None = None) -> int:
    from brachyprep.pipeline.engine.cohort import run_cohort
    from brachyprep.pipeline.engine.threads import available_cores
    from brachyprep.samples.synthetic import cohort

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=8)
    ap.add_argument("--light", action="store_true", help="one planned hole and 4-node tets (a quick run)")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    args = ap.parse_args(argv)
    print(machine_info())
    cores = available_cores()
    results: dict = {"machine": machine(), "patients": args.patients, "light": args.light, "cores": cores}
    with tempfile.TemporaryDirectory(prefix="bench-cohort-") as td:
        root = Path(td)
        patients = cohort(root / "in", args.patients, seed=100, light=args.light)
        labels = [p.name for p in patients]
        runs: dict[str, dict] = {}

        seq = root / "sequential"
        t0 = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-c", _SEQUENTIAL, str(seq), *map(str, patients)],
            check=True,
            stdout=subprocess.PIPE,
            text=True,
        )
        failed = json.loads(done.stdout.strip().splitlines()[-1])["failed"]
        results["failed"] = failed
        built = [n for n in labels if n not in failed]
        rows = _build_rows(seq, built)
        runs["sequential (one process)"] = {
            "workers": 1,
            "seconds": time.perf_counter() - t0,
            "peak_mib": [max(r["peak_rss_mb"] or 0.0 for r in rows.values())],
            "digests": {n: r["content_sha256"] for n, r in rows.items()},
            "build_s": [r["build_seconds"] for r in rows.values()],
        }
        results["cache_entries_mib"] = sorted(_entry_mib(seq, n) for n in built)

        for scheduler, workers in (("local", 1), ("local", 2), ("processes", 2)):
            out = root / f"cohort-{scheduler}-{workers}"
            t0 = time.perf_counter()
            res = run_cohort(root / "in", out, scheduler=scheduler, workers=workers)
            wall = time.perf_counter() - t0
            by_worker: dict[str, float] = {}
            for r in res.rows:
                by_worker[r["worker"]] = max(by_worker.get(r["worker"], 0.0), r.get("peak_rss_mb") or 0.0)
            name = f"build-many, {workers} worker(s)" + (", process pool" if scheduler == "processes" else "")
            runs[name] = {
                "workers": workers,
                "seconds": wall,
                "peak_mib": sorted(by_worker.values()),
                "digests": {r["label"]: r.get("content_sha256") for r in res.rows if r["status"] == "built"},
                "build_s": [r["build_seconds"] for r in res.rows],
                "statuses": {r["label"]: r["status"] for r in res.rows},
            }

        # the same patient twice at once: one builds, the other waits for its entries
        twin = root / "twin"
        (twin / "in").mkdir(parents=True)
        shutil.copytree(patients[0], twin / "in" / "a")
        alone = run_cohort(twin / "in", twin / "alone", scheduler="local", workers=1)
        shutil.copytree(patients[0], twin / "in" / "b")
        both = run_cohort(twin / "in", twin / "both", scheduler="local", workers=2)
        waited = {
            n: sorted(
                s
                for s, r in json.loads((twin / "both" / n / "build.json").read_text())["stages"].items()
                if r["waited"]
            )
            for n in ("a", "b")
        }
        results["twin"] = {
            "one_s": alone.record["seconds"],
            "both_s": both.record["seconds"],
            "build_s": {r["label"]: r["build_seconds"] for r in both.rows},
            "waited": waited,
            "same_bundle": len({r["content_sha256"] for r in both.rows}) == 1,
        }

    base = runs["sequential (one process)"]
    same = all(r["digests"] == base["digests"] for r in runs.values())
    table_rows = []
    for name, r in runs.items():
        table_rows.append(
            [
                name,
                round(r["seconds"], 1),
                round(base["seconds"] / r["seconds"], 2),
                round(statistics.median(r["build_s"]), 2),
                ", ".join(f"{m:.0f}" for m in r["peak_mib"]),
            ]
        )
    results["runs"] = {n: {k: v for k, v in r.items() if k != "digests"} for n, r in runs.items()}
    results["bundles_identical"] = same
    print(
        f"{args.patients} generated patients ({'light' if args.light else 'default'} scenes), {cores} cores; "
        "every configuration from an empty cache"
    )
    print(
        table(
            ["configuration", "wall s", "speed-up vs sequential", "build s (median)", "peak MiB per worker"],
            table_rows,
        )
    )
    print(f"bundles identical across configurations: {same}")
    for n, why in results["failed"].items():
        others = {name: r.get("statuses", {}).get(n) for name, r in runs.items() if "statuses" in r}
        print(f"{n} failed (sequential): {why}; in the cohorts: {others}")
    t = results["twin"]
    print(
        f"same patient twice on 2 workers: {t['both_s']:.1f} s against {t['one_s']:.1f} s for one; "
        f"stages waited for: {t['waited']}; one bundle: {t['same_bundle']}"
    )
    e = results["cache_entries_mib"]
    print(
        f"cache entries per patient (what per-stage tasks would move): median {statistics.median(e):.1f} MiB, "
        f"max {max(e):.1f} MiB"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
