"""Accuracy against analytic solutions: the element formulations of :mod:`brachyprep.runtime.fem` on
problems whose exact answer is known (references we did not write: elasticity textbooks).

* **Lamé's thick sphere**: a hollow sphere (radii a < b), internal pressure p, free outside.  The
  exact radial displacement is u_r(r) = p a^3 / (E (b^3 - a^3)) [(1 - 2 nu) r + (1 + nu) b^3 / (2 r^2)]
  (Timoshenko & Goodier, Theory of Elasticity, sec. 141).  One octant is meshed by gmsh with
  symmetry (roller) conditions on its three planes; the pressure is a consistent load on the inner
  surface's triangles.  As nu -> 0.5 the exact field stays finite while linear tets lock.

``python -m brachyprep.benchmarks.accuracy`` prints the table (element x nu x h) with the time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from brachyprep.benchmarks.common import machine_info, table
from brachyprep.runtime import fem
from brachyprep.runtime.geometry import right_handed

__all__ = ["sphere_octant", "lame_sphere_error", "lame_displacement"]


def sphere_octant(a: float, b: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """gmsh mesh of the octant x, y, z >= 0 of the shell a <= r <= b at element size h (mm):
    (points (n, 3), right-handed tets (k, 4), inner-surface triangles (t, 3))."""
    import gmsh

    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("octant")
        occ = gmsh.model.occ
        shell, _ = occ.cut([(3, occ.addSphere(0, 0, 0, b))], [(3, occ.addSphere(0, 0, 0, a))])
        box = occ.addBox(0, 0, 0, b * 1.1, b * 1.1, b * 1.1)
        vol, _ = occ.intersect(shell, [(3, box)])
        occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMin", h)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)
        gmsh.model.mesh.generate(3)
        gmsh.model.mesh.optimize("Netgen")
        tags, coords, _ = gmsh.model.mesh.getNodes()
        pts = coords.reshape(-1, 3)
        index = {int(t): i for i, t in enumerate(tags)}
        _, _, nodes = gmsh.model.mesh.getElements(3)
        tets = np.array([index[int(t)] for t in nodes[0]], np.int64).reshape(-1, 4)
        _, _, tri = gmsh.model.mesh.getElements(2)
        tris = np.array([index[int(x)] for x in tri[0]], np.int64).reshape(-1, 3)
    finally:
        gmsh.finalize()
    used = np.unique(tets)
    remap = np.full(len(pts), -1, np.int64)
    remap[used] = np.arange(len(used))
    tets, _ = right_handed(pts[used], remap[tets], degenerate=0.0)
    on_a = np.abs(np.linalg.norm(pts[tris], axis=2) - a).max(axis=1) < 1e-6 * b  # the inner spherical face
    return pts[used], tets, remap[tris[on_a]]


def lame_displacement(r: np.ndarray, a: float, b: float, E: float, nu: float, p: float) -> np.ndarray:
    """Exact radial displacement (mm) of Lamé's thick sphere at radii r (mm)."""
    return p * a**3 / (E * (b**3 - a**3)) * ((1 - 2 * nu) * r + (1 + nu) * b**3 / (2 * r**2))


def lame_sphere_error(
    element: str,
    nu: float,
    h: float,
    *,
    a: float = 10.0,
    b: float = 20.0,
    E: float = 0.06,
    p: float = 1e-3,
    mesh: tuple | None = None,
) -> dict:
    """Relative L2 error (over the nodes) of the displacement of ``element`` against Lamé's solution,
    the ratio of the computed to the exact inner-wall displacement, node count and solve seconds."""
    pts, tets, inner = mesh if mesh is not None else sphere_octant(a, b, h)
    n = len(pts)
    t0 = time.perf_counter()
    E_e, nu_e = np.full(len(tets), E), np.full(len(tets), nu)
    K = (
        fem.assemble_stiffness(pts, tets, E_e, nu_e)
        if element == "tet4"
        else fem.assemble_stiffness_anp(pts, tets, E_e, nu_e)
    )
    f = np.zeros((n, 3))
    q = pts[inner]
    normal = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]) / 2.0  # area-weighted, either sign
    centre = q.mean(axis=1)
    normal *= np.sign(np.einsum("ij,ij->i", normal, centre))[:, None]  # radially outward: p pushes the wall out
    np.add.at(f, inner, np.repeat(p * normal[:, None, :] / 3.0, 3, axis=1))
    tol_plane = 1e-6 * b
    held = np.concatenate([3 * np.flatnonzero(np.abs(pts[:, d]) < tol_plane) + d for d in range(3)])
    free = np.setdiff1d(np.arange(3 * n), held)
    u = np.zeros(3 * n)
    u[free] = spla.spsolve(sp.csc_matrix(K[free][:, free]), f.ravel()[free])
    seconds = time.perf_counter() - t0
    u = u.reshape(-1, 3)
    r = np.linalg.norm(pts, axis=1)
    exact = lame_displacement(r, a, b, E, nu, p)[:, None] * pts / r[:, None]
    err = float(np.linalg.norm(u - exact) / np.linalg.norm(exact))
    wall = np.unique(inner)
    ratio = float(
        np.mean(np.einsum("ij,ij->i", u[wall], pts[wall] / r[wall, None])) / lame_displacement(a, a, b, E, nu, p)
    )
    return {
        "element": element,
        "nu": nu,
        "h_mm": h,
        "nodes": n,
        "error_rel_l2": err,
        "inner_wall_ratio": ratio,
        "seconds": seconds,
    }


