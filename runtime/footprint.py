"""The needle's contact footprint: a contact force spread over the tissue around a point, not put on one
node (issue: contact that does not depend on the mesh).

A point load in a 3D continuum has no finite compliance: the displacement under it grows without bound
as the mesh is refined (like 1/h).  So each contact point of the needle carries its force as a
*distributed* load: an isotropic Gaussian density of width ``sigma`` (mm) centred on the point, applied
to the tissue as the consistent load of the mesh's linear (corner) hat functions,

    F_a = f W_a,   W_a = integral of L_a(x) g(x) dx / integral of g(x) dx   (g: the Gaussian),

and the point's displacement is the work-conjugate average of the same weights, u_p = sum_a W_a u_a.
The compliance the needle feels at two points p, q is then W_p (K^-1) W_q^T: a weighted average of the
stored K^-1 entries, which converges as the mesh is refined (the load is a smooth density, resolved
once the elements are small against ``sigma``), instead of a single entry, which does not.  With a
10-node K the corner hat functions are the linear part of the quadratic space (a load on the edge
nodes would need K^-1 columns the bundle does not store); the load is still consistent (it is the
Gaussian tested against the linear interpolant of the displacement, which converges to the field).

The integral is taken element by element over the tets within ``tol.footprint_cutoff`` sigma of the
point, each with a conical Gauss rule whose order grows with the tet's size against sigma (so a
coarse tet under a narrow footprint is still resolved, and a fine one is not over-sampled); it is
written here because no library of the stack integrates a density against a mesh's hat functions.
A first version sampled the Gaussian itself (a Gauss-Hermite rule located in the mesh): exact in
total, but it aliased onto tets smaller than its point spacing, so the compliance it gave did not
converge under refinement.  The footprint's share outside the tissue box carries no load (at the
entry face, the half inside takes it all); the share on nodes without stored K^-1 columns (outside
the bundle's needle corridor) is *lost*: it goes to the rest of the footprint, and the lost fraction
is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from brachyprep.runtime.fem import conical_rule
from brachyprep.runtime.geometry import signed_volumes
from brachyprep.runtime.tolerances import tol

__all__ = ["Footprint", "FootprintIntegrator", "PathFootprints"]


@dataclass
class Footprint:
    """The weights of one contact point over the mesh's corner nodes.

    nodes : (m,) corner node ids with a share of the load (fixed nodes excluded: their share goes to the
        support); weights : (m,) W_a (sum <= 1; 1 minus the sum is the share on fixed nodes);
    lost : fraction of the in-tissue load that fell on nodes without stored K^-1 columns and was given to
        the rest; outside : fraction of the Gaussian outside the tissue box.
    """

    nodes: np.ndarray
    weights: np.ndarray
    lost: float = 0.0
    outside: float = 0.0
    cols: np.ndarray | None = None  #: the nodes' columns in the stored K^-1 block (set by the simulator)

    def displacement(self, u_nodes: np.ndarray) -> np.ndarray:
        """(3,) the point's displacement (mm) from its nodes' displacements (m, 3)."""
        return self.weights @ u_nodes


class FootprintIntegrator:
    """Integrates Gaussian footprints against the corner hat functions of a tet mesh.

    points : (n, 3) mm; tets : (k, 4), right-handed.  The mesh fills the tissue box, so what of a
    footprint its tets do not cover is outside the tissue.
    """

    def __init__(self, points: np.ndarray, tets: np.ndarray):
        from scipy.spatial import cKDTree

        self.n = len(points)
        self.tets = np.asarray(tets, np.int64)
        self.corners = points[self.tets]
        self.centres = self.corners.mean(axis=1)
        self.radius = np.linalg.norm(self.corners - self.centres[:, None], axis=2).max(axis=1)
        self.volume = np.abs(signed_volumes(points, self.tets))
        self.tree = cKDTree(self.centres)
        self.max_radius = float(self.radius.max())
        self._rules: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _rule(self, order: int) -> tuple[np.ndarray, np.ndarray]:
        if order not in self._rules:
            self._rules[order] = conical_rule(order)
        return self._rules[order]

    def weights(self, x: np.ndarray, sigma: float) -> tuple[np.ndarray, float]:
        """The footprint at x (3,) mm of width sigma: W (n,) the integral of each corner's hat function
        against the unit Gaussian, and their sum: the share of the Gaussian inside the meshed tissue
        (1 deep inside, about 1/2 on a face)."""
        W, _, m = self._integrate(x, sigma, gradient=False)
        return W, m

    def weights_and_gradient(self, x: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray, float]:
        """:meth:`weights` and dW/dx (n, 3), mm^-1, from the same quadrature (the Gaussian's derivative
        in its centre is g (y - x) / sigma^2): the weights near x to second order,
        W(x + d) = W(x) + G d + O(|d|^2 / sigma^2) (:class:`PathFootprints`)."""
        return self._integrate(x, sigma, gradient=True)

    def _integrate(self, x: np.ndarray, sigma: float, gradient: bool) -> tuple[np.ndarray, np.ndarray, float]:
        cutoff = tol.footprint_cutoff * sigma
        cand = np.asarray(self.tree.query_ball_point(x, cutoff + self.max_radius), np.int64)
        W = np.zeros(self.n)
        G = np.zeros((self.n, 3)) if gradient else np.zeros((0, 3))
        if cand.size == 0:
            return W, G, 0.0
        cand = cand[np.linalg.norm(self.centres[cand] - x, axis=1) - self.radius[cand] <= cutoff]
        # points per axis: enough for the Gaussian across the tet (its diameter over sigma), within bounds
        lo, hi = tol.footprint_orders
        order = np.clip(np.ceil(tol.footprint_points_per_sigma * 2 * self.radius[cand] / sigma), lo, hi).astype(int)
        norm = 1.0 / ((2 * np.pi) ** 1.5 * sigma**3)
        for o in np.unique(order):
            e = cand[order == o]
            L, wq = self._rule(int(o))
            X = np.einsum("qa,mai->mqi", L, self.corners[e])
            g = norm * np.exp(-np.sum((X - x) ** 2, axis=2) / (2 * sigma**2)) * (wq[None] * self.volume[e, None])
            np.add.at(W, self.tets[e].ravel(), (g @ L).ravel())
            if gradient:
                dg = g[:, :, None] * (X - x) / sigma**2  # (m, q, 3)
                np.add.at(G, self.tets[e].ravel(), np.einsum("mqi,qa->mai", dg, L).reshape(-1, 3))
        return W, G, float(W.sum())


@dataclass
class PathFootprints:
    """Footprints precomputed along a straight needle path, so that a contact point joins in the loop
    without integrating (:meth:`Simulator.prepare <brachyprep.runtime.simulate.Simulator.prepare>`).

    At lattice points x_k = origin + k h axis (k = 0..K-1) it keeps the weights W_k and their gradient
    G_k (sparse: the nodes either is nonzero on); a point x near the path gets
    W(x) = W_k + G_k (x - x_k) from its nearest lattice point, within ``reach`` mm (else None: integrate).
    The error is second order, O(|x - x_k|^2 / sigma^2): measured in tests/test_footprint.py.
    """

    origin: np.ndarray  #: (3,) mm, the first lattice point
    axis: np.ndarray  #: (3,) unit
    h: float  #: lattice spacing, mm
    reach: float  #: largest |x - x_k| served, mm
    nodes: list  #: per lattice point, (m_k,) node ids
    W: list  #: per lattice point, (m_k,)
    G: list  #: per lattice point, (m_k, 3)
    n: int  #: nodes of the mesh

    @classmethod
    def along(
        cls, integrator: FootprintIntegrator, origin: np.ndarray, axis: np.ndarray, length: float, sigma: float
    ) -> PathFootprints:
        """The lattice over [0, length] mm of the path, spacing ``tol.footprint_lattice`` sigma."""
        h = tol.footprint_lattice * sigma
        k = int(np.ceil(length / h)) + 1
        nodes, Ws, Gs = [], [], []
        for i in range(k):
            W, G, _ = integrator.weights_and_gradient(origin + i * h * axis, sigma)
            nz = np.flatnonzero((W != 0) | np.any(G != 0, axis=1))
            nodes.append(nz)
            Ws.append(W[nz])
            Gs.append(G[nz])
        reach = tol.footprint_taylor * sigma
        return cls(np.asarray(origin, float), np.asarray(axis, float), h, reach, nodes, Ws, Gs, integrator.n)

    def weights(self, x: np.ndarray) -> tuple[np.ndarray, float] | None:
        """W (n,) and its sum at x (3,) mm by the expansion about the nearest lattice point, or None when
        that is farther than ``reach`` (off the path, or beyond its ends)."""
        k = int(round(float((x - self.origin) @ self.axis) / self.h))
        if not 0 <= k < len(self.W):
            return None
        d = x - (self.origin + k * self.h * self.axis)
        if float(np.linalg.norm(d)) > self.reach:
            return None
        W = np.zeros(self.n)
        # the expansion can dip below zero where the Gaussian's tail ends (a weight is never negative)
        W[self.nodes[k]] = np.maximum(self.W[k] + self.G[k] @ d, 0.0)
        return W, float(W.sum())
