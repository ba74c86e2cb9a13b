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

4. **A slab at a time, wanted rows only.**  The right-hand sides go through steps 1 and 3
   ``tol.kinv_work_bytes`` of (n, k) at a time, and only the wanted rows are kept (the kinv stage's
   corner rows: an eighth of a 10-node system's), with the residual estimated on the way from random
   combinations of all the columns.  SuperLU's L and U are freed once the panels hold L.

The result is exact to rounding, like SuperLU's own solve; what changes is the fill (the constrained
order adds about an eighth to L on the sample, nnz(L) in the bench) and the time.  Memory: SuperLU's
factor while it is converted (scipy builds L and U as CSC together), then the panels (L once more,
about 1.3x its nonzeros), one slab and the kept rows.  On a CT-sized 10-node system (87,177 dofs, 2,499
columns, nnz(L) 74 M) the stage's peak went from 7.6 to 3.5 GB this way.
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
from brachyprep.runtime.tolerances import tol

__all__ = ["InverseBlock", "SymmetricFactor", "inverse_block", "inverse_columns", "node_order"]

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
    """P K P^T = L D L^T of an SPD K; ``solve`` applies K^-1 (for condition estimates).

    Holds L as its dense panels (:func:`_panels`), so SuperLU's own copies of L and U (the larger part of
    the stage's memory on a CT-sized patient) are freed once the panels are made.  ``lu`` is kept only
    when SuperLU pivoted off the diagonal (not expected for an SPD K), and then ``solve`` is its solve.
    """

    perm: np.ndarray  #: (n,) row i of P K P^T is row perm[i] of K
    panels: list | None  #: L's supernodes (see :func:`_panels`); None with ``lu``
    d: np.ndarray | None  #: (n,) D's diagonal; None with ``lu``
    nnz_L: int  #: nonzeros of L (SuperLU's count: L's and the unit diagonal)
    lu: spla.SuperLU | None = None

    def solve(self, b: np.ndarray) -> np.ndarray:
        """K^-1 b for b of shape (n,) or (n, k)."""
        x = np.empty_like(b, dtype=float)
        y = np.ascontiguousarray(b[self.perm], dtype=float)
        if self.lu is not None:
            x[self.perm] = self.lu.solve(y)
            return x
        assert self.panels is not None and self.d is not None
        Y = y.reshape(len(y), -1)
        _forward(self.panels, Y, 0)
        Y /= self.d[:, None]
        _backward(self.panels, Y)
        x[self.perm] = Y.reshape(y.shape)
        return x


