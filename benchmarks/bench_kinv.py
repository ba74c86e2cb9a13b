"""K^-1: selected columns (needle mode) by the wanted-dofs-last factorisation and panel back substitution,
against SuperLU's column-at-a-time solve, dense Cholesky+potri (full mode), and numpy.linalg.inv.

    python benchmarks/bench_kinv.py [--sizes 600,2000,5000] [--skip-inv-above N] [--no-sample]

Part 1, the sample's own K (10-node, the default scene; built once, then each method in a fresh
process): the needle mode's columns and all corner columns, by the stage's solver
(:mod:`brachyprep.pipeline.adapters.sparsesolve`) and by SuperLU's ``solve`` on its own
minimum-degree factor (the stage's method until 0.2.0); CHOLMOD (the sksparse-minimal wheel:
scikit-sparse itself has no wheel and builds against a system SuiteSparse) and MKL PARDISO
(pypardiso) too when they are installed.
Part 2, TET4 blocks of growing size:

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
    if method == "superlu-300":
        import scipy.sparse.linalg as spla
        nodes = np.linspace(0, n - 1, 100).astype(int); cols = (3 * nodes[:, None] + np.arange(3)).ravel()
        lu = spla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        X = lu.solve(fem.unit_columns(K.shape[0], cols))
    elif method == "inv":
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


SAMPLE_CHILD = textwrap.dedent("""
    import json, resource, sys, time
    import numpy as np, scipy.sparse as sp, scipy.sparse.linalg as spla
    from brachyprep.pipeline.adapters.sparsesolve import inverse_columns
    folder, method, which = sys.argv[1:4]
    K = sp.load_npz(folder + "/K.npz").tocsc()
    meta = json.load(open(folder + "/meta.json"))
    nodes = np.array(meta["nodes"]) if which == "needle" else np.arange(meta["corners"])
    dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
    n = K.shape[0]
    E = np.zeros((n, len(dofs))); E[dofs, np.arange(len(dofs))] = 1.0
    t0 = time.perf_counter()
    if method == "panel":
        X, f = inverse_columns(K, dofs); t1 = t0; nnz = f.nnz_L
    elif method == "superlu":
        lu = spla.splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        t1 = time.perf_counter(); X = lu.solve(E); nnz = lu.L.nnz
    elif method == "cholmod":
        from sksparse_minimal import SparseCholesky
        c = SparseCholesky(K); t1 = time.perf_counter(); X = c.solve_A(E); nnz = ""
    else:
        import pypardiso
        s = pypardiso.PyPardisoSolver(mtype=2); Ku = sp.triu(K, format="csr")
        s.factorize(Ku); t1 = time.perf_counter(); X = s.solve(Ku, E); nnz = ""
    t = time.perf_counter() - t0
    res = float(np.linalg.norm(K @ X - E) / np.sqrt(len(dofs)))
    print(json.dumps({"seconds": t, "solve_seconds": (time.perf_counter() - t1) if method != "panel" else "",
                      "residual": res, "nnz_L": nnz, "columns": len(dofs), "dofs": n,
                      "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
""")


BUILD_CHILD = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import scipy.sparse as sp
    from brachyprep.pipeline.engine.build import build
    from brachyprep.samples.generate import sample_dir
    tmp = Path(sys.argv[1])
    r = build(sample_dir(), outdir=tmp / "out", cache_dir=tmp / "cache")
    k = r.artifacts["kinv"]
    sp.save_npz(tmp / "K.npz", k.K.tocsc())
    meta = {"nodes": k.nodes.tolist(), "corners": len(r.artifacts["renumber"].points)}
    (tmp / "meta.json").write_text(json.dumps(meta))
    print(f"kinv stage in that build: {r.records['kinv'].seconds:.2f} s ({k.checks['method']})")
""")


def sample_rows() -> tuple[list, str]:
    """The sample's K at the default scene: each solver on the needle mode's and on all corner columns."""
    import importlib.util
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        # the build runs in its own process too: Linux keeps a parent's peak RSS across fork + exec
        cmd = [sys.executable, "-c", BUILD_CHILD, tmp]
        stage = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()[-1]
        methods = [
            ("panel", "wanted dofs last + panel back substitution (the stage)"),
            ("superlu", "SuperLU solve, column at a time (until 0.2.0)"),
        ]
        if importlib.util.find_spec("sksparse_minimal") is not None:
            methods.append(("cholmod", "sksparse-minimal (CHOLMOD, its wheel's reference BLAS)"))
        if importlib.util.find_spec("pypardiso") is not None:
            methods.append(("pardiso", "pypardiso (MKL PARDISO, SPD)"))
        rows = []
        for which in ("needle", "corners"):
            for m, label in methods:
                cmd = [sys.executable, "-c", SAMPLE_CHILD, tmp, m, which]
                out = json.loads(
                    subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()[-1]
                )
                rows.append(
                    [
                        which,
                        label,
                        out["dofs"],
                        out["columns"],
                        out["seconds"],
                        out["solve_seconds"],
                        out["nnz_L"],
                        out["peak_mb"],
                        out["residual"],
                    ]
                )
    return rows, stage


def run(n: int, method: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(n), method], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="600,2000,5000")
    ap.add_argument("--skip-inv-above", type=int, default=10**9)
    ap.add_argument("--skip-sparse-all-above", type=int, default=3000)
    ap.add_argument("--no-sample", action="store_true", help="skip part 1 (the sample's own K)")
    args = ap.parse_args(argv)
    print(machine_info())
    if not args.no_sample:
        srows, stage = sample_rows()
        print("the sample's K (10-node, default scene):")
        print(
            table(
                [
                    "columns of",
                    "method",
                    "dofs",
                    "columns",
                    "time s",
                    "of it solves s",
                    "nnz(L)",
                    "peak RSS MB",
                    "residual",
                ],
                srows,
            )
        )
        print(stage)
        print()
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        results = {m: run(n, m) for m in ("needle", "superlu-300", "full")}
        results["sparse-all"] = run(n, "sparse-all") if n <= args.skip_sparse_all_above else None
        results["inv"] = run(n, "inv") if n <= args.skip_inv_above else None
        base = results["inv"]["seconds"] if results["inv"] else None
        for m, label in (
            ("needle", "wanted dofs last + panels, 300 columns (needle mode)"),
            ("superlu-300", "SuperLU solve, 300 columns (needle mode until 0.2.0)"),
            ("full", "dense Cholesky + potri (full mode)"),
            ("sparse-all", "all 3n columns by the needle mode's solver"),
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
