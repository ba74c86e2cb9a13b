"""The condensed working system and its low-rank boundary-condition switch (thesis 2.2-2.3, App. B)."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.runtime.fem import node_dofs
from brachyprep.runtime.working import WorkingSystem, sweep, working_matrix
from brachyprep.samples.generate import sample_dir


@pytest.fixture(scope="module")
def compliance(sample_build):
    """C = (K^-1)_11 of 12 sample nodes along the needle path of template hole D4 (real K^-1, mm/N)."""
    r = sample_build
    k, m = r.artifacts["kinv"], r.artifacts["renumber"]
    from brachyprep.pipeline.engine.scene import load_scene
    from brachyprep.pipeline.geometry.template import place_template

    grid = place_template(load_scene(sample_dir() / "scene.toml").get("template"), r.artifacts["extract"])
    xy = grid.hole_xy("D4")
    d = np.linalg.norm(m.points[k.nodes, :2] - xy, axis=1)
    pick = np.argsort(d)[:12]  # positions in the block
    C = k.block[node_dofs(k.nodes[pick])][:, node_dofs(pick)]
    return 0.5 * (C + C.T)


def _rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_all_stuck_is_the_condensed_stiffness_and_zero_load_gives_zero(compliance):
    C = compliance
    w = WorkingSystem(C)
    assert _rel(w.KW, np.linalg.inv(C)) < 1e-12
    np.linalg.cholesky(0.5 * (w.KW + w.KW.T))  # symmetric positive definite
    assert np.array_equal(w.solve(np.zeros(len(C))), np.zeros(len(C)))


def test_one_switch_equals_a_fresh_solve_and_switching_back_restores(compliance):
    w = WorkingSystem(compliance)
    before = w.KW.copy()
    w.switch(4)
    assert _rel(w.KW, w.fresh()) < 1e-12
    M = before.copy()
    sweep(M, 4)
    sweep(M, 4)
    assert _rel(M, before) < 1e-12


def test_the_mixed_solution_satisfies_u_equals_C_f(compliance):
    """With arbitrary states, x = KW y gives the missing halves of (u, f) with u = C f."""
    C = compliance
    rng = np.random.default_rng(3)
    F = rng.random(len(C)) < 0.4
    w = WorkingSystem(C)
    for i in np.nonzero(F)[0]:
        w.switch(int(i))
    assert np.array_equal(w.force_known, F)
    y = rng.normal(size=len(C))  # u (mm) where stuck, f (N) where slipping
    x = w.solve(y)
    u = np.where(F, x, y)
    f = np.where(F, y, x)
    assert np.linalg.norm(C @ f - u) / np.linalg.norm(u) < 1e-10


def test_ten_thousand_switches_stay_equal_to_a_fresh_solve(compliance):
    C = compliance
    rng = np.random.default_rng(7)
    w = WorkingSystem(C)
    for i in rng.integers(0, len(C), 10_000):
        w.switch(int(i))
    assert w.switches == 10_000
    assert _rel(w.KW, working_matrix(C, w.force_known)) < 1e-9
    # the thesis's worst case: every dof back to stuck at once (needle stops) returns C^-1
    for i in np.nonzero(w.force_known)[0]:
        w.switch(int(i))
    assert _rel(w.KW, np.linalg.inv(C)) < 1e-9


def test_rotating_the_whole_scene_rotates_the_results():
    """A rotated mesh (re-assembled, re-solved) with rotated local frames gives the same local
    answers and rotated scene-frame ones: FEM, K^-1 columns and local frames agree."""
    from scipy.spatial.transform import Rotation
    from test_kinv import block_mesh

    from brachyprep.pipeline.stages.kinv import solve_columns
    from brachyprep.runtime import fem

    pts, tets = block_mesh(nx=4, ny=4, nz=6, jitter=0.3)
    fixed = np.nonzero(pts[:, 2] == 0)[0]
    nodes = np.array([20, 41, 60, 77])
    Q = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    frames = Rotation.from_euler("z", [[0], [15], [30], [45]], degrees=True).as_matrix()  # local axes per node
    rng = np.random.default_rng(5)
    F = rng.random(12) < 0.5
    y = rng.normal(size=12)
    out = []
    for P, R in ((pts, frames), (pts @ Q.T, Q @ frames)):
        K = fem.apply_dirichlet(
            fem.assemble_stiffness(P, tets, np.full(len(tets), 0.06), np.full(len(tets), 0.45)), fixed
        )
        X, _ = solve_columns(K, nodes)
        C = X[node_dofs(nodes)]
        w = WorkingSystem.in_frames(0.5 * (C + C.T), R)
        for i in np.nonzero(F)[0]:
            w.switch(int(i))
        x = w.solve(y)
        u_local = np.where(F, x, y).reshape(-1, 3)
        out.append((x, np.einsum("jab,jb->ja", R, u_local)))  # displacements back in the scene frame
    (x0, u0), (x1, u1) = out
    assert np.abs(x1 - x0).max() < 1e-9 * np.abs(x0).max()  # same local answers
    assert np.abs(u1 - u0 @ Q.T).max() < 1e-9 * np.abs(u0).max()  # scene-frame results rotate with the scene