def _panels(L: sp.csc_matrix, split: int = 0) -> list[tuple[int, int, np.ndarray, np.ndarray | None, np.ndarray]]:
    """L's supernodes as dense panels (first column, end column, rows below, the diagonal block for
    :func:`_diagonal_solve`, below-diagonal part^T), none straddling column ``split``.
    L : (n, n) CSC, unit lower triangular, sorted indices.

    Column j + 1 continues j's supernode when its structure is j's without row j.  Then column j of a
    supernode starting at f holds the tail of column f's rows from row j - f of the panel on.  Every panel
    is stored transposed, (w, rows), in one buffer, each column of L copied as one contiguous run, so the
    below-diagonal part^T is a view: no per-panel search, copy or index array (large temporaries
    are what cost time here: on the 2-core VMs, first touching a fresh GB takes seconds).
    """
    n = L.shape[0]
    ip, ix = L.indptr, L.indices
    cnt = np.diff(ip)
    last = ix[ip[1:] - 1]
    j = np.arange(n - 1)
    has_below = cnt[j] > 1
    below_first = np.where(has_below, ix[np.minimum(ip[j] + 1, len(ix) - 1)], -1)
    # column j+1 continues j's supernode: its structure is j's minus row j (j's first row below the
    # diagonal is j+1, its parent in the elimination tree, whose structure holds j's below-diagonal rows;
    # the same count less one makes them equal)
    cont = has_below & (cnt[j + 1] == cnt[j] - 1) & (below_first == j + 1) & (last[j] == last[j + 1])
    if 0 < split < n:
        cont[split - 1] = False
    starts = np.flatnonzero(np.concatenate([[True], ~cont]))
    ends = np.append(starts[1:], n)
    height = cnt[starts]  # a panel's rows: its first column's
    base = np.concatenate([[0], np.cumsum((ends - starts) * height)])
    buf = np.zeros(int(base[-1]))
    Ld = L.data
    ipl = ip.tolist()
    panels = []
    for p, (f, e) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        w, h = e - f, int(height[p])
        DT = buf[base[p] : base[p + 1]].reshape(w, h)  # the panel transposed: column f + i of L is row i
        for i in range(w):
            DT[i, i:] = Ld[ipl[f + i] : ipl[f + i + 1]]
        rows = ix[ip[f] + w : ip[f + 1]]
        if w > _INVERT_UP_TO:
            # a wide panel (a separator) keeps its triangle for triangular solves: an explicit inverse of a
            # large block loses digits on stiff inclusions (tests/test_kinv.py's 1e4 inclusion, all columns:
            # residual 1.1e-10 inverted, 6.2e-11 solved)
            diag: np.ndarray | None = np.asfortranarray(DT[:, :w].T)
        elif w > 1:
            inv = sla.solve_triangular(DT[:, :w].T, np.eye(w), lower=True, unit_diagonal=True, check_finite=False)
            diag = np.ascontiguousarray(inv.T)
        else:
            diag = None
        panels.append((f, e, rows, diag, DT[:, w:]))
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


def _forward(panels: list, Y: np.ndarray, start: int) -> None:
    """Y := L^-1 Y in place, for right-hand sides that are zero above row ``start``."""
    for f, e, rows, diag, below_t in panels:
        if e <= start:
            continue
        _diagonal_solve(Y, f, e, diag, transpose=False)
        if len(rows):
            Y[rows] -= below_t.T @ Y[f:e]


def _backward(panels: list, Y: np.ndarray) -> None:
    """Y := L^-T Y in place."""
    for f, e, rows, diag, below_t in reversed(panels):
        if len(rows):
            Y[f:e] -= below_t @ Y[rows]
        _diagonal_solve(Y, f, e, diag, transpose=True)


@dataclass
class InverseBlock:
    """Rows ``rows`` of the columns ``dofs`` of K^-1 (:func:`inverse_block`)."""

    X: np.ndarray  #: (r, m) K^-1[rows][:, dofs]
    factor: SymmetricFactor
    #: sqrt(mean over the m columns of ||K x_i - e_i||^2) (all rows), estimated from ``probes`` random
    #: combinations of all the columns: ||K X Z - E Z||_F^2 / probes has that sum as its expectation
    #: (Z's entries independent, mean 0, variance 1), so a bad column anywhere shows
    residual: float
    probes: int


