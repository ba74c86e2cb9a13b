"""Stage ``kinv``: the constrained stiffness K and the columns of K^-1 the simulation needs
(thesis App. A, Alg. 5.1, 2.1).

* K: vectorised assembly (:mod:`brachyprep.runtime.fem`) of ``kinv.element``: "tet4" (the thesis's
  linear tets), "tet4-anp" or "tet10" (quadratic, 10 nodes: the mesh's corners plus a node at each
  edge's midpoint, :func:`~brachyprep.runtime.fem.quadratic_mesh`); materials per region, Dirichlet
  rows/columns of the fixed nodes replaced by identity (A.33).  With "tet10" the fixed nodes are the
  mesh's plus the edge nodes of the held surfaces' and volumes' edges (:func:`_held_sets`), K is over all 10-node
  dofs, the candidate contact nodes are corner nodes, and the stored block keeps only the corner rows:
  the edge nodes carry no load (the needle touches corners), so their displacement follows from the
  corners' by K's edge-node block (u_e = -K_ee^-1 K_ec u_c, exact; the runtime does it,
  :class:`~brachyprep.runtime.bundle.EdgeRecovery`), and the block stays the size of TET4's.
  A part of the mesh the fixed nodes do not hold rigidly (fewer than 6 independent
  constraints: no fixed node, collinear ones, or hanging on a node or an edge) is an
  error naming its region.
* ``kinv.mode = "needle"`` (default) stores only the 3c columns of the
  candidate contact nodes: nodes within ``kinv.reach`` of the template needle
  paths that cross the prostate (symmetry gives the rows).  They come from one
  sparse factorisation (SuperLU, scipy) with those dofs ordered last and one supernodal back
  substitution over the unit columns, ``tol.kinv_work_bytes`` of them at a time, keeping only the
  corner rows (:mod:`brachyprep.pipeline.adapters.sparsesolve`; against SuperLU's column-at-a-time
  solve in ``benchmarks/results_kinv.md``).  The residual is estimated on the way, over whole
  columns, from ``tol.kinv_residual_probes`` random combinations of all of them.
* ``"full"`` stores all 3n columns: dense Cholesky + inverse from the factor
  (LAPACK potrf + potri, scipy), about 2x faster than ``numpy.linalg.inv`` here
  (benchmarks/results_kinv.md) and in place.  2-thread OpenBLAS Cholesky has been seen to crash above ~15,800
  rows on our machines, so above ``tol.dense_threaded_rows`` rows the BLAS is
  limited to one thread (threadpoolctl) for the factorisation.
* float64 by default; float32 on request, with its error against float64 measured.
* Checks, stored with the result: relative residual ||K X - E|| / ||E||, the
  symmetry error of the stored block's c x c part, positive definiteness of that
  part (Cholesky), the 1-norm condition number of K (estimated in needle mode); warnings for nearly
  incompressible materials and large stiffness ratios.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from brachyprep.pipeline.adapters.sparsesolve import SymmetricFactor, inverse_block, inverse_columns
from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.stages.renumber import TetMesh
from brachyprep.pipeline.stages.template import TemplatePlacement
from brachyprep.runtime import fem
from brachyprep.runtime.errors import FemError
from brachyprep.runtime.tolerances import tol

__all__ = ["KinvConfig", "KinvResult", "kinv", "configure", "candidate_nodes", "solve_columns"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KinvConfig:
    materials: tuple[tuple[str, float, float], ...]  # material name, E (MPa), nu
    mode: str = "needle"
    dtype: str = "float64"
    element: str = "tet4"  # runtime.fem.ELEMENTS
    reach: float = 8.0
    # the support (scene "fixed"), for the 10-node element's edge nodes: which surfaces and volumes are held
    fixed_method: str = "box_faces"
    box_faces: tuple[str, ...] = ()
    held_structures: tuple[str, ...] = ()


def configure(scene: Scene) -> KinvConfig:
    mats = scene.get("materials")
    k = scene.get("kinv")
    return KinvConfig(
        materials=tuple((n, float(m["youngs_modulus"]), float(m["poissons_ratio"])) for n, m in sorted(mats.items())),
        mode=k["mode"],
        dtype=k["dtype"],
        element=k["element"],
        reach=float(k["reach"]),
        fixed_method=scene.get("fixed")["method"],
        box_faces=tuple(scene.get("fixed")["box_faces"]),
        held_structures=tuple(scene.get("fixed")["structures"]),
    )


def _held_sets(m: TetMesh, cfg: KinvConfig) -> tuple[np.ndarray, np.ndarray]:
    """The support as surfaces and volumes, for :func:`~brachyprep.runtime.fem.quadratic_fixed`: the
    triangles held (the held box faces' boundary triangles, or the patch's surface triangles) and the tets
    of the structures held rigidly."""
    faces = []
    if cfg.fixed_method == "box_faces":
        boundary = fem.boundary_faces(m.tets)
        for face in cfg.box_faces:
            ax = "xyz".index(face[0])
            plane = m.box[0 if face.endswith("min") else 1, ax]
            faces.append(boundary[np.all(np.abs(m.points[boundary, ax] - plane) <= tol.fixed_face, axis=1)])
    else:
        tri = dict(m.interfaces)[m.region_names[1]]
        faces.append(tri[np.isin(tri, m.fixed).all(axis=1)])
    names = [s for s in cfg.held_structures if s in m.region_names]
    held_tets = np.isin(m.region, [m.region_names.index(s) for s in names])
    return (np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)), held_tets


@dataclass(frozen=True)
class KinvResult:
    """K (CSR, constrained, N/mm), the stored K^-1 columns and their checks.

    block : (3n, 3c) float64/float32, mm/N: columns 3j..3j+2 are K^-1's columns of node nodes[j].
    """

    K: sp.csr_matrix
    fixed: np.ndarray
    mode: str
    element: str
    nodes: np.ndarray
    block: np.ndarray
    checks: dict
    seconds: float
    warnings: tuple[str, ...] = ()
    tets10: np.ndarray | None = None  # (k, 10) with element "tet10": corners, then edge nodes n + j

    def __getstate__(self) -> dict:
        """What the stage cache pickles: K as its upper triangle with 32-bit column indices (K is exactly
        symmetric, :func:`~brachyprep.runtime.fem.mirror_upper`), which takes the sample's entry from 23.7 to
        ~16 MiB before compression and its compression time with it."""
        state = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        U = fem.upper_triangle(self.K)
        indices = U.indices.astype(np.int32) if U.shape[1] < 2**31 else U.indices
        state["K"] = {"shape": tuple(U.shape), "data": U.data, "indices": indices, "indptr": U.indptr.astype(np.int64)}
        return state

    def __setstate__(self, state: dict) -> None:
        K = state["K"]
        if isinstance(K, dict):
            K = fem.mirror_upper(sp.csr_matrix((K["data"], K["indices"], K["indptr"]), shape=tuple(K["shape"])))
        for name, value in {**state, "K": K}.items():
            object.__setattr__(self, name, value)

    def summary(self) -> dict:
        return {
            "mode": self.mode,
            "element": self.element,
            "dtype": str(self.block.dtype),
            "columns": int(self.block.shape[1]),
            "nodes": int(len(self.nodes)),
            "block_mb": self.block.nbytes / 2**20,
            "seconds": self.seconds,
            **self.checks,
        }


def _rigidly_fixed(points: np.ndarray, nodes: np.ndarray) -> bool:
    """Do fully fixed ``nodes`` hold a body against all 6 rigid motions (3 non-collinear points)?"""
    if len(nodes) < 3:
        return False
    p = points[nodes] - points[nodes].mean(axis=0)
    s = np.linalg.svd(p, compute_uv=False)
    return bool(s[1] > tol.collinear_fixed * max(s[0], np.finfo(float).tiny))


def _components_without_fixed(m: TetMesh) -> list[str]:
    """Regions of parts of the mesh that the fixed nodes do not hold rigidly.

    Parts are the face-connected components of the tets (a part hanging on another by a
    node or an edge is a mechanism, not one body).  A part is held if the nodes it shares
    with the fixed nodes or with already-held parts include 3 non-collinear points
    (fewer leave rigid motions free: K is singular); held parts hold their neighbours.
    """
    from scipy.sparse.csgraph import connected_components

    t = m.tets
    k = len(t)
    faces = np.sort(t[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    owner = np.repeat(np.arange(k), 4)
    _, inv, cnt = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    shared = cnt[inv[order]] == 2
    a, b = owner[order][shared][0::2], owner[order][shared][1::2]
    g = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(k, k))
    ncomp, label = connected_components(g, directed=False)
    comp_nodes = [np.unique(t[label == c]) for c in range(ncomp)]
    held_nodes = np.zeros(len(m.points), bool)
    held_nodes[m.fixed] = True
    held = np.zeros(ncomp, bool)
    changed = True
    while changed:
        changed = False
        for c in np.nonzero(~held)[0]:
            if _rigidly_fixed(m.points, comp_nodes[c][held_nodes[comp_nodes[c]]]):
                held[c] = True
                held_nodes[comp_nodes[c]] = True
                changed = True
    bad = sorted({m.region_names[r] for c in np.nonzero(~held)[0] for r in np.unique(m.region[label == c])})
    return bad


def candidate_nodes(m: TetMesh, cfg: KinvConfig, placement: TemplatePlacement | None = None) -> np.ndarray:
    """Nodes within ``reach`` (mm, in-plane; planned holes: ``reach`` + the hole spacing) of a template
    path that crosses the first structure (or of a planned hole's path), from the box's entry face to
    ``reach`` beyond that structure's base."""
    target = m.region_names[1]
    tri = dict(m.interfaces)[target]
    tp = m.points[np.unique(tri)]
    if placement is None:
        raise FemError("kinv.mode = needle needs the template placement")
    holes = np.array(list(placement.target_xy().values()))
    if len(holes) == 0:
        raise FemError(f"kinv.mode = needle: no template hole lies over structure '{target}'")
    from scipy.spatial import cKDTree

    # Planned holes (template.holes) stand alone: around every hole of the full template a footprint's
    # tail beyond `reach` falls on its neighbours' corridors, so planned ones get a hole spacing more
    # (on the sample, C3, D4, E3 planned with the reach alone: up to 17 % of D4's footprint fell on nodes
    # without columns; D4, E3 with the spacing added: 0.46 %, the full template's corridors 0.14 %).
    reach = cfg.reach + (placement.grid.spacing if placement.planned else 0.0)
    d, _ = cKDTree(holes).query(m.points[:, :2])
    sel = (d <= reach) & (m.points[:, 2] <= tp[:, 2].max() + cfg.reach)
    sel[m.fixed] = False
    return np.nonzero(sel)[0]


def solve_columns(K: sp.csr_matrix, nodes: np.ndarray) -> tuple[np.ndarray, SymmetricFactor]:
    """(3n, 3c) columns of K^-1 for the given nodes, and the factor (its ``solve`` applies K^-1).

    One sparse factorisation with the nodes' dofs ordered last, then one supernodal back
    substitution over the unit right-hand sides, a memory slab at a time
    (:func:`brachyprep.pipeline.adapters.sparsesolve.inverse_block`, which says why; the stage calls
    that directly, to keep only the corner rows and estimate the residual).
    """
    return inverse_columns(K, fem.node_dofs(nodes))


def dense_inverse(K: sp.csr_matrix, max_threaded_rows: int = tol.dense_threaded_rows) -> np.ndarray:
    """(3n, 3n) K^-1 by dense Cholesky (potrf) and inverse from the factor (potri), in place.

    K must be symmetric positive definite (it is, once constrained); otherwise FemError.
    Above ``max_threaded_rows`` rows the BLAS runs on one thread (see module doc).
    """
    from scipy.linalg import lapack
    from threadpoolctl import threadpool_limits

    n = K.shape[0]
    A = np.asfortranarray(K.toarray())
    limit = 1 if n > max_threaded_rows else None
    if limit:
        log.info("kinv: %d rows > %d: dense Cholesky on one BLAS thread", n, max_threaded_rows)
    with threadpool_limits(limits=limit, user_api="blas"):
        c, info = lapack.dpotrf(A, lower=True, overwrite_a=True, clean=False)
        if info != 0:
            raise FemError(
                f"K is not positive definite (Cholesky failed at row {info})",
                hint="check the materials (E > 0, nu < 0.5) and the fixed nodes",
            )
        X, info = lapack.dpotri(c, lower=True, overwrite_c=True)
    if info != 0:
        raise FemError(f"K^-1 from the Cholesky factor failed (LAPACK info {info})")
    # potri fills the lower triangle; mirror it in blocks (no n^2 index arrays)
    b = tol.kinv_solve_chunk
    for a in range(0, n, b):
        e = min(a + b, n)
        blk = X[a:e, a:e]
        blk[:] = np.tril(blk) + np.tril(blk, -1).T
        X[a:e, e:] = X[e:, a:e].T
    return X


def residual_columns(m: int, most: int = tol.kinv_residual_columns) -> np.ndarray:
    """The columns the residual is measured on: all ``m`` up to ``most``, else ``most`` evenly spread
    from the first to the last (every column comes from the same factor and the same panel products, so a
    spread sample finds a bad factor; K X over all 2,499 columns of a CT-sized patient took 21 s)."""
    if m <= most:
        return np.arange(m)
    return np.unique(np.linspace(0, m - 1, most).round().astype(np.int64))


def _residual(K: sp.csr_matrix, X: np.ndarray, dofs: np.ndarray, chunk: int = tol.kinv_solve_chunk) -> float:
    """||K X - E|| / ||E|| (E the unit columns at dofs), chunked, over :func:`residual_columns`."""
    sq = 0.0
    cols = residual_columns(len(dofs))
    for a in range(0, len(cols), chunk):
        c = cols[a : a + chunk]
        R = K @ np.ascontiguousarray(X[:, c])
        R[dofs[c], np.arange(len(c))] -= 1.0
        sq += float(np.sum(R * R))
    return float(np.sqrt(sq) / np.sqrt(len(cols)))


@register_stage("kinv", inputs=("renumber", "template"), configure=configure, version="8")
def kinv(m: TetMesh, placement: TemplatePlacement, cfg: KinvConfig) -> KinvResult:
    """Constrained stiffness K and the needed columns of K^-1, with residual and conditioning checks."""
    t0 = time.perf_counter()
    warnings: list[str] = []
    mats = {name: (E, nu) for name, E, nu in cfg.materials}
    E = np.array([mats[mats_name][0] for mats_name in m.region_materials])[m.region]
    nu = np.array([mats[mats_name][1] for mats_name in m.region_materials])[m.region]
    floating = _components_without_fixed(m)
    if floating:
        raise FemError(
            f"region(s) {', '.join(floating)} are not held: fewer than 6 independent constraints "
            "(no fixed nodes, or a part hanging on the rest by a node or an edge)",
            hint="fix nodes on them (fixed.method), mesh them as one body with their neighbour, or leave them out of "
            "the scene",
        )
    used_E = np.unique(E)
    if used_E.max() / used_E.min() > tol.stiffness_ratio_warn:
        warnings.append(
            f"stiffness ratio {used_E.max() / used_E.min():.3g} between regions: K is ill-conditioned; check the "
            "residual"
        )
    if nu.max() >= tol.nearly_incompressible and cfg.element == "tet4":
        warnings.append(
            f"Poisson's ratio {nu.max():g}: linear tetrahedra lock when nearly incompressible (too stiff); the "
            'residual is still checked; kinv.element = "tet4-anp" averages the volumetric strain against it'
        )
    tets10 = None
    fixed = m.fixed
    if cfg.element == "tet4-anp":
        K_free = fem.assemble_stiffness_anp(m.points, m.tets, E, nu, m.region)
    elif cfg.element == "tet10":
        points10, tets10 = fem.quadratic_mesh(m.points, m.tets)
        fixed = fem.quadratic_fixed(tets10, m.fixed, *_held_sets(m, cfg))
        K_free = fem.assemble_stiffness_tet10(points10, tets10, E, nu)
    else:
        K_free = fem.assemble_stiffness(m.points, m.tets, E, nu)
    K = fem.mirror_upper(fem.apply_dirichlet(K_free, fixed))  # exactly symmetric: the bundle stores its upper half
    if cfg.mode == "full" and tets10 is None:
        nodes = np.arange(len(m.points))
        X = dense_inverse(K)
        # exact 1-norm condition number: the whole inverse is at hand
        cond = float(spla.norm(K, 1) * np.abs(X).sum(axis=0).max())
        # potrf succeeding proves K (hence K^-1) positive definite; potri + mirroring makes X symmetric
        sym, pd, method = 0.0, True, "dense Cholesky + potri"
        residual = _residual(K, X, fem.node_dofs(nodes))
        residual_on = f"{len(residual_columns(X.shape[1]))} columns"
    else:
        # tet10: only corner columns are ever needed (the needle touches corners); "full" means all of them
        nodes = np.arange(len(m.points)) if cfg.mode == "full" else candidate_nodes(m, cfg, placement)
        # only the corner rows are kept (the needle touches corners); the residual is estimated inside,
        # on whole columns, from random combinations of them
        dofs = fem.node_dofs(nodes)
        solved = inverse_block(K, dofs, np.arange(3 * len(m.points)))
        X, lu, residual = solved.X, solved.factor, solved.residual
        residual_on = f"{solved.probes} random combinations of all {X.shape[1]} columns"
        inv_op = spla.LinearOperator(K.shape, matvec=lu.solve, rmatvec=lu.solve, dtype=float)
        cond = float(spla.onenormest(K) * spla.onenormest(inv_op))
        method = "sparse LU (SuperLU), wanted dofs last, panel back substitution" + (
            ", 10-node K, corner rows kept" if tets10 is not None else ""
        )
        Xcc = X[fem.node_dofs(nodes)]
        sym = float(np.linalg.norm(Xcc - Xcc.T) / np.linalg.norm(Xcc))
        try:
            np.linalg.cholesky(0.5 * (Xcc + Xcc.T))
            pd = True
        except np.linalg.LinAlgError:
            pd = False
    if not np.all(np.isfinite(X)):
        raise FemError("K^-1 has non-finite entries: the system is singular", hint="check fixed nodes and materials")
    if residual > tol.kinv_residual:
        warnings.append(f"K^-1 relative residual {residual:.2e} exceeds {tol.kinv_residual:.0e}")
    checks = {
        "method": method,
        "residual": residual,
        "residual_over": residual_on,
        "symmetry_error": sym,
        "positive_definite": pd,
        "condition_estimate": cond,
    }
    block = X  # corner rows (see the module docstring)
    if cfg.dtype == "float32":
        exact = block
        block = block.astype(np.float32)
        checks["float32_relative_error"] = float(np.linalg.norm(block - exact) / np.linalg.norm(exact))
    seconds = time.perf_counter() - t0
    log.info(
        "kinv: %s mode, %d columns, residual %.2e, cond ~%.2e, %.2f s", cfg.mode, X.shape[1], residual, cond, seconds
    )
    return KinvResult(
        K=K,
        fixed=fixed,
        mode=cfg.mode,
        element=cfg.element,
        nodes=nodes,
        block=block,
        checks=checks,
        seconds=seconds,
        warnings=tuple(warnings),
        tets10=tets10,
    )
