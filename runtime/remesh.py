"""Exact remeshing for :class:`~brachyprep.runtime.simulate.Simulator` (thesis 2.5-2.6, ``remesh="exact"``).

When the tip enters a new element, the contact node is moved onto the tip in the nominal mesh, K is
updated with the moved elements' stiffness (2.25) and refactorised; K^-1 columns then come from that
factorisation.  A mixin: it works on the simulator's own state.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from brachyprep.runtime import fem
from brachyprep.runtime.errors import FemError
from brachyprep.runtime.geometry import edge_lengths, face_neighbours
from brachyprep.runtime.tolerances import tol

if TYPE_CHECKING:  # the mixin works on the simulator's state
    from brachyprep.runtime.simulate import Simulator


class _ExactRemeshing:
    """Mixin of :class:`~brachyprep.runtime.simulate.Simulator` (see the module docstring)."""

    def _init_exact(self: Simulator) -> None:
        b = self.bundle
        self._K = b.K().tocsr()
        self._fixed_dof = np.zeros(self._K.shape[0], bool)
        self._fixed_dof[fem.node_dofs(b.read("/fem/fixed_nodes"))] = True
        self._E_el = b.read("/regions/youngs_modulus").astype(float)[self.region]
        self._nu_el = b.read("/regions/poissons_ratio").astype(float)[self.region]
        self._stored[:] = True  # every column is available from the factorisation
        self._lu = None
        self.remesh_seconds: list[float] = []
        # a node moves only inside its region: one whose tets all belong to one region and which is not on
        # the mesh boundary.  Moving it within its star (no tet inverted) leaves every region's volume as
        # it was; moving a node of an interface would move the organ's surface (on the sample the capsule
        # reached the tip ~5 mm early and the puncture came at 9.75 mm instead of ~15.3 mm).
        tets, reg = self.tets, self.region
        n = len(self.points)
        lo = np.full(n, np.iinfo(np.int64).max)
        hi = np.full(n, -1)
        for k in range(4):
            np.minimum.at(lo, tets[:, k], reg)
            np.maximum.at(hi, tets[:, k], reg)
        nb = face_neighbours(tets)  # -1 across a boundary face (the face opposite that corner)
        on_boundary = np.zeros(n, bool)
        for k in range(4):
            on_boundary[tets[nb[:, k] < 0][:, [j for j in range(4) if j != k]].ravel()] = True
        self._movable = (lo == hi) & ~on_boundary & ~self._fixed_dof[0::3][:n]

    def _factor(self: Simulator):
        if self._lu is None:
            import scipy.sparse.linalg as spla

            self._lu = spla.splu(self._K.tocsc())
        return self._lu

    def _exact_columns(self: Simulator) -> np.ndarray:
        """(3n, 3w) columns of the current K'^-1 at the contact nodes' dofs (cached per contact set)."""
        if self._Xw is None:
            dofs = fem.node_dofs([c.node for c in self.contacts])
            E = np.zeros((self._K.shape[0], len(dofs)))
            E[dofs, np.arange(len(dofs))] = 1.0
            self._Xw = self._factor().solve(E)
        return self._Xw

    def _move_node(self: Simulator, node: int, target: np.ndarray) -> bool:
        """Remesh (2.25): move ``node``'s nominal position to ``target``, K' = K - sum Ke(P) + sum Ke(P').
        False (and nothing changed) if the node is fixed or a surrounding tet would invert."""
        if self._fixed_dof[3 * node] or not self._movable[node]:
            return False
        ptr, idx = self._node_el
        els = idx[ptr[node] : ptr[node + 1]]
        trial = self.nominal.copy()
        trial[node] = target
        try:
            new = fem.element_stiffness(trial, self.tets[els], self._E_el[els], self._nu_el[els])
        except FemError:
            return False  # a surrounding tet would turn inside out
        g, vol = fem.shape_gradients(trial, self.tets[els])
        if np.any(vol < tol.degenerate_tet * edge_lengths(trial, self.tets[els]).mean(axis=1) ** 3):
            return False
        old = fem.element_stiffness(self.nominal, self.tets[els], self._E_el[els], self._nu_el[els])
        dofs = fem.node_dofs(self.tets[els].ravel()).reshape(len(els), 12)
        dK = new - old
        keep = ~self._fixed_dof[dofs]
        dK *= keep[:, :, None] & keep[:, None, :]  # fixed dofs keep their identity rows and columns
        self._K = (self._K + fem.assemble(dK, self.tets[els], len(self.points))).tocsr()
        self.nominal = trial
        self._lu, self._Xw = None, None
        pos = self._tube_pos[els]
        ok = pos >= 0
        self._tube_inv[pos[ok]] = g[ok, 1:]  # the shape gradients of corners 1-3 are the inverse Jacobian's rows
        self._tube_p0[pos[ok]] = trial[self.tets[els[ok], 0]]
        return True
