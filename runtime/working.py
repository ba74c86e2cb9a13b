"""The condensed working system of the contact nodes and its boundary-condition switch
(thesis 2.1.2, 2.2, 2.3 and App. B).

The contact (working) nodes' displacements and forces are related by the
condensed compliance ``C = (K^-1)_11`` (mm/N; 3w x 3w, dofs x, y, z per node in
the node's local frame).  Each dof is either *displacement-known* (stuck: the
needle sets it) or *force-known* (slipping along the shaft: friction sets it).
The working matrix ``KW`` maps the knowns ``y`` to the unknowns ``x`` (2.4):
for a displacement-known dof, ``y`` holds u and ``x`` holds f; for a force-known
dof the reverse.  With every dof displacement-known, ``KW = C^-1``.

Switching one dof between the two states exchanges x_i and y_i; App. B shows the
new matrix is a rank-one update (2.8-2.9), ``KW' = KW - c_i r_i / k_ii``, which is
the principal pivot (sweep) on entry i: O(r^2) instead of a fresh O(r^3) solve.
:meth:`WorkingSystem.switch` applies it; :meth:`WorkingSystem.fresh` builds the
same matrix from C directly (the reference the tests compare with, and what
:meth:`WorkingSystem.refresh` falls back to when the pivot is too small to
trust).  Written here because it is a few lines of numpy and scipy has no sweep
operator.
"""

from __future__ import annotations

import numpy as np

from brachyprep.runtime.errors import FemError
from brachyprep.runtime.tolerances import tol

__all__ = ["sweep", "working_matrix", "local_compliance", "WorkingSystem"]


def sweep(M: np.ndarray, i: int) -> None:
    """In place: exchange the roles of x_i and y_i in x = M y (thesis 2.8-2.9, App. B).

    M' = M - c r / m_ii with c = column i (m_ii + 1 at i) and r = row i (m_ii - 1 at i).
    """
    d = M[i, i]
    c = M[:, i].copy()
    r = M[i, :].copy()
    c[i] += 1.0
    r[i] -= 1.0
    M -= np.outer(c, r) / d


def working_matrix(C: np.ndarray, force_known: np.ndarray) -> np.ndarray:
    """KW from the compliance C for the given states, by block elimination (the fresh solve).

    With D the displacement-known dofs and F the force-known ones:
    f_D = C_DD^-1 u_D - C_DD^-1 C_DF f_F and u_F = C_FD C_DD^-1 u_D + (C_FF - C_FD C_DD^-1 C_DF) f_F.
    """
    F = np.asarray(force_known, bool)
    D = ~F
    r = len(C)
    M = np.empty((r, r))
    if not D.any():
        return np.array(C, dtype=float, copy=True)
    CDD_inv = np.linalg.inv(C[np.ix_(D, D)])
    A = CDD_inv @ C[np.ix_(D, F)]
    M[np.ix_(D, D)] = CDD_inv
    M[np.ix_(D, F)] = -A
    M[np.ix_(F, D)] = C[np.ix_(F, D)] @ CDD_inv
    M[np.ix_(F, F)] = C[np.ix_(F, F)] - C[np.ix_(F, D)] @ A
    return M


def local_compliance(C: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """C in the nodes' local frames (thesis 2.4): B^T C B with B = blockdiag(frames).

    C : (3w, 3w) compliance in the scene frame, mm/N.
    frames : (w, 3, 3); the columns of frames[j] are node j's local axes in the scene frame
        (u_scene = R u_local), e.g. column 1 (y) along the needle shaft as in the thesis.
    """
    R = np.asarray(frames, float)
    w = len(R)
    Cb = np.asarray(C, float).reshape(w, 3, w, 3)
    return np.einsum("iab,iajc,jcd->ibjd", R, Cb, R).reshape(3 * w, 3 * w)


class WorkingSystem:
    """KW of the working nodes with per-dof stick/slip states, switched by rank-one updates.

    C : (r, r) condensed compliance, mm/N (symmetric positive definite).
    force_known : (r,) bool, initial states (default: all displacement-known, KW = C^-1).
    """

    def __init__(self, C: np.ndarray, force_known: np.ndarray | None = None):
        self.C = np.array(C, dtype=float, copy=True)
        r = len(self.C)
        self.force_known = np.zeros(r, bool) if force_known is None else np.array(force_known, bool)
        self.KW = working_matrix(self.C, self.force_known)
        self.switches = 0
        self.refreshes = 0

    def switch(self, i: int) -> None:
        """Toggle dof i between displacement-known and force-known (O(r^2))."""
        d = self.KW[i, i]
        scale = np.abs(np.diag(self.KW)).max()
        self.force_known[i] = ~self.force_known[i]
        self.switches += 1
        if not np.isfinite(d) or abs(d) <= tol.sweep_pivot * scale:
            self.refresh()  # a tiny pivot would amplify rounding: rebuild from C instead
            return
        sweep(self.KW, i)

    def refresh(self) -> None:
        """Rebuild KW from C for the current states (O(r^3))."""
        self.KW = working_matrix(self.C, self.force_known)
        self.refreshes += 1
        if not np.all(np.isfinite(self.KW)):
            raise FemError(
                "the working system is singular for the current stick/slip states",
                hint="a contact node has every dof force-known while the others are free; check the contact set",
            )

    @classmethod
    def in_frames(cls, C_scene: np.ndarray, frames: np.ndarray, force_known: np.ndarray | None = None) -> WorkingSystem:
        """A working system whose dofs are each node's local axes (see :func:`local_compliance`)."""
        return cls(local_compliance(C_scene, frames), force_known)

    def solve(self, y: np.ndarray) -> np.ndarray:
        """x = KW y: forces (N) of displacement-known dofs, displacements (mm) of force-known dofs."""
        return self.KW @ y

    def fresh(self) -> np.ndarray:
        """The working matrix built from scratch for the current states (reference)."""
        return working_matrix(self.C, self.force_known)
