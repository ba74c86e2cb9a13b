"""Accuracy against analytic solutions: the element formulations of :mod:`brachyprep.runtime.fem` on
problems whose exact answer is known (references we did not write: elasticity textbooks).

* **Lamé's thick sphere**: a hollow sphere (radii a < b), internal pressure p, free outside.  The
  exact radial displacement is u_r(r) = p a^3 / (E (b^3 - a^3)) [(1 - 2 nu) r + (1 + nu) b^3 / (2 r^2)]
  (Timoshenko & Goodier, Theory of Elasticity, sec. 141).  One octant is meshed by gmsh with
  symmetry (roller) conditions on its three planes; the pressure is a consistent load on the inner
  surface's triangles.  As nu -> 0.5 the exact field stays finite while linear tets lock.  For
  ``tet10`` the edge nodes on the spheres are moved onto them (curved, isoparametric elements, a
  27-point conical Gauss rule) and the pressure is integrated over the 6-node inner faces.
* **A cantilever under its own weight**: a 100 x 10 x 10 mm beam clamped at x = 0, a uniform body
  force q per length in -y.  Timoshenko's beam theory gives the tip deflection
  q L^4 / (8 E I) + q L^2 / (2 kappa G A), kappa = 10 (1 + nu) / (12 + 11 nu) (Cowper 1966).  Beam
  theory is not 3D elasticity at a fully clamped root (the clamp holds the section's Poisson
  contraction and warping, more so as nu -> 0.5), so the ratio converges to slightly under 1 (tet10:
  0.99 at nu = 0.3, about 0.96 at 0.49-0.499 at h = 2.5 mm); it shows locking (a ratio far below
  that), not the last per cent.  Meshed as a structured block of Kuhn tets (6 per cube).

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
from brachyprep.runtime.fem import conical_rule
from brachyprep.runtime.geometry import right_handed

__all__ = ["sphere_octant", "lame_sphere_error", "lame_displacement", "cantilever_error", "conical_rule"]


def _stiffness(element: str, pts: np.ndarray, tets: np.ndarray, E: np.ndarray, nu: np.ndarray, rule=None):
    if element == "tet4":
        return fem.assemble_stiffness(pts, tets, E, nu)
    if element == "tet4-anp":
        return fem.assemble_stiffness_anp(pts, tets, E, nu)
    return fem.assemble_stiffness_tet10(pts, tets, E, nu, **({"rule": rule} if rule is not None else {}))


def _pressure_tri6(p10: np.ndarray, tri6: np.ndarray, p: float, n_points: int) -> np.ndarray:
    """(N, 3) consistent nodal forces of a pressure p (MPa) pushing radially outwards on 6-node
    triangles (corners 0-2, edge nodes 01, 12, 02), by a 16-point Duffy rule."""
    x, w = np.polynomial.legendre.leggauss(4)
    x, w = 0.5 * (x + 1), 0.5 * w
    u, v = (a.ravel() for a in np.meshgrid(x, x, indexing="ij"))
    wq = np.outer(w, w).ravel() * (1 - u)
    s, t = u, v * (1 - u)
    L = np.stack([1 - s - t, s, t], axis=1)
    N = np.concatenate([L * (2 * L - 1), 4 * np.stack([L[:, 0] * L[:, 1], L[:, 1] * L[:, 2], L[:, 0] * L[:, 2]], 1)], 1)
    dL = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])  # dL / d(s, t)
    dN = np.zeros((len(s), 6, 2))
    for a in range(3):
        dN[:, a] = (4 * L[:, a] - 1)[:, None] * dL[a]
    for j, (a, b) in enumerate(((0, 1), (1, 2), (0, 2))):
        dN[:, 3 + j] = 4 * (L[:, a, None] * dL[b] + L[:, b, None] * dL[a])
    X = p10[tri6]  # (t, 6, 3)
    xs, xt = np.einsum("tai,qa->tqi", X, dN[:, :, 0]), np.einsum("tai,qa->tqi", X, dN[:, :, 1])
    nA = np.cross(xs, xt)  # area-weighted normal at each point
    xq = np.einsum("tai,qa->tqi", X, N)
    nA *= np.sign(np.einsum("tqi,tqi->tq", nA, xq))[..., None]  # radially outward
    f = np.zeros((n_points, 3))
    np.add.at(f, tri6, p * np.einsum("q,qa,tqi->tai", wq, N, nA))
    return f


def sphere_octant(a: float, b: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """gmsh mesh of the octant x, y, z >= 0 of the shell a <= r <= b at element size h (mm):
    (points (n, 3), right-handed tets (k, 4), inner-surface triangles (t, 3))."""
    import gmsh

    from brachyprep.pipeline.adapters.gmshio import keep_signal_dispositions

    with keep_signal_dispositions():  # gmsh resets SIGPIPE and SIGINT to the default: keep Python's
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
    if element == "tet10":
        p10, t10 = fem.quadratic_mesh(pts, tets)
        r10 = np.linalg.norm(p10, axis=1)
        rc = np.linalg.norm(pts, axis=1)
        for radius in (a, b):  # edge nodes of edges on a sphere go onto it: curved faces
            on = np.zeros(len(p10), bool)
            on[:n] = np.abs(rc - radius) < 1e-6 * b
            edge_on = on[t10[:, fem.TET10_EDGES[:, 0]]] & on[t10[:, fem.TET10_EDGES[:, 1]]]
            mids = np.unique(t10[:, 4:][edge_on])
            p10[mids] *= (radius / r10[mids])[:, None]
        K = _stiffness(element, p10, t10, E_e, nu_e, rule=conical_rule(3))
        mid6 = fem.edge_nodes(tets, n, inner[:, [[0, 1], [1, 2], [0, 2]]].reshape(-1, 2))[0].reshape(-1, 3)
        tri6 = np.concatenate([inner, mid6], axis=1)
        f = _pressure_tri6(p10, tri6, p, len(p10))
        nodes = p10
    else:
        K = _stiffness(element, pts, tets, E_e, nu_e)
        f = np.zeros((n, 3))
        q = pts[inner]
        normal = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]) / 2.0  # area-weighted, either sign
        centre = q.mean(axis=1)
        normal *= np.sign(np.einsum("ij,ij->i", normal, centre))[:, None]  # radially outward: p pushes the wall out
        np.add.at(f, inner, np.repeat(p * normal[:, None, :] / 3.0, 3, axis=1))
        nodes = pts
    tol_plane = 1e-6 * b
    held = np.concatenate([3 * np.flatnonzero(np.abs(nodes[:, d]) < tol_plane) + d for d in range(3)])
    free = np.setdiff1d(np.arange(3 * len(nodes)), held)
    u = np.zeros(3 * len(nodes))
    u[free] = spla.spsolve(sp.csc_matrix(K[free][:, free]), f.ravel()[free])
    seconds = time.perf_counter() - t0
    u = u.reshape(-1, 3)[:n]  # the corner nodes: the same points for every element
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


def cantilever_error(
    element: str, nu: float, h: float, *, length: float = 100.0, side: float = 10.0, E: float = 0.06, q: float = 1e-4
) -> dict:
    """Tip deflection of a cantilever under its own weight (q N/mm along the beam, -y) against
    Timoshenko's beam theory (module docstring): the ratio computed / exact, nodes, seconds."""
    from brachyprep.runtime.geometry import right_handed

    nx, ns = max(1, round(length / h)), max(1, round(side / h))
    axes = [np.linspace(0, length, nx + 1), np.linspace(0, side, ns + 1), np.linspace(0, side, ns + 1)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(len(g)).reshape(nx + 1, ns + 1, ns + 1)
    c = np.stack(
        [idx[i : i + nx, j : j + ns, k : k + ns].ravel() for i in (0, 1) for j in (0, 1) for k in (0, 1)], axis=1
    )
    paths = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))
    tets, _ = right_handed(g, np.concatenate([c[:, list(pth)] for pth in paths]), degenerate=0.0)
    t0 = time.perf_counter()
    E_e, nu_e = np.full(len(tets), E), np.full(len(tets), nu)
    pts, cells = (fem.quadratic_mesh(g, tets)) if element == "tet10" else (g, tets)
    K = _stiffness(element, pts, cells, E_e, nu_e)
    f = np.zeros((len(pts), 3))
    f[:, 1] = -fem.consistent_load(pts, cells, lambda x: np.full(len(x), q / side**2))
    held = fem.node_dofs(np.flatnonzero(pts[:, 0] < 1e-9))
    free = np.setdiff1d(np.arange(3 * len(pts)), held)
    u = np.zeros(3 * len(pts))
    u[free] = spla.spsolve(sp.csc_matrix(K[free][:, free]), f.ravel()[free])
    seconds = time.perf_counter() - t0
    tip = np.abs(g[:, 0] - length) < 1e-9  # the tip face's corner nodes
    deflection = -float(u.reshape(-1, 3)[: len(g)][tip, 1].mean())
    inertia, area, G = side**4 / 12.0, side**2, E / (2 * (1 + nu))
    kappa = 10 * (1 + nu) / (12 + 11 * nu)
    exact = q * length**4 / (8 * E * inertia) + q * length**2 / (2 * kappa * G * area)
    return {
        "element": element,
        "nu": nu,
        "h_mm": h,
        "nodes": len(pts),
        "tip_ratio": deflection / exact,
        "seconds": seconds,
    }