def inverse_block(
    K: sp.spmatrix,
    dofs: np.ndarray,
    rows: np.ndarray | None = None,
    *,
    order: np.ndarray | None = None,
    dofs_per_node: int = 3,
    probes: int = tol.kinv_residual_probes,
    work_bytes: int = tol.kinv_work_bytes,
) -> InverseBlock:
    """K^-1 at rows ``rows`` (all if None) and columns ``dofs``, its residual, and the factor.

    K : (n, n) sparse, symmetric positive definite (Dirichlet rows and columns as identity), dofs
    numbered ``dofs_per_node * node + d``.  dofs : (m,) distinct int.  order : optional (n_nodes,)
    fill-reducing node order (default :func:`node_order`).  probes : random combinations of the columns
    the residual is estimated from (0: not estimated, NaN).  The right-hand sides are solved
    ``work_bytes`` of (n, k) float64 at a time, so only the wanted rows of all m columns are ever held
    (a 10-node CT patient: the corner rows, an eighth of them).  Raises FemError if K is not positive
    definite (a zero or negative pivot).
    """
    K = sp.csc_matrix(K)
    n = K.shape[0]
    dofs = np.asarray(dofs, dtype=np.int64)
    m = len(dofs)
    if len(np.unique(dofs)) != m:
        raise ValueError("inverse_columns: the wanted dofs must be distinct")
    rows = np.arange(n) if rows is None else np.asarray(rows, dtype=np.int64)
    Z = np.random.default_rng(0).standard_normal((m, probes))  # seeded: a build is reproducible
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
    Kp = K[perm][:, perm].tocsc()
    try:
        lu = spla.splu(Kp, permc_spec="NATURAL", **_SYMMETRIC)
    except RuntimeError as e:  # SuperLU: "Factor is exactly singular"
        raise FemError(f"K is singular: {e}", hint="check fixed nodes and materials") from e
    if not (np.array_equal(lu.perm_r, np.arange(n)) and np.array_equal(lu.perm_c, np.arange(n))):
        # SuperLU left the diagonal (not expected for an SPD K): its own solve is still exact
        log.debug("inverse_columns: SuperLU pivoted off the diagonal; solving column by column")
        factor = SymmetricFactor(perm, None, None, int(lu.L.nnz), lu=lu)
        E = np.zeros((n, m))
        E[dofs, np.arange(m)] = 1.0
        X = factor.solve(E)
        R = K @ (X @ Z) - E @ Z
        return InverseBlock(X[rows], factor, _rms(R, m, probes), probes)
    L = lu.L
    d = lu.U.diagonal()
    nnz_L = int(L.nnz)
    del lu  # SuperLU's L and U: the panels hold L from here
    if not np.all(d > 0):
        raise FemError(
            f"K is not positive definite (pivot {d.min():.3g} at dof {perm[np.argmin(d)]})",
            hint="check fixed nodes and materials",
        )
    L = sp.csc_matrix(L)
    L.sort_indices()
    panels = _panels(L, split=a)
    del L
    factor = SymmetricFactor(perm, panels, d, nnz_L)
    out = np.empty((len(rows), m))
    at = position[rows]
    V = np.zeros((n, probes))  # X Z, in the factor's order
    # columns in the order of their rows in the trailing block: a slab's forward substitution starts at
    # its first one
    by_position = np.argsort(position[dofs], kind="stable")
    slabs = max(1, -(-8 * n * m // work_bytes))
    step = max(1, -(-m // slabs))  # balanced slabs
    Y = np.empty((n, step))  # one slab, reused (a fresh one per slab is touched afresh)
    for s in range(0, m, step):
        cols = by_position[s : s + step]
        if len(cols) != Y.shape[1]:
            Y = np.empty((n, len(cols)))
        Y.fill(0.0)
        Y[position[dofs[cols]], np.arange(len(cols))] = 1.0  # P e
        _forward(panels, Y, int(position[dofs[cols]].min()))
        Y /= d[:, None]
        _backward(panels, Y)
        out[:, cols] = Y[at]
        V += Y @ Z[cols]
    del Y
    R = Kp @ V  # ||Kp V - P E Z|| = ||P (K X - E) Z||
    R[position[dofs]] -= Z
    return InverseBlock(out, factor, _rms(R, m, probes), probes)


def _rms(R: np.ndarray, m: int, probes: int) -> float:
    """sqrt(||R||_F^2 / probes / m): the root mean square column residual from ``probes`` combinations."""
    return float(np.linalg.norm(R) / np.sqrt(probes * m)) if probes else float("nan")


def inverse_columns(
    K: sp.spmatrix, dofs: np.ndarray, order: np.ndarray | None = None, dofs_per_node: int = 3
) -> tuple[np.ndarray, SymmetricFactor]:
    """(n, m) columns ``dofs`` of K^-1 (all rows), and the factor (:func:`inverse_block`)."""
    r = inverse_block(K, dofs, order=order, dofs_per_node=dofs_per_node, probes=0)
    return r.X, r.factor
