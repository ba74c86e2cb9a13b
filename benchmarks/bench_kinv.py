"""K^-1: sparse LU columns (needle mode: 300 columns), dense Cholesky+potri (full mode), sparse LU all
columns, vs numpy.linalg.inv.

    python benchmarks/bench_kinv.py [--sizes 600,2000,5000] [--skip-inv-above N]

Each run happens in a fresh subprocess so that its peak resident memory
(ru_maxrss) is its own.  Meshes are Kuhn-subdivided blocks (6 tets per 2 mm
cube, jittered interior), soft tissue E = 0.06 MPa, nu = 0.45, the bottom face
fixed.  The residual is ||K X - E|| / ||E|| over the computed columns.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap

from brachyprep.benchmarks.common import machine_info, table

CHILD = textwrap.dedent("""
    import json, resource, sys, time, itertools
    import numpy as np
    from brachyprep.runtime import fem
    from brachyprep.pipeline.stages.kinv import dense_inverse, solve_columns
    from brachyprep.pipeline.stages.renumber import right_handed, rcm_order
    n_target, method = int(sys.argv[1]), sys.argv[2]
    k = round(n_target ** (1 / 3))
    nx, ny, nz = k, k, max(2, round(n_target / (k * k)))
    axes = (np.arange(nx) * 2.0, np.arange(ny) * 2.0, np.arange(nz) * 2.0)
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(len(g)).reshape(nx, ny, nz)
    e = np.eye(3, dtype=int)
    tets = []
    for i, j, kk in itertools.product(range(nx - 1), range(ny - 1), range(nz - 1)):
        b = np.array([i, j, kk])
        for p in itertools.permutations(range(3)):
            c1 = b + e[p[0]]; c2 = c1 + e[p[1]]
            tets.append([idx[tuple(c)] for c in (b, c1, c2, b + 1)])
    inner = np.all((g > 0) & (g < g.max(0)), axis=1)
    g[inner] += np.random.default_rng(0).uniform(-0.3, 0.3, (inner.sum(), 3))
    tets, _ = right_handed(g, np.array(tets))
    perm = rcm_order(len(g), tets); inv = np.argsort(perm); g = g[perm]; tets = inv[tets]
    K = fem.apply_dirichlet(fem.assemble_stiffness(g, tets, np.full(len(tets), 0.06), np.full(len(tets), 0.45)),
                            np.nonzero(g[:, 2] == 0)[0])
    n = len(g)
    t0 = time.perf_counter()
    if method == "inv":
        X = np.linalg.inv(K.toarray()); cols = np.arange(3 * n)
    elif method == "full":
        X = dense_inverse(K); cols = np.arange(3 * n)
    elif method == "sparse-all":
        X, _ = solve_columns(K, np.arange(n)); cols = np.arange(3 * n)
    else:
        nodes = np.linspace(0, n - 1, 100).astype(int)
        X, _ = solve_columns(K, nodes); cols = (3 * nodes[:, None] + np.arange(3)).ravel()
    t = time.perf_counter() - t0
    R = K @ X; R[cols, np.arange(len(cols))] -= 1.0
    res = float(np.linalg.norm(R) / np.sqrt(len(cols)))
    print(json.dumps({"nodes": n, "seconds": t, "residual": res,
                      "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "columns": int(len(cols))}))
""")


def run(n: int, method: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(n), method], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="600,2000,5000")
    ap.add_argument("--skip-inv-above", type=int, default=10**9)
    ap.add_argument("--skip-sparse-all-above", type=int, default=3000)
    args = ap.parse_args(argv)
    print(machine_info())
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        results = {m: run(n, m) for m in ("needle", "full")}
        results["sparse-all"] = run(n, "sparse-all") if n <= args.skip_sparse_all_above else None
        results["inv"] = run(n, "inv") if n <= args.skip_inv_above else None
        base = results["inv"]["seconds"] if results["inv"] else None
        for m, label in (
            ("needle", "sparse LU, 300 columns (needle mode)"),
            ("full", "dense Cholesky + potri (full mode)"),
            ("sparse-all", "sparse LU, all 3n columns (old full mode)"),
            ("inv", "numpy.linalg.inv (baseline)"),
        ):
            r = results[m]
            if r is None:
                rows.append([n, label, "skipped", "", "", "", ""])
                continue
            rows.append(
                [
                    r["nodes"],
                    label,
                    r["columns"],
                    r["seconds"],
                    (base / r["seconds"]) if base else "",
                    r["peak_mb"],
                    r["residual"],
                ]
            )
    print(table(["nodes", "method", "columns", "time s", "x faster than inv", "peak RSS MB", "residual"], rows))
    print(
        "reference on these machines (first measured): inv ~0.2 / 7 / 110 s; Cholesky+potri ~0.08 / 2.5 / 32 s; "
        "sparse, 300 columns ~0.1 / 1.1 / 5 s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
