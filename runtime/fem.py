"""Linear elastic tetrahedral finite elements, vectorised (thesis App. A).

Units: mm, N, MPa (= N/mm^2); displacements mm, forces N.  Degrees of freedom
are ordered x, y, z per node (dof 3i + d).  Nothing here loops over elements in
Python: element matrices are built with einsum and assembled as one COO matrix.

Elements (scene ``kinv.element``): ``tet4`` (linear, the thesis's; locks as nu -> 0.5),
``tet4-anp`` (linear with an averaged nodal volumetric strain) and ``tet10`` (quadratic, 10 nodes:
the 4 corners and a node on each edge, in VTK / meshio order, :data:`TET10_EDGES`).  The 10-node
mesh of a linear one (:func:`quadratic_mesh`) numbers the corners first, as in the linear mesh, and
the edge nodes after them (node n + j on edge j); the edge nodes sit at the edges' midpoints, so
the element geometry stays affine (subparametric: the surfaces are the linear mesh's, which are the
tiled contour surfaces) while the displacement is quadratic.  The assembly itself is isoparametric
(curved edges allowed, e.g. for an analytic benchmark geometry).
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
    "assemble_stiffness_tet10",
    "quadratic_edges",
    "quadratic_mesh",
    "quadratic_fixed",
    "boundary_faces",
    "edge_nodes",
    "conical_rule",
    "tet10_shape",
    "subdivide_tet10",
    "consistent_load",
    "TET10_EDGES",
    "ELEMENTS",
    "apply_dirichlet",
]

#: The element formulations K can be assembled with (scene ``kinv.element``).
ELEMENTS = ("tet4", "tet4-anp", "tet10")

#: the 10-node tet's edge nodes 4..9 lie on these corner pairs (VTK_QUADRATIC_TETRA / meshio "tetra10")
TET10_EDGES = np.array([[0, 1], [1, 2], [0, 2], [0, 3], [1, 3], [2, 3]])

#: 4-point Gauss rule on the tetrahedron, exact for degree 2 (the P2 stiffness of an affine tet):
#: barycentric points (4, 4) and weights (sum 1, times the volume).
_GAUSS4_A, _GAUSS4_B = 0.5854101966249685, 0.1381966011250105
GAUSS4 = (np.full((4, 4), _GAUSS4_B) + np.eye(4) * (_GAUSS4_A - _GAUSS4_B), np.full(4, 0.25))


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


def quadratic_edges(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct edges of linear tets, sorted by their (low, high) corner pair, (m, 2), and each
    tet's six edges as indices into them, (k, 6) in :data:`TET10_EDGES` order: edge j carries the
    10-node mesh's node n + j (:func:`quadratic_mesh`)."""
    tets = np.asarray(tets, np.int64)
    pairs = np.sort(tets[:, TET10_EDGES].reshape(-1, 2), axis=1)
    edges, inv = np.unique(pairs, axis=0, return_inverse=True)
    return edges, inv.reshape(len(tets), 6)