def sample_errors(held_faces: tuple[str, ...] = ("zmin", "zmax", "ymin"), refine: int = 1) -> list[dict]:
    """The sample with the box faces held, built with each element: the relative L2 error of the
    displacement over the prostate's nodes under the bench's 27 loads (median, worst) and its
    amplitude, against scikit-fem's P2 on the same mesh refined ``refine`` times (the reference), and
    P2 on the same mesh against that reference.  Also each one's seconds."""
    import tempfile
    from pathlib import Path

    from brachyprep.benchmarks.report import reference_displacements
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
    from brachyprep.samples.generate import sample_dir

    fields, seconds, dofs = {}, {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for element in fem.ELEMENTS:
            over = {"kinv": {"element": element}, "fixed": {"method": "box_faces", "box_faces": list(held_faces)}}
            r = build(sample_dir(), outdir=Path(tmp) / element, scene_overrides=over)
            seconds[element] = r.records["kinv"].seconds
            with open_bundle(r.outdir / BUNDLE_FILE_NAME) as b:
                fields[element] = reference_displacements(b)
                dofs[element] = 3 * len(b.points) - 3 * len(b.read("/fem/fixed_nodes"))
                pro = np.unique(b.tets[b.region == b.region_names.index("prostate")])
                if element == "tet4":
                    for level in (0, refine):
                        t0 = time.perf_counter()
                        fields[f"p2/{level}"], dofs[f"p2/{level}"] = p2_reference(b, held_faces, refine=level)
                        seconds[f"p2/{level}"] = time.perf_counter() - t0
    ref = fields[f"p2/{refine}"][:, pro].reshape(27, -1)
    rows = []
    for name, label in (("tet4", "tet4"), ("tet4-anp", "tet4-anp"), ("p2/0", "P2 (scikit-fem), same mesh")):
        u = fields[name][:, pro].reshape(27, -1)
        err = np.linalg.norm(u - ref, axis=1) / np.linalg.norm(ref, axis=1)
        amp = np.linalg.norm(u, axis=1) / np.linalg.norm(ref, axis=1)
        rows.append(
            {
                "element": label,
                "dofs": dofs[name],
                "error_median": float(np.median(err)),
                "error_max": float(err.max()),
                "amplitude": float(np.median(amp)),
                "seconds": seconds[name],
            }
        )
    rows.append(
        {
            "element": f"reference: P2 (scikit-fem), mesh refined {refine}x",
            "dofs": dofs[f"p2/{refine}"],
            "error_median": 0.0,
            "error_max": 0.0,
            "amplitude": 1.0,
            "seconds": seconds[f"p2/{refine}"],
        }
    )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="7,4,2.5", help="element sizes h, mm")
    ap.add_argument("--nus", default="0.3,0.45,0.49,0.499")
    ap.add_argument(
        "--sample", action="store_true", help="also the sample against a P2 reference (scikit-fem; ~11 min)"
    )
    args = ap.parse_args(argv)
    print(machine_info())
    rows = []
    for h in (float(x) for x in args.sizes.split(",")):
        mesh = sphere_octant(10.0, 20.0, h)
        for nu in (float(x) for x in args.nus.split(",")):
            for element in fem.ELEMENTS:
                r = lame_sphere_error(element, nu, h, mesh=mesh)
                rows.append([element, nu, h, r["nodes"], r["error_rel_l2"], r["inner_wall_ratio"], r["seconds"]])
    print("Lamé thick sphere, a = 10 mm, b = 20 mm, E = 0.06 MPa, p = 1e-3 MPa; octant with symmetry planes")
    print(
        table(
            [
                "element",
                "nu",
                "h mm",
                "nodes",
                "error (rel. L2 over nodes)",
                "inner wall u / exact",
                "assemble + solve s",
            ],
            rows,
        )
    )
    if args.sample:
        rows = sample_errors()
        print(
            "\nThe sample, box faces zmin, zmax, ymin held, nu 0.49: displacement over the prostate's nodes under the "
            "bench's 27 loads against P2 on the mesh refined once (seconds: K^-1 stage, or the P2 solve)"
        )
        print(
            table(
                ["element", "dofs", "error median", "error worst", "amplitude / reference", "s"],
                [
                    [r["element"], r["dofs"], r["error_median"], r["error_max"], r["amplitude"], r["seconds"]]
                    for r in rows
                ],
            )
        )
    return 0


