"""SuperLU adapter: selected columns of K^-1 for a symmetric positive definite K, fast.

The ``kinv`` stage needs K^-1 at a few hundred to a few thousand unit right-hand sides (the candidate
contact dofs) over a 10-node system of ~15,000 dofs.  scipy's ``SuperLU.solve`` does them one column
at a time and without the vendor BLAS, which was three quarters of the stage on the sample.  The
packages that solve many right-hand sides with BLAS-3 do not install from wheels with a fast BLAS
(scikit-sparse builds against a system SuiteSparse; the sksparse-minimal wheel's CHOLMOD carries the
reference BLAS) or were slower than this module in the same run (pypardiso, with its 230 MB MKL
wheel).  So this module keeps SuperLU for the factorisation and writes the one step it lacks, the
supernodal substitutions over all right-hand sides at once.  Measurements: ``benchmarks/results_kinv.md``
(``benchmarks/bench_kinv.py``).

How (P K P^T = L D L^T, L unit lower triangular):

1. **Order the wanted dofs last.**  A fill-reducing order (SuperLU's multiple minimum degree, computed
   on the node graph, which is 9x smaller than the dof graph) of the other dofs, then the wanted ones
   (in that order too).  The unit right-hand sides are then zero above the trailing block, so the
   forward substitution L y = P e runs over the trailing m rows only, not n rows per column.
2. **Factorise** P K P^T with SuperLU in its natural order and diagonal pivots; for a symmetric K
   its U is D L^T, so L and D are all that is kept.
3. **Substitute in panels.**  L's columns are grouped into supernodes (consecutive columns with the
   same structure below their diagonal), each a dense panel; L y = P e (trailing panels, first to
   last) and L^T x = D^-1 y (every panel, last first) run as two matrix products per panel over all
   m right-hand sides (a narrow panel's unit lower triangle is inverted once, a wide one's is solved
   with BLAS trsm; the caller checks the residual ||K X - E||).

The result is exact to rounding, like SuperLU's own solve; what changes is the fill (the constrained
order adds about an eighth to L on the sample, nnz(L) in the bench) and the time.  Memory: the dense
panels hold L once more (about 1.3x its nonzeros), beside the (n, m) result.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg.blas import dtrsm as _dtrsm

from brachyprep.runtime.errors import FemError

__all__ = ["SymmetricFactor", "inverse_columns", "node_order"]

log = logging.getLogger(__name__)

#: Panels up to this many columns hold the inverse of their unit triangle (one matrix product per
#: substitution); wider ones keep the triangle and are solved (BLAS trsm), which keeps the digits.
_INVERT_UP_TO = 32

#: SuperLU options for a symmetric positive definite matrix: a symmetric ordering, diagonal pivots.
_SYMMETRIC = {"diag_pivot_thresh": 0.0, "options": {"SymmetricMode": True}}


def node_order(K: sp.spmatrix, dofs_per_node: int = 3) -> np.ndarray:
    """(n_nodes,) a fill-reducing elimination order of K's nodes (multiple minimum degree on A + A^T).

    K : (3n, 3n) sparse, dofs numbered 3i + d.  The order is computed on the node graph (a node
    couples to another when any of their dofs do) by factorising a scalar SPD matrix of that pattern
    (a graph Laplacian plus the identity) with SuperLU, which is cheap beside K's own factorisation.
    """
    K = sp.csr_matrix(K)
    n = K.shape[0] // dofs_per_node
    coo = K.tocoo()
    G = sp.csr_matrix((np.ones(len(coo.row)), (coo.row // dofs_per_node, coo.col // dofs_per_node)), shape=(n, n))
    G.data[:] = -1.0
    G.setdiag(0.0)
    G.eliminate_zeros()
    degree = -np.asarray(G.sum(axis=1)).ravel()
    A = (G + sp.diags(degree + 1.0)).tocsc()
    lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", **_SYMMETRIC)
    return np.argsort(lu.perm_c)


@dataclass
class SymmetricFactor:
    """P K P^T = L D L^T of an SPD K, from SuperLU; ``solve`` applies K^-1 (for condition estimates)."""

    lu: spla.SuperLU
    perm: np.ndarray  #: (n,) row i of P K P^T is row perm[i] of K

    def solve(self, b: np.ndarray) -> np.ndarray:
        """K^-1 b for b of shape (n,) or (n, k)."""
        x = np.empty_like(b, dtype=float)
        x[self.perm] = self.lu.solve(np.ascontiguousarray(b[self.perm], dtype=float))
        return x


def _panels(L: sp.csc_matrix, split: int = 0) -> list[tuple[int, int, np.ndarray, np.ndarray | None, np.ndarray]]:
    """L's supernodes as dense panels (first column, end column, rows below, the diagonal block for
    :func:`_diagonal_solve`, below-diagonal part^T), none straddling column ``split``.
    L : (n, n) CSC, unit lower triangular, sorted indices."""
    n = L.shape[0]
    ip, ix = L.indptr, L.indices
    cnt = np.diff(ip)
    last = ix[ip[1:] - 1]
    j = np.arange(n - 1)
    has_below = cnt[j] > 1
    below_first = np.where(has_below, ix[np.minimum(ip[j] + 1, len(ix) - 1)], -1)
    # column j+1 continues j's supernode: its structure is j's minus row j (same count less one,
    # j's first row below the diagonal is j+1, same last row; the structures are nested, so equal)
    cont = has_below & (cnt[j + 1] == cnt[j] - 1) & (below_first == j + 1) & (last[j] == last[j + 1])
    if 0 < split < n:
        cont[split - 1] = False
    starts = np.append(np.flatnonzero(np.concatenate([[True], ~cont])), n)
    panels = []
    for f, e in zip(starts[:-1], starts[1:], strict=True):
        rows = ix[ip[f] : ip[f + 1]]
        w = e - f
        D = np.zeros((len(rows), w))
        D[np.searchsorted(rows, ix[ip[f] : ip[e]]), np.repeat(np.arange(w), cnt[f:e])] = L.data[ip[f] : ip[e]]
        if w > _INVERT_UP_TO:
            # a wide panel (a separator) keeps its triangle for triangular solves: an explicit inverse of a
            # large block loses digits on stiff inclusions (tests/test_kinv.py's 1e4 inclusion, all columns:
            # residual 1.1e-10 inverted, 6.2e-11 solved)
            diag = np.asfortranarray(D[:w])
        elif w > 1:
            inv = sla.solve_triangular(D[:w], np.eye(w), lower=True, unit_diagonal=True, check_finite=False)
            diag = np.ascontiguousarray(inv.T)
        else:
            diag = None
        panels.append((int(f), int(e), rows[w:], diag, np.ascontiguousarray(D[w:].T)))
    return panels


def _diagonal_solve(Y: np.ndarray, f: int, e: int, diag: np.ndarray | None, transpose: bool) -> None:
    """Y[f:e] := T^-1 Y[f:e] (T^-T if ``transpose``), T the panel's unit lower triangle, in place."""
    if diag is None:
        return
    if e - f > _INVERT_UP_TO:
        # Y[f:e] is C-ordered (w, m), i.e. a Fortran (m, w) matrix B = Y[f:e]^T: solve B := B T^-T (or B T^-1)
        B = Y[f:e].T
        out = _dtrsm(1.0, diag, B, side=1, lower=1, trans_a=0 if transpose else 1, diag=1, overwrite_b=1)
        if out is not B:
            Y[f:e] = out.T
    else:  # diag holds T^-1 transposed
        Y[f:e] = (diag if transpose else diag.T) @ Y[f:e]