def quadratic_mesh(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 10-node mesh of a linear one: (points10 (n + m, 3) mm, tets10 (k, 10)).

    The first n points are the linear mesh's, unchanged; point n + j is the midpoint of the j-th
    distinct edge (edges sorted by their (low, high) corner pair, so the numbering is a function of
    the linear mesh alone).  Corner order of each tet is kept: right-handed stays right-handed.
    """
    tets = np.asarray(tets, np.int64)
    n = len(points)
    edges, inv = quadratic_edges(tets)
    tets10 = np.concatenate([tets, n + inv], axis=1)
    points10 = np.concatenate([points, 0.5 * (points[edges[:, 0]] + points[edges[:, 1]])])
    return points10, tets10


def conical_rule(n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Conical-product Gauss rule on the tetrahedron (Stroud): n^3 barycentric points (q, 4), weights
    (q,) summing to 1; exact to degree 2n - 1 (the Duffy map of Gauss-Legendre on the cube)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x, w = 0.5 * (x + 1), 0.5 * w
    u, v, t = (a.ravel() for a in np.meshgrid(x, x, x, indexing="ij"))
    wu, wv, wt = (a.ravel() for a in np.meshgrid(w, w, w, indexing="ij"))
    xi = np.stack([u, v * (1 - u), t * (1 - u) * (1 - v)], axis=1)
    wq = wu * wv * wt * (1 - u) ** 2 * (1 - v) * 6.0  # the reference tet's volume is 1/6
    return np.concatenate([1 - xi.sum(axis=1, keepdims=True), xi], axis=1), wq


def edge_nodes(tets: np.ndarray, n: int, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 10-node mesh's (:func:`quadratic_mesh`, n corner nodes) edge node on each corner pair (m, 2) of
    the linear tets, and whether the pair is an edge of theirs (m,) bool (where not, the id is
    meaningless)."""
    edges, _ = quadratic_edges(tets)
    key = edges[:, 0] * n + edges[:, 1]
    pairs = np.sort(np.asarray(pairs, np.int64), axis=1)
    want = pairs[:, 0] * n + pairs[:, 1]
    j = np.minimum(np.searchsorted(key, want), len(key) - 1)
    return n + j, key[j] == want


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(f, 3) the faces of one tet only (the mesh's boundary), corner ids sorted per face."""
    t = np.asarray(tets, np.int64)
    faces = np.sort(np.concatenate([t[:, [1, 2, 3]], t[:, [0, 2, 3]], t[:, [0, 1, 3]], t[:, [0, 1, 2]]]), axis=1)
    uniq, count = np.unique(faces, axis=0, return_counts=True)
    return uniq[count == 1]


def quadratic_fixed(
    tets10: np.ndarray, fixed: np.ndarray, held_faces: np.ndarray | None = None, held_tets: np.ndarray | None = None
) -> np.ndarray:
    """The 10-node mesh's fixed nodes for fixed corner nodes ``fixed``: those, and the edge nodes of the
    edges that lie in the held set, so both elements hold the same surfaces and volumes.

    held_faces : (f, 3) corner triangles held as surfaces (the box faces, a surface patch): their edges'
        nodes are fixed.  held_tets : (k,) bool, tets of a held volume (a structure held rigidly): all
        their edge nodes are fixed.  An edge between two fixed corners that is in neither (a tissue tet
        spanning from one held surface to another) is free, as its interior is tissue.  With both None:
        the edge nodes of every boundary face (a face of one tet only) whose three corners are fixed.
    """
    tets10 = np.asarray(tets10, np.int64)
    tets = tets10[:, :4]
    n = int(tets10[:, 4:].min())  # the corner count: edge node n + j is on edge j
    F = np.zeros(int(tets10.max()) + 1, bool)
    F[np.asarray(fixed, np.int64)] = True
    if held_faces is None and held_tets is None:
        bnd = boundary_faces(tets)
        held_faces = bnd[F[bnd].all(axis=1)]
    out = [np.asarray(fixed, np.int64)]
    if held_faces is not None and len(held_faces):
        hf = np.asarray(held_faces, np.int64)
        ids, ok = edge_nodes(tets, n, np.concatenate([hf[:, [0, 1]], hf[:, [1, 2]], hf[:, [0, 2]]]))
        out.append(ids[ok])
    if held_tets is not None:
        out.append(tets10[np.asarray(held_tets, bool), 4:].ravel())
    return np.unique(np.concatenate(out))


def tet10_shape(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 10 quadratic shape functions at barycentric points L (q, 4): values (q, 10) and their
    derivatives by the barycentric coordinates (q, 10, 4)."""
    L = np.atleast_2d(L)
    q = len(L)
    N = np.empty((q, 10))
    dN = np.zeros((q, 10, 4))
    N[:, :4] = L * (2 * L - 1)
    dN[:, np.arange(4), np.arange(4)] = 4 * L - 1
    for j, (a, b) in enumerate(TET10_EDGES):
        N[:, 4 + j] = 4 * L[:, a] * L[:, b]
        dN[:, 4 + j, a] = 4 * L[:, b]
        dN[:, 4 + j, b] = 4 * L[:, a]
    return N, dN


#: d(L0, L1, L2, L3) / d(xi1, xi2, xi3) with L0 = 1 - xi1 - xi2 - xi3
_DL = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def _tet10_gradients(points10: np.ndarray, tets10: np.ndarray, rule) -> tuple[np.ndarray, np.ndarray]:
    """(k, q, 10, 3) shape-function gradients (1/mm) and (k, q) quadrature weights x det J (mm^3)."""
    Lq, wq = rule
    _, dN = tet10_shape(Lq)
    dxi = dN @ _DL  # (q, 10, 3) derivatives by the reference coordinates
    X = points10[tets10]  # (k, 10, 3)
    J = np.einsum("kai,qaj->kqij", X, dxi)  # J[i, j] = d x_i / d xi_j
    det = np.linalg.det(J)
    if np.any(det <= 0):
        bad = int(np.sum(np.any(det <= 0, axis=1)))
        raise FemError(f"{bad} 10-node tetrahedra have a non-positive Jacobian (inverted or badly curved)")
    Jinv = np.linalg.inv(J)
    grad = np.einsum("qaj,kqji->kqai", dxi, Jinv)
    return grad, det * wq[None, :] / 6.0


def _B10(grad: np.ndarray) -> np.ndarray:
    """(k, q, 6, 30) strain-displacement matrices of the 10-node tet, Voigt order as :func:`_B`."""
    k, q = grad.shape[:2]
    B = np.zeros((k, q, 6, 30))
    bx, by, bz = grad[..., 0], grad[..., 1], grad[..., 2]
    B[:, :, 0, 0::3], B[:, :, 1, 1::3], B[:, :, 2, 2::3] = bx, by, bz
    B[:, :, 3, 0::3], B[:, :, 3, 1::3] = by, bx
    B[:, :, 4, 1::3], B[:, :, 4, 2::3] = bz, by
    B[:, :, 5, 0::3], B[:, :, 5, 2::3] = bz, bx
    return B


def assemble_stiffness_tet10(
    points10: np.ndarray, tets10: np.ndarray, E: np.ndarray, nu: np.ndarray, rule=GAUSS4
) -> sp.csr_matrix:
    """Global (3N, 3N) stiffness, CSR, N/mm, of quadratic 10-node tets (N = len(points10)).

    rule : barycentric quadrature points (q, 4) and weights (q,) summing to 1; the default 4-point
    Gauss rule is exact for straight-edged tets (the product's, :func:`quadratic_mesh`); curved
    ones want a higher degree.  E, nu per element.  Quadratic tets do not lock volumetrically at
    the nu of soft tissue the way linear ones do (benchmarks/results_accuracy.md).
    """
    grad, wdet = _tet10_gradients(points10, tets10, rule)
    B = _B10(grad)
    C = elasticity_matrix(np.broadcast_to(E, (len(tets10),)), np.broadcast_to(nu, (len(tets10),)))
    Ke = np.einsum("kq,kqji,kjl,kqlm->kim", wdet, B, C, B, optimize=True)
    dofs = (3 * np.asarray(tets10, np.int64)[:, :, None] + np.arange(3)).reshape(len(tets10), 30)
    rows = np.repeat(dofs, 30, axis=1).ravel()
    cols = np.tile(dofs, (1, 30)).ravel()
    n = 3 * len(points10)
    K = sp.coo_matrix((Ke.ravel(), (rows, cols)), shape=(n, n)).tocsr()
    K.sum_duplicates()
    return K


def consistent_load(
    points: np.ndarray, tets: np.ndarray, density, rule=GAUSS4, n_points: int | None = None
) -> np.ndarray:
    """(N,) nodal loads int N_a rho dV of a scalar density rho(x) (x (q, 3) mm -> (q,) per mm^3) over
    linear (k, 4) or 10-node (k, 10) tets, by the quadrature ``rule`` (N = n_points or len(points))."""
    tets = np.asarray(tets, np.int64)
    Lq, wq = rule
    if tets.shape[1] == 10:
        N, _ = tet10_shape(Lq)
        grad, wdet = _tet10_gradients(points, tets, rule)
        x = np.einsum("qa,kai->kqi", N, points[tets])
    else:
        N = Lq
        _, vol = shape_gradients(points, tets)
        wdet = vol[:, None] * wq[None, :]
        x = np.einsum("qa,kai->kqi", Lq, points[tets])
    rho = np.asarray(density(x.reshape(-1, 3)), float).reshape(x.shape[:2])
    f = np.zeros(n_points or len(points))
    np.add.at(f, tets, np.einsum("kq,qa->ka", wdet * rho, N))
    return f


#: the 8 linear sub-tets of a 10-node tet (node slots 0..9): one at each corner, and the inner
#: octahedron split into 4 about its diagonal from edge node 5 (edge 1-2) to 7 (edge 0-3); each is
#: right-handed when the parent is (straight edges)
_SUBTETS = np.array(
    [
        [0, 4, 6, 7],
        [4, 1, 5, 8],
        [6, 5, 2, 9],
        [7, 8, 9, 3],
        [4, 5, 6, 7],
        [4, 5, 7, 8],
        [5, 6, 7, 9],
        [5, 7, 8, 9],
    ]
)


def subdivide_tet10(tets10: np.ndarray) -> np.ndarray:
    """(8k, 4) linear sub-tets of 10-node tets (sub-tet 8e + i lies in tet e): the quadratic field
    interpolated linearly between its 10 nodes, which is how the runtime maps points through a
    deformed 10-node mesh (TRUS)."""
    return np.asarray(tets10, np.int64)[:, _SUBTETS].reshape(-1, 4)


def upper_triangle(K: sp.spmatrix) -> sp.csr_matrix:
    """K's upper triangle with the diagonal, CSR with sorted indices: what a bundle stores of K (3.0)."""
    U = sp.triu(K, format="csr")
    U.sort_indices()
    return U


def mirror_upper(U: sp.spmatrix) -> sp.csr_matrix:
    """The symmetric matrix whose upper triangle (with the diagonal) is U's: U + strict_upper(U)^T.

    The two terms have disjoint patterns, so no entry is a sum: ``mirror_upper(upper_triangle(K))`` is
    bit for bit what a reader rebuilds from the stored triangle.  The kinv stage solves with this K (an
    assembled K is symmetric only to rounding, 1e-16 of its largest entry), so the K^-1 columns and the
    bundle's K are of one matrix."""
    U = sp.triu(U, format="csr")
    K = (U + sp.triu(U, 1, format="csr").T).tocsr()
    K.sort_indices()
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
