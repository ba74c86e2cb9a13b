"""The stage cache compressed or not: its size and a cold build of the sample, in one run.

    python -m brachyprep.benchmarks.bench_cache [--repeats 3]

Each repeat builds the sample cold (a fresh output folder, the in-process ``build`` with its default
jobs) once with the cache entries stored uncompressed (``tol.cache_zlib_level = 0``, a zlib stream of
stored blocks: the size of the layout before 0.2.0's compression) and once at the default level,
alternating, and reports the median wall time, each run's times and the cache folder's size against
the bundle's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine_info, table


def _mib(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 2**20


def main(argv: list[str] | None = None) -> int:
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME
    from brachyprep.runtime.tolerances import tol
    from brachyprep.samples.generate import sample_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(machine_info())
    default = tol.cache_zlib_level
    levels = (0, default)
    times: dict[int, list[float]] = {lvl: [] for lvl in levels}
    sizes: dict[int, tuple[float, float]] = {}
    try:
        with tempfile.TemporaryDirectory() as td:
            for rep in range(args.repeats):
                for lvl in levels:
                    object.__setattr__(tol, "cache_zlib_level", lvl)
                    out = Path(td) / f"level{lvl}-{rep}"
                    t0 = time.perf_counter()
                    build(sample_dir(), outdir=out)
                    times[lvl].append(time.perf_counter() - t0)
                    sizes[lvl] = (_mib(out / ".cache"), (out / BUNDLE_FILE_NAME).stat().st_size / 2**20)
    finally:
        object.__setattr__(tol, "cache_zlib_level", default)
    rows = [
        [
            f"zlib level {lvl}" + (" (default)" if lvl == default else " (entries stored uncompressed)"),
            float(np.median(times[lvl])),
            ", ".join(f"{t:.2f}" for t in times[lvl]),
            sizes[lvl][0],
            sizes[lvl][1],
            sizes[lvl][0] / sizes[lvl][1],
        ]
        for lvl in levels
    ]
    print(f"the sample, cold builds, {args.repeats} each, alternating")
    print(table(["cache entries", "build s (median)", "runs s", "cache MiB", "bundle MiB", "cache / bundle"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
