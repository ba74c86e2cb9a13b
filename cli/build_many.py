"""``brachyprep build-many ROOT_OR_LIST -o OUT [--scene FILE] [--scheduler local|processes|ADDRESS]
[--workers N] [--resume] [--anonymise]``: a cohort of patients, each built as ``brachyprep build`` builds
one, into ``OUT/<patient>/``, with one shared cache and one summary (``OUT/cohort.json``,
``OUT/cohort.html``).  Exit 0 when every patient built, 2 when a patient's input was refused, 1 when a
build hit an internal error twice or its worker kept dying (see :mod:`brachyprep.pipeline.engine.cohort`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from brachyprep.pipeline.engine.cohort import COHORT_HTML, Progress, run_cohort


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "source",
        type=Path,
        metavar="ROOT_OR_LIST",
        help="a folder with one patient folder per subfolder, or a text file with one patient folder per line",
    )
    p.add_argument("-o", "--out", type=Path, required=True, help="output folder: OUT/<patient>/, OUT/cohort.json")
    p.add_argument(
        "--scene", type=Path, help="scene TOML for every patient (default: each one's scene.toml, else the defaults)"
    )
    p.add_argument(
        "--scheduler",
        default="local",
        metavar="local|processes|inline|ADDRESS",
        help="'local' (default): a Dask LocalCluster on this machine; 'processes': a local process pool (no Dask); "
        "'inline': this process, one patient after another (debugging); "
        "ADDRESS: an existing Dask scheduler, e.g. tcp://host:8786 (the paths must be the same on its workers)",
    )
    p.add_argument("--workers", type=int, default=None, metavar="N", help="worker processes (default: the cores)")
    p.add_argument("--cache-dir", type=Path, help="the shared stage cache (default: OUT/.cache)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="skip patients whose bundle is complete and valid for this scene and version",
    )
    p.add_argument("--force", action="store_true", help="ignore cached stage results")
    p.add_argument(
        "--anonymise",
        "--anonymize",
        action="store_true",
        help="label patients (and their output folders) by a keyed hash of their path, not their folder name",
    )
    p.add_argument(
        "--jobs", type=int, default=None, metavar="N", help="stages at once per build (default: cores / workers)"
    )
    p.add_argument("--blas-threads", type=int, default=None, metavar="N", help="BLAS threads per stage (default 1)")


class _Display:
    """A one-line progress display on a terminal (rich), else a log line per patient."""

    def __init__(self, args: argparse.Namespace):
        self.quiet = args.quiet or args.json
        self.live = None
        if not self.quiet and sys.stderr.isatty():
            from rich.console import Console
            from rich.live import Live

            self.live = Live("", console=Console(stderr=True), refresh_per_second=4, transient=True)

    def pool(self, pool) -> None:
        if self.quiet:
            return
        where = pool.address or pool.kind
        print(f"brachyprep build-many: {pool.workers} worker(s) ({where})", file=sys.stderr)
        if pool.dashboard:
            print(f"Dask dashboard: {pool.dashboard}", file=sys.stderr)
        if self.live is not None:
            self.live.start()

    def progress(self, p: Progress) -> None:
        if self.live is not None:
            eta = f", ETA {p.eta_s:.0f} s" if p.eta_s is not None else ""
            self.live.update(
                f"patients: {p.done - p.failed} built, {p.failed} failed, {p.running} running, "
                f"{p.total - p.done - p.running} waiting of {p.total}; {p.seconds:.0f} s{eta}"
            )

    def row(self, row: dict) -> None:
        if self.quiet:
            return
        text = f"{row['label']}: {row['status']}"
        if row.get("error"):
            text += f": {row['error']}"
        elif row.get("nodes") is not None:
            text += (
                f" ({row['nodes']} nodes, {row.get('dihedral_min_deg', float('nan')):.1f}-"
                f"{row.get('dihedral_max_deg', float('nan')):.1f} deg, {row.get('build_seconds') or 0:.1f} s)"
            )
        if self.live is not None:
            self.live.console.print(text, markup=False, highlight=False)
        else:
            print(text, file=sys.stderr, flush=True)

    def stop(self) -> None:
        if self.live is not None:
            self.live.stop()


def run(args: argparse.Namespace) -> int:
    display = _Display(args)
    try:
        result = run_cohort(
            args.source,
            args.out,
            scene_file=args.scene,
            scheduler=args.scheduler,
            workers=args.workers,
            cache_dir=args.cache_dir,
            force=args.force,
            resume=args.resume,
            anonymise=args.anonymise,
            jobs=args.jobs,
            blas_threads=args.blas_threads,
            on_progress=display.progress,
            on_row=display.row,
            on_pool=display.pool,
        )
    finally:
        display.stop()
    counts = result.record["counts"]
    if args.json:
        print(
            json.dumps(
                {k: result.record[k] for k in ("status", "counts", "seconds")}
                | {"cohort_json": str(result.cohort_json)},
                indent=1,
            )
        )
    elif not args.quiet:
        done = counts["built"] + counts["resumed"]
        failed = len(result.rows) - done
        print(
            f"{done} of {len(result.rows)} patients built ({counts['resumed']} up to date)"
            + (f", {failed} failed (listed first in {result.out / COHORT_HTML})" if failed else "")
            + f" in {result.record['seconds']:.0f} s; wrote {result.cohort_json}"
        )
    return result.exit_code
