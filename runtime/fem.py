"""Linear elastic TET4 finite elements, vectorised (thesis App. A).

Units: mm, N, MPa (= N/mm^2); displacements mm, forces N.  Degrees of freedom
are ordered x, y, z per node (dof 3i + d).  Nothing here loops over elements in
Python: element matrices are built with einsum and assembled as one COO matrix.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from brachyprep.runtime.errors import FemError

__all__ = [
    "node_dofs",
    "unit_columns",
    "lame",
    "elasticity_matrix",
    "shape_gradients",
    "element_stiffness",
    "assemble",
    "assemble_stiffness",
    "assemble_stiffness_anp",
    "ELEMENTS",
    "apply_dirichlet",
]

#: The element formulations K can be assembled with (scene ``kinv.element``).
ELEMENTS = ("tet4", "tet4-anp")


def node_dofs(nodes: np.ndarray) -> np.ndarray:
    """(3c,) dof indices of the nodes, x, y, z per node (3i + d)."""
    return (3 * np.asarray(nodes, dtype=np.int64)[:, None] + np.arange(3)).ravel()


def unit_columns(n_dofs: int, dofs: np.ndarray) -> np.ndarray:
    """(n_dofs, len(dofs)) the columns of the identity at ``dofs``."""
    E = np.zeros((n_dofs, len(dofs)))
    E[dofs, np.arange(len(dofs))] = 1.0
    return E


def lame(E: np.ndarray, nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lame constants (lambda, mu), MPa, from Young's modulus E (MPa) and Poisson's ratio nu (A.12)."""
    E, nu = np.asarray(E, float), np.asarray(nu, float)
    if np.any(E <= 0) or np.any(nu <= -1) or np.any(nu >= 0.5):
        raise FemError(
            f"material out of range: E must be > 0 MPa and -1 < nu < 0.5 (got E = {E.tolist()}, nu = {nu.tolist()})"
        )
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def elasticity_matrix(E: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """(m, 6, 6) isotropic C (A.11) in Voigt order xx, yy, zz, xy, yz, zx with engineering shear strains."""
    lam, mu = lame(np.atleast_1d(E), np.atleast_1d(nu))
    C = np.zeros((len(lam), 6, 6))
    C[:, :3, :3] = lam[:, None, None]
    C[:, [0, 1, 2], [0, 1, 2]] += 2 * mu[:, None]
    C[:, [3, 4, 5], [3, 4, 5]] = mu[:, None]
    return C


def shape_gradients(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 4, 3) gradients of the four linear shape functions (1/mm) and (k,) volumes (mm^3)."""
    p = points[tets]
    J = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)  # columns are edge vectors
    det = np.linalg.det(J)
    if np.any(det <= 0):
        raise FemError(f"{int(np.sum(det <= 0))} tetrahedra are not right-handed (non-positive volume); renumber first")
    inv = np.linalg.inv(J)  # rows: gradients of N1, N2, N3
    g = np.empty((len(tets), 4, 3))
    g[:, 1:] = inv
    g[:, 0] = -inv.sum(axis=1)
    return g, det / 6.0


def _B(g: np.ndarray) -> np.ndarray:
    """(k, 6, 12) strain-displacement matrices (A.24)."""
    k = len(g)
    B = np.zeros((k, 6, 12))
    for a in range(4):
        bx, by, bz = g[:, a, 0], g[:, a, 1], g[:, a, 2]
        c = 3 * a
        B[:, 0, c], B[:, 1, c + 1], B[:, 2, c + 2] = bx, by, bz
        B[:, 3, c], B[:, 3, c + 1] = by, bx
        B[:, 4, c + 1], B[:, 4, c + 2] = bz, by
        B[:, 5, c], B[:, 5, c + 2] = bz, bx
    return B


def element_stiffness(points: np.ndarray, tets: np.ndarray, E: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """(k, 12, 12) element stiffness Ke = v B^T C B (A.30), N/mm; E, nu per element."""
    g, vol = shape_gradients(points, tets)
    B = _B(g)
    C = elasticity_matrix(E, nu)
    return vol[:, None, None] * np.einsum("kji,kjl,klm->kim", B, C, B)


def _element_dofs(tets: np.ndarray) -> np.ndarray:
    """(k, 12) each tet's dofs, corner by corner, x, y, z."""
    return (3 * tets[:, :, None] + np.arange(3)).reshape(len(tets), 12)


def assemble(Ke: np.ndarray, tets: np.ndarray, n_points: int) -> sp.csr_matrix:
    """(3n, 3n) CSR sum of (k, 12, 12) element matrices over the tets' dofs (A.32's "global")."""
    dofs = _element_dofs(tets)
    rows = np.repeat(dofs, 12, axis=1).ravel()
    cols = np.tile(dofs, (1, 12)).ravel()
    n = 3 * n_points
    K = sp.coo_matrix((np.asarray(Ke).ravel(), (rows, cols)), shape=(n, n)).tocsr()
    K.sum_duplicates()
    return K


def assemble_stiffness(points: np.ndarray, tets: np.ndarray, E: np.ndarray, nu: np.ndarray) -> sp.csr_matrix:
    """Global (3n, 3n) symmetric stiffness, CSR, N/mm (A.32)."""
    return assemble(element_stiffness(points, tets, E, nu), tets, len(points))


def assemble_stiffness_anp(
    points: np.ndarray, tets: np.ndarray, E: np.ndarray, nu: np.ndarray, region: np.ndarray | None = None
) -> sp.csr_matrix:
    """Global (3n, 3n) stiffness, CSR, N/mm, of TET4 with an averaged nodal volumetric strain (the
    "average nodal pressure" tetrahedron of Bonet & Burton 1998), against the volumetric locking of
    linear tets at nu -> 0.5.

    The strain energy splits into a deviatoric part, integrated per element as in TET4 (shear modulus
    mu), and a volumetric part, kappa/2 theta^2, whose volumetric strain theta is averaged over the
    elements around each node: theta_n = sum_e (V_e / 4) div u_e / V_n with V_n = sum_e V_e / 4.  The
    average is taken per (node, region) pair, so the pressure may jump across a material interface.
    Then K = K_dev + G^T diag(kappa_p / V_p) G, with G the (pairs, 3n) map u -> V_p theta_p.  It is
    written by hand because none of the stack's libraries assembles this element; it couples each
    node to its second ring (a wider sparsity than TET4).

    E, nu : (k,) per element; region : (k,) int, the pairs' regions (None: one region).
    """
    g, vol = shape_gradients(points, tets)
    k, n = len(tets), len(points)
    lam, mu = lame(np.broadcast_to(E, (k,)), np.broadcast_to(nu, (k,)))
    kappa = lam + 2.0 * mu / 3.0
    m = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    dev = np.diag([2.0, 2.0, 2.0, 1.0, 1.0, 1.0]) - (2.0 / 3.0) * np.outer(m, m)
    B = _B(g)
    K_dev = assemble(vol[:, None, None] * mu[:, None, None] * np.einsum("kji,jl,klm->kim", B, dev, B), tets, n)
    reg = np.zeros(k, np.int64) if region is None else np.asarray(region, np.int64)
    pair_of = tets * (reg.max() + 1) + reg[:, None]  # (k, 4) an id per (node, region)
    pairs, slot = np.unique(pair_of, return_inverse=True)
    slot = slot.reshape(k, 4)
    vp = np.zeros(len(pairs))
    np.add.at(vp, slot, np.repeat(vol[:, None] / 4.0, 4, axis=1))
    kp = np.zeros(len(pairs))
    np.add.at(kp, slot, np.repeat((kappa * vol)[:, None] / 4.0, 4, axis=1))
    kp /= vp  # the pair's bulk modulus, volume-weighted (constant when the region has one material)
    div = g.reshape(k, 12)  # div u_e = sum over corner a, axis i of g[a, i] u[3 tets[a] + i]
    dofs = _element_dofs(tets)
    rows = np.repeat(slot, 12, axis=1).ravel()  # each of the 4 corners' pairs gets (V_e / 4) div_e
    cols = np.tile(dofs, (1, 4)).ravel()
    vals = np.tile((vol[:, None] / 4.0) * div, (1, 4)).ravel()
    G = sp.coo_matrix((vals, (rows, cols)), shape=(len(pairs), 3 * n)).tocsr()
    K_vol = (G.T @ sp.diags(kp / vp) @ G).tocsr()
    K = (K_dev + K_vol).tocsr()
    K.sum_duplicates()
    return K


def apply_dirichlet(K: sp.csr_matrix, fixed_nodes: np.ndarray) -> sp.csr_matrix:
    """Rows and columns of the fixed nodes' dofs replaced by identity (A.33)."""
    n = K.shape[0]
    fixed = node_dofs(fixed_nodes)
    keep = np.ones(n)
    keep[fixed] = 0.0
    D = sp.diags(keep)
    Kc = (D @ K @ D).tocsr()
    Kc = Kc + sp.diags(1.0 - keep)
    Kc.eliminate_zeros()
    return Kc.tocsr()
