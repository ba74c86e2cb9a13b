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


def sample_ratio(support: str) -> dict:
    """The sample built with each element and ``fixed.method = support``: the displacement norm over the
    prostate's nodes under the bench's 27 reference loads, tet4-anp over tet4 (median, min, max).  A
    ratio, not an error: the sample has no exact solution."""
    import tempfile
    from pathlib import Path

    from brachyprep.benchmarks.report import reference_displacements
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
    from brachyprep.samples.generate import sample_dir

    norms = {}
    with tempfile.TemporaryDirectory() as tmp:
        for element in fem.ELEMENTS:
            over = {"kinv": {"element": element}, "fixed": {"method": support}}
            r = build(sample_dir(), outdir=Path(tmp) / element, scene_overrides=over)
            with open_bundle(r.outdir / BUNDLE_FILE_NAME) as b:
                us = reference_displacements(b)
                pro = np.unique(b.tets[b.region == b.region_names.index("prostate")])
                norms[element] = np.linalg.norm(us[:, pro].reshape(len(us), -1), axis=1)
    ratio = norms["tet4-anp"] / norms["tet4"]
    return {"support": support, "median": float(np.median(ratio)), "min": float(ratio.min()), "max": float(ratio.max())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="7,4,2.5", help="element sizes h, mm")
    ap.add_argument("--nus", default="0.3,0.45,0.49,0.499")
    ap.add_argument("--sample", action="store_true", help="also the sample's tet4-anp / tet4 displacement ratio")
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
        srows = [
            [s["support"], s["median"], s["min"], s["max"]] for s in map(sample_ratio, ("box_faces", "prostate_patch"))
        ]
        print(
            "\nThe sample (no exact solution): tet4-anp displacement / tet4 displacement over the prostate nodes, "
            "the bench's 27 loads"
        )
        print(table(["fixed.method", "median", "min", "max"], srows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
