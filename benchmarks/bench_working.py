"""Boundary-condition switch of the working system: rank-one update vs a fresh block solve.

    python benchmarks/bench_working.py [--switches 10000]

For w = 5, 10, 20, 40 working nodes (3w dofs) a random symmetric positive
definite compliance (seeded) is switched ``switches`` times at random dofs; the
table gives the median time of one rank-one switch (thesis 2.8), of one fresh
build of KW from C (the baseline, in the same run), and the relative drift of the
switched KW from a fresh build at the end.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from brachyprep.benchmarks.common import machine_info, median_time, table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--switches", type=int, default=10_000)
    args = ap.parse_args(argv)
    from brachyprep.runtime.working import WorkingSystem, working_matrix

    print(machine_info())
    rows = []
    for w in (5, 10, 20, 40):
        r = 3 * w
        rng = np.random.default_rng(w)
        A = rng.normal(size=(r, r))
        C = A @ A.T + r * np.eye(r)
        ws = WorkingSystem(C)
        times = []
        for i in rng.integers(0, r, args.switches):
            t0 = time.perf_counter()
            ws.switch(int(i))
            times.append(time.perf_counter() - t0)
        t_switch = statistics.median(times)
        t_fresh, ref = median_time(lambda: working_matrix(C, ws.force_known), 201)
        drift = float(np.linalg.norm(ws.KW - ref) / np.linalg.norm(ref))
        rows.append([w, r, t_switch * 1e6, t_fresh * 1e6, t_fresh / t_switch, drift, ws.refreshes])
    print(
        table(
            [
                "working nodes",
                "dofs",
                "switch us (median)",
                "fresh us (median)",
                "x faster",
                "drift after switches",
                "fallbacks",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