def sample_errors(refine: int = 1) -> list[dict]:
    """The sample at its default support (box faces zmin, zmax, ymin and the rectum held), built with
    each element: the relative L2 error of the displacement over the prostate's nodes under the bench's
    27 loads (median, worst) and its amplitude, against scikit-fem's P2 on the same mesh refined
    ``refine`` times (the reference), and scikit-fem's P2 on the same mesh against that reference
    (the support's convergence under refinement).  Also each one's seconds."""
    import tempfile
    from pathlib import Path

    from brachyprep.benchmarks.report import reference_displacements
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
    from brachyprep.samples.generate import sample_dir

    fields, seconds, dofs = {}, {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for element in fem.ELEMENTS:
            r = build(sample_dir(), outdir=Path(tmp) / element, scene_overrides={"kinv": {"element": element}})
            seconds[element] = r.records["kinv"].seconds
            with open_bundle(r.outdir / BUNDLE_FILE_NAME) as b:
                fields[element] = reference_displacements(b)
                dofs[element] = b.K().shape[0] - 3 * len(b.read("/fem/fixed_nodes"))
                pro = np.unique(b.tets[b.region == b.region_names.index("prostate")])
                if element == "tet4":
                    support = r.artifacts["mesh"].surface_report["support"]
                    for level in (0, refine):
                        t0 = time.perf_counter()
                        fields[f"p2/{level}"], dofs[f"p2/{level}"] = p2_reference(
                            b, tuple(support["faces"]), tuple(support["structures"]), refine=level
                        )
                        seconds[f"p2/{level}"] = time.perf_counter() - t0
    ref = fields[f"p2/{refine}"][:, pro].reshape(27, -1)
    rows = []
    for name, label in (
        ("tet4", "tet4"),
        ("tet4-anp", "tet4-anp"),
        ("tet10", "tet10"),
        ("p2/0", "P2 (scikit-fem), same mesh"),
    ):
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
    same = fields["p2/0"][:, pro].reshape(27, -1)
    ours = fields["tet10"][:, pro].reshape(27, -1)
    rows.append(
        {
            "element": "tet10 against P2 (scikit-fem) on the same mesh (two implementations of one element)",
            "dofs": dofs["tet10"],
            "error_median": float(np.median(np.linalg.norm(ours - same, axis=1) / np.linalg.norm(same, axis=1))),
            "error_max": float(np.max(np.linalg.norm(ours - same, axis=1) / np.linalg.norm(same, axis=1))),
            "amplitude": float(np.median(np.linalg.norm(ours, axis=1) / np.linalg.norm(same, axis=1))),
            "seconds": float("nan"),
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
    ap.add_argument("--beam-sizes", default="5,2.5", help="cantilever element sizes h, mm")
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
    rows = []
    for h in (float(x) for x in args.beam_sizes.split(",")):
        for nu in (float(x) for x in args.nus.split(",")):
            for element in fem.ELEMENTS:
                r = cantilever_error(element, nu, h)
                rows.append([element, nu, h, r["nodes"], r["tip_ratio"], r["seconds"]])
    print(
        "\nCantilever under its own weight, 100 x 10 x 10 mm, E = 0.06 MPa, clamped at x = 0, against Timoshenko's "
        "beam (about 1 % itself)"
    )
    print(table(["element", "nu", "h mm", "nodes", "tip deflection / beam theory", "assemble + solve s"], rows))
    if args.sample:
        rows = sample_errors()
        print(
            "\nThe sample at its default support (box faces zmin, zmax, ymin and the rectum held), nu 0.49: "
            "displacement over the prostate's nodes under the bench's 27 loads against P2 on the mesh refined once "
            "(seconds: K^-1 stage, or the P2 solve)"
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


def _p2_system(b, held_faces: tuple[str, ...], held_structures: tuple[str, ...], refine: int):
    """scikit-fem's quadratic (P2, 10-node) elasticity system on the bundle's mesh refined ``refine``
    times: (mesh, vector basis, scalar P1 basis, K, held dofs).  The same materials per region, every
    dof on the box faces ``held_faces`` and in the regions ``held_structures`` held."""
    from skfem import Basis, BilinearForm, ElementTetP1, ElementTetP2, ElementVector, MeshTet, asm
    from skfem.helpers import ddot, sym_grad, trace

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
    names = b.region_names
    in_held = np.isin(region, [names.index(s) for s in held_structures if s in names])
    held = np.union1d(held, basis.element_dofs[:, in_held].ravel())
    return mesh, basis, Basis(mesh, ElementTetP1(), intorder=4), K, held


def _gaussian_loads(basis, scalar, centres: np.ndarray, sigma: float, total_force: float) -> np.ndarray:
    """(N, 3 m) consistent P2 loads: per centre (m, 3) mm and axis, a Gaussian force density of width
    sigma (mm) as a body force of ``total_force`` N in total over the meshed tissue."""
    from skfem import Functional, LinearForm, asm
    from skfem.helpers import dot

    F = []
    for c in centres:

        def density(x, c=c):
            return np.exp(-sum((x[i] - c[i]) ** 2 for i in range(3)) / (2 * sigma**2))

        total = asm(Functional(lambda w: density(w.x)), scalar)
        for axis in range(3):

            @LinearForm
            def load(v, w, axis=axis):
                f = np.zeros((3,) + w.x.shape[1:])
                f[axis] = total_force * density(w.x) / total
                return dot(f, v)

            F.append(asm(load, basis))
    return np.stack(F, axis=1)


def _solve_held(K, F: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, int]:
    import scipy.sparse.linalg as spla

    interior = np.setdiff1d(np.arange(K.shape[0]), held)
    U = np.zeros((K.shape[0], F.shape[1]))
    U[interior] = spla.splu(K[interior][:, interior].tocsc()).solve(F[interior])
    return U, int(len(interior))


def p2_reference(
    b, held_faces: tuple[str, ...], held_structures: tuple[str, ...] = (), refine: int = 0
) -> tuple[np.ndarray, int]:
    """An independent reference for the sample: scikit-fem's quadratic (P2, 10-node) tets on the
    bundle's mesh (refined ``refine`` times), the same materials, the box faces ``held_faces`` held
    (every dof on them), every dof of the regions ``held_structures`` held, and the same 27 loads as
    :func:`brachyprep.benchmarks.report.reference_displacements` (each its Gaussian force density as a
    body force, LOAD_N in total).  Returns the displacements (loads, n, 3) at the bundle's own nodes
    and the number of dofs."""
    from brachyprep.benchmarks.report import LOAD_N, LOAD_SIGMA, load_centres

    _, basis, scalar, K, held = _p2_system(b, held_faces, held_structures, refine)
    F = _gaussian_loads(basis, scalar, np.asarray(load_centres(b)), LOAD_SIGMA, LOAD_N)
    U, dofs = _solve_held(K, F, held)
    vertex = basis.nodal_dofs[:, : len(b.points)]  # the bundle's nodes are the first mesh vertices (refined too)
    return np.stack([U[vertex.T, j] for j in range(F.shape[1])]), dofs


def footprint_reference(
    b,
    held_faces: tuple[str, ...],
    held_structures: tuple[str, ...],
    centres: np.ndarray,
    sigmas: tuple[float, ...],
    refine: int = 1,
) -> tuple[np.ndarray, int]:
    """The continuum compliance of Gaussian footprints, by an independent solver: for each width
    sigma (mm), centre (m, 3) mm and axis, the work-conjugate displacement (the Gaussian-weighted mean
    of the displacement along that axis) under a unit force spread as that Gaussian, from
    scikit-fem's P2 with consistent loads on the bundle's mesh refined ``refine`` times (one
    factorisation for all).  This is the quantity the runtime's footprint compliance W K^-1 W^T
    approximates (mm/N), and it has a limit under refinement (a point load's has not).  Returns
    (sigmas, m, 3) and the number of dofs."""
    _, basis, scalar, K, held = _p2_system(b, held_faces, held_structures, refine)
    centres = np.asarray(centres, float)
    F = np.concatenate([_gaussian_loads(basis, scalar, centres, s, 1.0) for s in sigmas], axis=1)
    U, dofs = _solve_held(K, F, held)
    return np.einsum("ij,ij->j", F, U).reshape(len(sigmas), len(centres), 3), dofs


if __name__ == "__main__":
    raise SystemExit(main())