def _parents(x: np.ndarray, points: np.ndarray, tets: np.ndarray, k: int = 48) -> np.ndarray:
    """For points x (m, 3) strictly inside the tets (e.g. the centroids of refined children), the
    containing tet of each (its k nearest tet centroids are tried)."""
    from scipy.spatial import cKDTree

    from brachyprep.runtime.geometry import inverse_jacobians, weights

    inv = inverse_jacobians(points[tets])
    _, cand = cKDTree(points[tets].mean(axis=1)).query(x, k=min(k, len(tets)))
    best = np.full(len(x), -1, np.int64)
    score = np.full(len(x), -np.inf)
    for j in range(cand.shape[1]):
        c = cand[:, j]
        w = weights(inv[c], points[tets[c, 0]], x).min(axis=1)
        better = w > score
        best[better], score[better] = c[better], w[better]
    for i in np.flatnonzero(score < -1e-9):  # a long tet whose centroid is not among the nearest: all tets
        w = weights(inv, points[tets[:, 0]], x[i]).min(axis=1)
        best[i], score[i] = int(np.argmax(w)), float(w.max())
    if np.any(score < -1e-9):
        raise RuntimeError("a refined element's centroid lies in no parent tet")
    return best


def p2_reference(b, held_faces: tuple[str, ...], refine: int = 0) -> tuple[np.ndarray, int]:
    """An independent reference for the sample: scikit-fem's quadratic (P2, 10-node) tets on the
    bundle's mesh (refined ``refine`` times), the same materials, the box faces ``held_faces`` held
    (every dof on them) and the same 27 loads as :func:`brachyprep.benchmarks.report.reference_displacements`
    (each its Gaussian force density as a body force, LOAD_N in total).  Returns the displacements
    (loads, n, 3) at the bundle's own nodes and the number of dofs."""
    import scipy.sparse.linalg as spla
    from skfem import (
        Basis,
        BilinearForm,
        ElementTetP1,
        ElementTetP2,
        ElementVector,
        Functional,
        LinearForm,
        MeshTet,
        asm,
    )
    from skfem.helpers import ddot, dot, sym_grad, trace

    from brachyprep.benchmarks.report import LOAD_N, LOAD_SIGMA, load_centres

    pts, tets = b.points, b.tets
    E_r, nu_r = b.read("/regions/youngs_modulus").astype(float), b.read("/regions/poissons_ratio").astype(float)
    mesh = MeshTet(pts.T.copy(), tets.T.copy())
    for _ in range(refine):
        mesh = mesh.refined()
    region = b.region[_parents(mesh.p[:, mesh.t].mean(axis=1).T, pts, tets)] if refine else b.region
    lam_r, mu_r = fem.lame(E_r, nu_r)
    basis = Basis(mesh, ElementVector(ElementTetP2()), intorder=4)
    nqp = basis.X.shape[1]
    lam = np.repeat(lam_r[region][:, None], nqp, axis=1)
    mu = np.repeat(mu_r[region][:, None], nqp, axis=1)

    @BilinearForm
    def elasticity(u, v, w):
        eps = sym_grad(u)
        return ddot(2.0 * w["mu"] * eps + w["lam"] * trace(eps) * np.eye(3)[:, :, None, None], sym_grad(v))

    K = asm(elasticity, basis, lam=lam, mu=mu)
    box = b.read("/mesh/box")
    side = {"xmin": (0, 0), "xmax": (0, 1), "ymin": (1, 0), "ymax": (1, 1), "zmin": (2, 0), "zmax": (2, 1)}

    def on_held(x):
        tol = 1e-6 * np.ptp(box)
        return np.any([np.abs(x[ax] - box[end, ax]) < tol for ax, end in (side[f] for f in held_faces)], axis=0)

    held = basis.get_dofs(mesh.facets_satisfying(on_held, boundaries_only=True)).flatten()
    scalar = Basis(mesh, ElementTetP1(), intorder=4)
    F = []
    for c in load_centres(b):

        def density(x, c=c):
            return np.exp(-sum((x[i] - c[i]) ** 2 for i in range(3)) / (2 * LOAD_SIGMA**2))

        total = asm(Functional(lambda w: density(w.x)), scalar)
        for axis in range(3):

            @LinearForm
            def load(v, w, axis=axis):
                f = np.zeros((3,) + w.x.shape[1:])
                f[axis] = LOAD_N * density(w.x) / total
                return dot(f, v)

            F.append(asm(load, basis))
    F = np.stack(F, axis=1)
    interior = np.setdiff1d(np.arange(basis.N), held)
    lu = spla.splu(K[interior][:, interior].tocsc())
    U = np.zeros((basis.N, F.shape[1]))
    U[interior] = lu.solve(F[interior])
    vertex = basis.nodal_dofs[:, : len(pts)]  # the bundle's nodes are the first mesh vertices (refined too)
    return np.stack([U[vertex.T, j] for j in range(F.shape[1])]), int(len(interior))


if __name__ == "__main__":
    raise SystemExit(main())