def inverse_columns(
    K: sp.spmatrix, dofs: np.ndarray, order: np.ndarray | None = None, dofs_per_node: int = 3
) -> tuple[np.ndarray, SymmetricFactor]:
    """(n, m) columns ``dofs`` of K^-1, and the factor.

    K : (n, n) sparse, symmetric positive definite (Dirichlet rows and columns as identity), dofs
    numbered ``dofs_per_node * node + d``.  dofs : (m,) distinct int.  order : optional (n_nodes,)
    fill-reducing node order (default :func:`node_order`).  Raises FemError if K is not positive
    definite (a zero or negative pivot).
    """
    K = sp.csc_matrix(K)
    n = K.shape[0]
    dofs = np.asarray(dofs, dtype=np.int64)
    m = len(dofs)
    if len(np.unique(dofs)) != m:
        raise ValueError("inverse_columns: the wanted dofs must be distinct")
    if order is None:
        order = node_order(K, dofs_per_node)
    dof_order = (dofs_per_node * order[:, None] + np.arange(dofs_per_node)).ravel()
    wanted = np.zeros(n, dtype=bool)
    wanted[dofs] = True
    # the wanted dofs last, in the fill-reducing order too (so their own block fills in only as it must)
    perm = np.concatenate([dof_order[~wanted[dof_order]], dof_order[wanted[dof_order]]])
    a = n - m
    position = np.empty(n, dtype=np.int64)
    position[perm] = np.arange(n)
    column = position[dofs] - a  # dofs[i]'s row in the trailing block
    Kp = K[perm][:, perm].tocsc()
    try:
        lu = spla.splu(Kp, permc_spec="NATURAL", **_SYMMETRIC)
    except RuntimeError as e:  # SuperLU: "Factor is exactly singular"
        raise FemError(f"K is singular: {e}", hint="check fixed nodes and materials") from e
    factor = SymmetricFactor(lu, perm)
    if not (np.array_equal(lu.perm_r, np.arange(n)) and np.array_equal(lu.perm_c, np.arange(n))):
        # SuperLU left the diagonal (not expected for an SPD K): its own solve is still exact
        log.debug("inverse_columns: SuperLU pivoted off the diagonal; solving column by column")
        E = np.zeros((n, m))
        E[dofs, np.arange(m)] = 1.0
        return factor.solve(E), factor
    d = lu.U.diagonal()
    if not np.all(d > 0):
        raise FemError(
            f"K is not positive definite (pivot {d.min():.3g} at dof {perm[np.argmin(d)]})",
            hint="check fixed nodes and materials",
        )
    L = lu.L.tocsc()
    L.sort_indices()
    panels = _panels(L, split=a)
    del L
    Y = np.zeros((n, m))
    Y[a + column, np.arange(m)] = 1.0  # P e, column i for dofs[i]
    # forward, L y = P e: the right-hand sides are zero above row a, so only the trailing panels act
    for f, e, rows, diag, below_t in panels:
        if f < a:
            continue
        _diagonal_solve(Y, f, e, diag, transpose=False)
        if len(rows):
            Y[rows] -= below_t.T @ Y[f:e]
    Y /= d[:, None]
    # backward, L^T x = D^-1 y, over every panel
    for f, e, rows, diag, below_t in reversed(panels):
        if len(rows):
            Y[f:e] -= below_t @ Y[rows]
        _diagonal_solve(Y, f, e, diag, transpose=True)
    X = np.empty((n, m))
    X[perm] = Y
    return X, factor
