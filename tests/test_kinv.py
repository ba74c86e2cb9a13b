"""FEM assembly (App. A) and stage kinv: accuracy, constraints, hard cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from brachyprep.pipeline.stages.kinv import _components_without_fixed, dense_inverse, solve_columns
from brachyprep.pipeline.stages.renumber import TetMesh, node_elements, right_handed
from brachyprep.runtime import fem
from brachyprep.samples.generate import sample_dir

CORNER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)


def block_mesh(nx=5, ny=5, nz=9, h=2.0, jitter=0.0, seed=0):
    """A box of (nx-1)(ny-1)(nz-1) cubes, 6 Kuhn tets each; interior nodes jittered by up to ``jitter`` mm."""
    g = np.stack(np.meshgrid(np.arange(nx) * h, np.arange(ny) * h, np.arange(nz) * h, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)
    tets = []
    e = np.eye(3, dtype=int)
    import itertools

    for i, j, k in itertools.product(range(nx - 1), range(ny - 1), range(nz - 1)):
        base = np.array([i, j, k])
        for perm in itertools.permutations(range(3)):
            c0 = base
            c1 = c0 + e[perm[0]]
            c2 = c1 + e[perm[1]]
            c3 = base + 1
            tets.append([idx[tuple(c)] for c in (c0, c1, c2, c3)])
    if jitter:
        inner = np.all((g > 0) & (g < g.max(axis=0)), axis=1)
        g[inner] += np.random.default_rng(seed).uniform(-jitter, jitter, (inner.sum(), 3))
    tets, _ = right_handed(g, np.array(tets, np.int64))
    return g, tets


def test_single_tet_stiffness_is_symmetric_rank_6_with_rigid_null_space():
    K = fem.assemble_stiffness(CORNER, np.array([[0, 1, 2, 3]]), np.array([1.0]), np.array([0.3])).toarray()
    assert np.allclose(K, K.T) and np.linalg.matrix_rank(K) == 6
    for u in (np.tile([1.0, 0, 0], 4), np.cross([0, 0, 1.0], CORNER).ravel(), np.cross([1.0, 0, 0], CORNER).ravel()):
        assert np.abs(K @ u).max() < 1e-12


def test_patch_test_uniform_strain_has_no_interior_force():
    pts, tets = block_mesh(jitter=0.4)
    eps = np.array([[1e-3, 2e-4, 0], [2e-4, -5e-4, 1e-4], [0, 1e-4, 3e-4]])
    u = (pts @ eps.T).ravel()
    K = fem.assemble_stiffness(pts, tets, np.full(len(tets), 0.06), np.full(len(tets), 0.45))
    f = (K @ u).reshape(-1, 3)
    inner = np.all((pts > 1e-9) & (pts < pts.max(axis=0) - 1e-9), axis=1)
    assert np.abs(f[inner]).max() < 1e-12 * np.abs(f).max() * 1e3


def test_uniaxial_bar_matches_hooke():
    pts, tets = block_mesh(nx=3, ny=3, nz=11, h=2.0)
    E, L, A = 0.06, pts[:, 2].max(), (pts[:, 0].max() * pts[:, 1].max())
    K = fem.assemble_stiffness(pts, tets, np.full(len(tets), E), np.zeros(len(tets)))  # nu = 0: no lateral coupling
    bottom = np.nonzero(pts[:, 2] == 0)[0]
    K = fem.apply_dirichlet(K, bottom)
    top = np.nonzero(pts[:, 2] == L)[0]
    F = 0.01  # N, total, shared by the top face's nodes as a consistent load of a uniform traction
    f = np.zeros(K.shape[0])
    on_top = np.isin(tets, top)
    faces = [t[on_top[i]] for i, t in enumerate(tets) if on_top[i].sum() == 3]  # the mesh's own top triangles

    def area(t):
        return 0.5 * np.linalg.norm(np.cross(pts[t[1]] - pts[t[0]], pts[t[2]] - pts[t[0]]))

    assert sum(area(t) for t in faces) == pytest.approx(A)
    for t in faces:  # a uniform traction F / A, lumped consistently (a third of each triangle per node)
        a = area(t)
        for v in t:
            f[3 * v + 2] += F / A * a / 3
    X, _ = solve_columns(K, np.arange(len(pts)))
    u = X @ f
    assert u[3 * top + 2] == pytest.approx(np.full(len(top), F * L / (E * A)), rel=1e-9)


def _mesh(pts, tets, region, fixed, names=("box", "prostate")):
    return TetMesh(
        points=pts,
        tets=tets,
        region=region,
        region_names=names,
        region_materials=names,
        fixed=fixed,
        interfaces=(),
        box=np.stack([pts.min(0), pts.max(0)]),
        node_elements=node_elements(len(pts), tets),
        perm=np.arange(len(pts)),
        flipped=0,
        bandwidth_before=0,
        bandwidth_after=0,
        conformity={},
    )


def test_a_floating_region_is_named():
    pts, tets = block_mesh(nx=3, ny=3, nz=3)
    pts2 = np.vstack([pts, pts + [20.0, 0, 0]])
    tets2 = np.vstack([tets, tets + len(pts)])
    region = np.r_[np.zeros(len(tets), np.int32), np.ones(len(tets), np.int32)]
    m = _mesh(pts2, tets2, region, fixed=np.nonzero(pts[:, 2] == 0)[0])
    assert _components_without_fixed(m) == ["prostate"]


def test_too_few_constraints_are_an_error_naming_the_region():
    from brachyprep.pipeline.stages.kinv import KinvConfig, kinv
    from brachyprep.runtime.errors import FemError

    pts, tets = block_mesh(nx=3, ny=3, nz=3)
    bottom = np.nonzero(pts[:, 2] == 0)[0]
    # one block held at its base: fine; fixed at 1 node or along a line (2 collinear nodes): rotations stay free
    assert _components_without_fixed(_mesh(pts, tets, np.zeros(len(tets), np.int32), fixed=bottom)) == []
    line = np.nonzero((pts[:, 2] == 0) & (pts[:, 1] == 0))[0]
    assert len(line) == 3
    for fixed in (bottom[:1], line):
        assert _components_without_fixed(_mesh(pts, tets, np.zeros(len(tets), np.int32), fixed=fixed)) == ["box"]
    # a second block hanging on the first by one corner node is a mechanism
    corner = int(np.argmax(pts.sum(axis=1)))
    pts2 = np.vstack([pts, pts + pts[corner]])
    tets2 = np.vstack([tets, tets + len(pts)])
    tets2[tets2 == len(pts)] = corner  # glue the second block's origin node onto the first block's far corner
    region = np.r_[np.zeros(len(tets), np.int32), np.ones(len(tets), np.int32)]
    m = _mesh(pts2, tets2, region, fixed=bottom)
    assert _components_without_fixed(m) == ["prostate"]
    with pytest.raises(FemError, match="prostate are not held: fewer than 6 independent constraints"):
        kinv(m, None, KinvConfig(materials=(("box", 0.06, 0.45), ("prostate", 0.06, 0.45)), mode="full"))


@pytest.mark.parametrize("nu", [0.45, 0.49, 0.499, 0.4999])
def test_nearly_incompressible_materials_stay_accurate(nu):
    pts, tets = block_mesh(jitter=0.3)
    K = fem.apply_dirichlet(
        fem.assemble_stiffness(pts, tets, np.full(len(tets), 0.06), np.full(len(tets), nu)),
        np.nonzero(pts[:, 2] == 0)[0],
    )
    nodes = np.arange(0, len(pts), 7)
    X, _ = solve_columns(K, nodes)
    cols = (3 * nodes[:, None] + np.arange(3)).ravel()
    E = np.zeros_like(X)
    E[cols, np.arange(len(cols))] = 1
    assert np.linalg.norm(K @ X - E) / np.linalg.norm(E) < 1e-10
    assert np.linalg.norm(X[cols] - X[cols].T) / np.linalg.norm(X[cols]) < 1e-10


@pytest.mark.parametrize("ratio", [1e4, 1e6])
def test_stiff_inclusion(ratio):
    pts, tets = block_mesh(jitter=0.3)
    cen = pts[tets].mean(axis=1)
    Evals = np.where(np.linalg.norm(cen - cen.mean(0), axis=1) < 2.5, 0.06 * ratio, 0.06)  # stiffness ratio
    assert 20 < np.sum(Evals > 1) < len(tets) / 2
    K = fem.apply_dirichlet(
        fem.assemble_stiffness(pts, tets, Evals, np.full(len(tets), 0.45)), np.nonzero(pts[:, 2] == 0)[0]
    )
    X, _ = solve_columns(K, np.arange(len(pts)))
    R = K @ X - np.eye(K.shape[0])
    relative = np.linalg.norm(R) / np.sqrt(K.shape[0])
    # The residual grows with the conditioning; the backward error does not: the solve is as good as
    # float64 allows, and the residual stays within its bound, condition number x backward error.
    backward = np.linalg.norm(R) / (np.linalg.norm(K.toarray()) * np.linalg.norm(X))
    cond = np.linalg.cond(K.toarray())
    assert backward < 1e-15
    assert relative <= cond * backward * 10
    if ratio <= 1e4:
        assert relative < 1e-10  # the kinv stage's threshold (tol.kinv_residual); above it the stage warns
    else:
        assert cond > 1e8 and relative > 1e-10  # 1e6: measured 5e-9, which the stage reports as a warning


@pytest.mark.parametrize("angle", [5.0, 2.0])
def test_an_element_with_a_small_dihedral_angle(angle):
    from brachyprep.pipeline.geometry.quality import metrics

    base = np.array([[0, 0, 0], [2, 0, 0], [1, np.sqrt(3), 0]], float)  # equilateral: three small-angle edges
    c = base.mean(axis=0)
    h = (c[1] - 0.0) * np.tan(np.radians(angle))  # apex height giving that angle at the edge y = 0
    pts = np.vstack([base, [c[0], c[1], h], [c[0], c[1], -1.6]])
    tets, _ = right_handed(pts, np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))
    d = metrics(pts, tets)["min_dihedral"]
    assert d[0] == pytest.approx(angle, abs=0.05)
    K = fem.apply_dirichlet(fem.assemble_stiffness(pts, tets, np.full(2, 0.06), np.full(2, 0.45)), np.array([0, 1, 2]))
    X, _ = solve_columns(K, np.array([3, 4]))
    E = np.zeros_like(X)
    E[[9, 10, 11, 12, 13, 14], np.arange(6)] = 1
    assert np.all(np.isfinite(X)) and np.linalg.norm(K @ X - E) / np.linalg.norm(E) < 1e-10


def test_dense_full_inverse_matches_sparse_columns_and_is_symmetric():
    pts, tets = block_mesh(jitter=0.3)
    K = fem.apply_dirichlet(
        fem.assemble_stiffness(pts, tets, np.full(len(tets), 0.06), np.full(len(tets), 0.45)),
        np.nonzero(pts[:, 2] == 0)[0],
    )
    X = dense_inverse(K)
    assert np.array_equal(X, X.T)
    assert np.linalg.norm(K @ X - np.eye(K.shape[0])) / np.sqrt(K.shape[0]) < 1e-10
    nodes = np.array([3, 40, 100])
    Xs, _ = solve_columns(K, nodes)  # the panel back substitution gives the dense inverse's columns
    assert np.abs(X[:, fem.node_dofs(nodes)] - Xs).max() < 1e-10 * np.abs(Xs).max()


def test_dense_inverse_single_thread_guard_and_non_positive_definite(caplog):
    import logging

    from brachyprep.runtime.errors import FemError

    pts, tets = block_mesh(nx=3, ny=3, nz=4)
    K = fem.apply_dirichlet(
        fem.assemble_stiffness(pts, tets, np.full(len(tets), 0.06), np.full(len(tets), 0.3)),
        np.nonzero(pts[:, 2] == 0)[0],
    )
    X1 = dense_inverse(K)
    with caplog.at_level(logging.INFO, logger="brachyprep.pipeline.stages.kinv"):
        X2 = dense_inverse(K, max_threaded_rows=10)  # force the one-thread route
    assert "one BLAS thread" in caplog.text
    assert np.abs(X2 - X1).max() < 1e-12 * np.abs(X1).max()
    with pytest.raises(FemError, match="not positive definite"):
        dense_inverse(
            fem.assemble_stiffness(pts, tets, np.full(len(tets), 0.06), np.full(len(tets), 0.3))
        )  # unconstrained


@pytest.fixture(scope="module")
def sample(sample_build):
    return sample_build


def test_sample_kinv_needle_mode(sample):
    k = sample.artifacts["kinv"]
    m = sample.artifacts["renumber"]
    assert k.mode == "needle" and k.block.shape == (3 * len(m.points), 3 * len(k.nodes))
    assert k.checks["residual"] <= 1e-10 and k.checks["symmetry_error"] <= 1e-10 and k.checks["positive_definite"]
    assert 1e3 < k.checks["condition_estimate"] < 1e12
    assert 50 < len(k.nodes) < len(m.points) / 2  # only what the needle can reach
    assert not np.isin(k.nodes, m.fixed).any()
    # fixed nodes do not move: their rows of K^-1 vanish for every load
    fixed_rows = (3 * m.fixed[:, None] + np.arange(3)).ravel()
    assert np.abs(k.block[fixed_rows]).max() == 0.0
    assert k.element == "tet10" and not any("Poisson's ratio" in w for w in k.warnings)  # no locking warning
    # the 10-node K covers the corners and one node per edge; the block keeps the corner rows
    n_edges = len(np.unique(np.sort(m.tets[:, fem.TET10_EDGES].reshape(-1, 2), axis=1), axis=0))
    assert k.K.shape == (3 * (len(m.points) + n_edges),) * 2 and k.tets10.shape == (len(m.tets), 10)


def test_float32_option_reports_its_error(sample):
    from brachyprep.pipeline.engine.scene import load_scene
    from brachyprep.pipeline.stages.kinv import configure, kinv

    cfg = configure(load_scene(sample_dir() / "scene.toml"))
    r32 = kinv(sample.artifacts["renumber"], sample.artifacts["template"], dataclasses.replace(cfg, dtype="float32"))
    assert r32.block.dtype == np.float32
    assert 1e-9 < r32.checks["float32_relative_error"] < 1e-6
    assert np.allclose(r32.block, sample.artifacts["kinv"].block, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("which", ["tet10", "tet4"])
def test_full_mode_on_the_sample_agrees_with_needle_mode(which, request):
    """All corner columns ("full") against the stored candidate columns ("needle"), for the default
    10-node K (sparse LU, corner rows) and for tet4 (dense Cholesky, whose exact 1-norm condition number
    bounds the needle mode's estimate from above: estimates are lower bounds)."""
    from brachyprep.pipeline.engine.scene import load_scene
    from brachyprep.pipeline.stages.kinv import configure, kinv

    built = request.getfixturevalue("sample_build" if which == "tet10" else "tet4_build")
    cfg = dataclasses.replace(configure(load_scene(sample_dir() / "scene.toml")), element=which)
    full = kinv(built.artifacts["renumber"], built.artifacts["template"], dataclasses.replace(cfg, mode="full"))
    needle = built.artifacts["kinv"]
    n = len(built.artifacts["renumber"].points)
    method = "dense Cholesky" if which == "tet4" else "sparse LU"
    assert full.block.shape == (3 * n, 3 * n) and full.checks["method"].startswith(method)
    assert full.checks["residual"] < 1e-10
    assert np.abs(full.block[:, fem.node_dofs(needle.nodes)] - needle.block).max() < 1e-9 * np.abs(needle.block).max()
    if which == "tet4":
        assert needle.checks["condition_estimate"] <= full.checks["condition_estimate"] * (1 + 1e-9)


@pytest.mark.slow
def test_needle_mode_on_a_10000_node_mesh_stays_small(tmp_path):
    """~10,000 nodes, the columns of the nodes within 3 mm of two needle paths: residual and peak memory."""
    import json
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import json, resource, sys
        import numpy as np
        sys.path.insert(0, sys.argv[1])
        from test_kinv import block_mesh
        from brachyprep.runtime import fem
        from brachyprep.pipeline.stages.kinv import solve_columns
        from brachyprep.pipeline.stages.renumber import rcm_order
        pts, tets = block_mesh(nx=22, ny=22, nz=22, h=2.0, jitter=0.3)
        perm = rcm_order(len(pts), tets); inv = np.argsort(perm); pts = pts[perm]; tets = inv[tets]
        K = fem.apply_dirichlet(fem.assemble_stiffness(pts, tets, np.full(len(tets), 0.06), np.full(len(tets), 0.45)),
                                np.nonzero(pts[:, 2] == 0)[0])
        paths = np.array([[14.0, 20.0], [28.0, 22.0]])
        d = np.min(np.linalg.norm(pts[:, None, :2] - paths[None], axis=2), axis=1)
        nodes = np.nonzero((d <= 3.0) & (pts[:, 2] > 0))[0]
        X, _ = solve_columns(K, nodes)
        cols = (3 * nodes[:, None] + np.arange(3)).ravel()
        E = np.zeros_like(X); E[cols, np.arange(len(cols))] = 1
        print(json.dumps({"nodes": len(pts), "columns": len(cols),
                          "residual": float(np.linalg.norm(K @ X - E) / np.linalg.norm(E)),
                          "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
    """)
    import pathlib

    here = str(pathlib.Path(__file__).resolve().parent)
    out = subprocess.run([sys.executable, "-c", code, here], capture_output=True, text=True, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["nodes"] == 22**3 and 300 < r["columns"] < 3000
    assert r["residual"] < 1e-10
    assert r["peak_mb"] < 4096  # measured 1.55 GB (10,648 nodes, 1,038 columns): well under the 24 GB machine
    print(r)
