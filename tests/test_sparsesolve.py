"""Columns of K^-1 by the wanted-dofs-last factorisation and the panel back substitution
(pipeline/adapters/sparsesolve.py), against scipy's own sparse solve on the same K."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from brachyprep.pipeline.adapters.sparsesolve import inverse_block, inverse_columns, node_order
from brachyprep.runtime import fem
from brachyprep.runtime.errors import FemError
from tests.test_kinv import block_mesh


def _stiffness(element: str, nu: float = 0.45, jitter: float = 0.3):
    pts, tets = block_mesh(nx=5, ny=4, nz=7, jitter=jitter, seed=3)
    fixed = np.nonzero(pts[:, 2] == 0)[0]
    E, n = np.full(len(tets), 0.06), np.full(len(tets), nu)
    if element == "tet10":
        p10, t10 = fem.quadratic_mesh(pts, tets)
        fixed10 = fem.quadratic_fixed(t10, fixed, np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64))
        return fem.apply_dirichlet(fem.assemble_stiffness_tet10(p10, t10, E, n), fixed10), len(pts)
    return fem.apply_dirichlet(fem.assemble_stiffness(pts, tets, E, n), fixed), len(pts)


@pytest.mark.parametrize("element", ["tet4", "tet10"])
def test_inverse_columns_match_scipy_spsolve(element):
    K, n_corner = _stiffness(element, nu=0.49)
    rng = np.random.default_rng(0)
    nodes = np.sort(rng.choice(np.arange(20, n_corner), size=17, replace=False))
    dofs = np.concatenate([fem.node_dofs(nodes), [5]])  # whole nodes and a lone dof, in any order
    rng.shuffle(dofs)
    X, factor = inverse_columns(K, dofs)
    E = np.zeros((K.shape[0], len(dofs)))
    E[dofs, np.arange(len(dofs))] = 1.0
    ref = spla.spsolve(K.tocsc(), E)
    assert np.abs(X - ref).max() < 1e-11 * np.abs(ref).max()
    assert np.linalg.norm(K @ X - E) / np.sqrt(len(dofs)) < 1e-12 * spla.norm(K, 1)
    # the factor's solve is K^-1 too (condition estimates use it)
    b = rng.standard_normal(K.shape[0])
    assert np.abs(K @ factor.solve(b) - b).max() < 1e-10 * np.abs(b).max()
    # the trailing block is the wanted dofs
    assert np.array_equal(np.sort(factor.perm[-len(dofs) :]), np.sort(dofs))


def test_rows_in_slabs_equal_the_whole_and_the_probes_estimate_the_residual():
    K, n_corner = _stiffness("tet10", nu=0.49)
    n = K.shape[0]
    rng = np.random.default_rng(1)
    dofs = fem.node_dofs(np.sort(rng.choice(np.arange(n_corner), size=40, replace=False)))
    X, _ = inverse_columns(K, dofs)
    rows = np.arange(3 * n_corner)  # the corner rows, as the kinv stage keeps
    # 7 columns a slab: 18 slabs, each its own forward and back substitution
    slabbed = inverse_block(K, dofs, rows, work_bytes=8 * n * 7, probes=8)
    assert slabbed.X.shape == (len(rows), len(dofs))
    assert np.abs(slabbed.X - X[rows]).max() <= 1e-14 * np.abs(X).max()
    E = np.zeros((n, len(dofs)))
    E[dofs, np.arange(len(dofs))] = 1.0
    exact = np.linalg.norm(K @ X - E) / np.sqrt(len(dofs))  # root mean square over the columns
    assert 0.3 * exact < slabbed.residual < 3.0 * exact
    # one wrong column among 120 shows in the estimate (not in a sample that skipped it)
    X_bad = X.copy()
    X_bad[:, 17] *= 1.0 + 1e-6
    Z = np.random.default_rng(0).standard_normal((len(dofs), 8))
    bad = np.linalg.norm(K @ (X_bad @ Z) - E @ Z) / np.sqrt(8 * len(dofs))
    assert bad > 1e3 * exact
    assert np.isnan(inverse_block(K, dofs, rows, probes=0).residual)


def test_node_order_is_a_permutation_and_cuts_fill_against_the_natural_order():
    K, _ = _stiffness("tet10", jitter=0.0)
    order = node_order(K)
    assert np.array_equal(np.sort(order), np.arange(K.shape[0] // 3))
    dof_order = fem.node_dofs(order)
    Kp = K.tocsc()[dof_order][:, dof_order].tocsc()
    opts = {"diag_pivot_thresh": 0.0, "options": {"SymmetricMode": True}}
    ordered = spla.splu(Kp, permc_spec="NATURAL", **opts).L.nnz
    natural = spla.splu(K.tocsc(), permc_spec="NATURAL", **opts).L.nnz
    assert ordered < 0.7 * natural


def test_indefinite_and_off_diagonal_pivots():
    with pytest.raises(ValueError, match="distinct"):
        inverse_columns(sp.identity(6, format="csc"), np.array([1, 1]))
    # an indefinite K is refused, naming the pivot
    K = sp.csc_matrix(np.diag([2.0, -1.0, 3.0]))
    with pytest.raises(FemError, match="not positive definite"):
        inverse_columns(K, np.array([0]), dofs_per_node=1)
    # a zero diagonal makes SuperLU pivot off the diagonal: the columns are still exact (its own solve)
    K = sp.csc_matrix(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0]]))
    X, _ = inverse_columns(K, np.array([0, 2]), dofs_per_node=1)
    assert np.allclose(X, np.linalg.inv(K.toarray())[:, [0, 2]])
