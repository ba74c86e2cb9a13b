"""``brachyprep bench``: cost against error over variants of a scene, with a stability section.

Every variant is a real build of the patient directory with scene overrides.  Sweeps:

* **culling threshold** -> contour nodes kept, Hausdorff distance of the tiled surface to the
  original contours, volume error, mesh nodes, K^-1 time;
* **element size** (prostate h, box 2 h) -> mesh nodes, build time per stage, bundle size, one simulation step,
  and the FEM error: relative L2 of the displacement over the tagged voxels inside the prostate
  under each of 27 reference loads (0.1 N along x, y or z, a Gaussian force density of 4 mm width
  about template hole C3's, D4's or E5's path at 30, 50 and 70 % of the gland's length, lumped onto
  the nodes), against the finest mesh of the sweep; the median and the largest are reported (one
  load alone ranks meshes a few nodes apart by where their nodes happen to fall);
* **box grading** (far element size 14-90 mm at the default sizes) -> mesh nodes, K^-1 time, step,
  and the FEM error against the same reference;
* **meshers** (gmsh Frontal / Delaunay / HXT with and without optimisation and repair, TetGen and
  fTetWild if installed) on the same tiled surfaces -> quality table, time, the mesh quality targets;
* **TRUS interpolation** (nearest / linear / cubic) -> time per frame and grey error against a float64
  map with linear interpolation;
* **stability**: hard cases of the FEM and the needle with their condition numbers and errors.

For each sweep the configurations not beaten on both cost and error are marked (the Pareto front).
Every variant is built in a fresh Python process, so the per-stage peak memory is its own.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine, median_time, table
from brachyprep.pipeline.engine.fsutil import atomic_write_text
from brachyprep.runtime.geometry import signed_volumes

__all__ = ["run_bench", "pareto", "mesher_rows", "mesher_table", "write_report"]

log = logging.getLogger(__name__)

#: Sweeps: full and --quick.  Element sizes are the prostate's (mm); the last is the FEM reference.
CULL_THRESHOLDS = {"full": [2.0, 3.0, 4.0, 5.0, 6.0], "quick": [3.0, 5.0]}
#: K^-1 variants (mode, dtype) besides the default (needle, float64), and tag strides besides 1.
KINV_VARIANTS = {
    "full": [("needle", "float32"), ("full", "float64"), ("full", "float32")],
    "quick": [("needle", "float32")],
}
TAG_STRIDES = {"full": [2, 4], "quick": [2]}
ELEMENT_SIZES = {"full": [10.0, 7.0, 5.0, 4.0, 3.0, 2.0], "quick": [7.0, 4.0]}
#: The box's element size follows the prostate's (the thesis's 7 / 14 mm): with the prostate surface
#: kept at the culled contour nodes, the prostate's own size alone hardly changes the mesh.
BOX_FACTOR = 2.0
DEFAULT_SIZE = 7.0  # the sample scene's prostate element size: TRUS is timed on that variant
#: Box grading: the far element size at the box faces (mm); equal to box.element_size (14) = uniform.
FAR_SIZES = {"full": [14.0, 28.0, 40.0, 50.0, 60.0, 90.0], "quick": [14.0, 60.0]}
#: Meshers compared on the same tiled surfaces (algorithm, gmsh optimisers, brachyprep repair).
MESHERS = {
    "full": [
        (a, o, r) for a in ("frontal", "delaunay", "hxt") for o, r in ((True, True), (True, False), (False, False))
    ],
    "quick": [("frontal", True, True), ("frontal", True, False)],
}
LOAD_HOLE = "D4"  # the insertion timed by the step and TRUS rows
#: The FEM error's reference loads: a Gaussian force density about each hole's path at each depth
#: (fraction of the prostate's extent along z), along each axis.
LOAD_HOLES = ("C3", "D4", "E5")
LOAD_DEPTHS = (0.3, 0.5, 0.7)
LOAD_N = 0.1
LOAD_SIGMA = 4.0  # mm


def pareto(cost: list[float], error: list[float]) -> list[bool]:
    """True for the entries no other entry beats on both cost and error (ties allowed)."""
    out = []
    for i, (c, e) in enumerate(zip(cost, error)):
        out.append(
            not any(
                (c2 <= c and e2 <= e) and (c2 < c or e2 < e) for j, (c2, e2) in enumerate(zip(cost, error)) if j != i
            )
        )
    return out


@dataclass(frozen=True)
class _Record:
    """One stage of a build, as its build.json records it."""

    status: str
    seconds: float
    peak_rss_mb: float | None
    summary: dict


@dataclass(frozen=True)
class _Built:
    outdir: Path
    records: dict[str, _Record]


#: A variant is built by this program in a fresh interpreter, so each stage's peak resident memory
#: is its own and not what earlier builds of the sweep left behind.
#: A bad-input error goes back as one tagged stderr line, so the bench can report it as the build would.
_ERROR_TAG = "brachyprep-bench-error: "
_BUILD_PROGRAM = (
    "import json, sys\nfrom brachyprep.pipeline.engine.build import build\nfrom brachyprep.runtime.errors import "
    "BrachyprepError\na = json.loads(sys.argv[1])\ntry:\n    build(a['patient'], outdir=a['outdir'], "
    f"scene_file=a['scene'], scene_overrides=a['overrides'])\nexcept BrachyprepError as exc:\n    print({_ERROR_TAG!r} "
    "+ json.dumps(str(exc)), file=sys.stderr)\n    sys.exit(2)\n"
)


def _build(patient: Path, work: Path, name: str, overrides: dict, scene: Path | None = None) -> tuple[_Built, float]:
    """Build one variant in a fresh process; (its stage records, wall seconds of the whole build)."""
    import subprocess
    import sys

    from brachyprep.runtime.errors import BrachyprepError

    outdir = work / name
    args = json.dumps(
        {"patient": str(patient), "outdir": str(outdir), "scene": str(scene) if scene else None, "overrides": overrides}
    )
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _BUILD_PROGRAM, args], capture_output=True, text=True)
    secs = time.perf_counter() - t0
    if proc.returncode != 0:
        lines = proc.stderr.strip().splitlines() or ["(no output)"]
        tagged = [ln[len(_ERROR_TAG) :] for ln in lines if ln.startswith(_ERROR_TAG)]
        if tagged:  # bad input: the build's own message, which names the fix
            raise BrachyprepError(f"bench: variant '{name}': {json.loads(tagged[-1])}")
        # anything else is an internal failure (exit 1, as the build itself would give), not bad input
        raise RuntimeError(
            f"bench: building variant '{name}' of {patient} failed: {lines[-1]} "
            f"(run brachyprep build {patient} with the same scene and --debug to see it)"
        )
    record = json.loads((outdir / "build.json").read_text())
    recs = {
        n: _Record(r["status"], float(r["seconds"]), r.get("peak_rss_mb"), r.get("summary") or {})
        for n, r in record["stages"].items()
    }
    return _Built(outdir, recs), secs


def _structure_summary(r, name: str = "prostate") -> dict:
    return r.records["tile"].summary["structures"][name]


def load_centres(b) -> np.ndarray:
    """(holes x depths, 3) scene points (mm) the reference loads are centred on: each of LOAD_HOLES'
    paths at each of LOAD_DEPTHS (fractions of the prostate's extent along z)."""
    from brachyprep.runtime.simulate import Simulator

    sim = Simulator(b, needle="rigid")
    pro = b.region_names.index("prostate")
    zs = b.points[np.unique(b.tets[b.region == pro])][:, 2]
    return np.array(
        [[*sim.hole_xy(hole), zs.min() + depth * (zs.max() - zs.min())] for hole in LOAD_HOLES for depth in LOAD_DEPTHS]
    )


def reference_displacements(b) -> np.ndarray:
    """(loads, n, 3) displacements (mm) of the mesh nodes of an open bundle under the FEM error's
    reference loads (LOAD_HOLES x LOAD_DEPTHS x the three axes), each LOAD_N in total, none on the
    fixed nodes; solved with the bundle's K, whatever its element."""
    import scipy.sparse.linalg as spla

    from brachyprep.runtime import fem

    n = len(b.points)
    cells = b.tets10 if b.tets10 is not None else b.tets
    nodes = b.fe_points
    # A smooth load: a point force makes a singular field whose discretisation error depends on where
    # the nodes happen to fall, not on h.  So the force density is a Gaussian of width LOAD_SIGMA about
    # the point, integrated against the element's shape functions (a consistent body force), scaled
    # to LOAD_N in total.
    from brachyprep.benchmarks.accuracy import conical_rule

    rule = conical_rule(4)  # 64 points, exact to degree 7
    fixed = b.read("/fem/fixed_nodes")
    lu = spla.splu(b.K().tocsc())
    us = []
    for p in load_centres(b):
        dens = fem.consistent_load(
            nodes,
            cells,
            lambda x, p=p: np.exp(-np.sum((x - p) ** 2, axis=1) / (2 * LOAD_SIGMA**2)),
            rule=rule,  # a 4 mm Gaussian over 7-14 mm tets wants more than the stiffness's 4 points
        )
        total = dens.sum()
        dens[fixed] = 0.0  # K has identity rows there: a load on them would move the fixed nodes
        for axis in range(3):
            f = np.zeros((len(nodes), 3))
            f[:, axis] = LOAD_N * dens / total
            us.append(lu.solve(f.ravel()).reshape(-1, 3)[:n])
    return np.stack(us)


def _load_fields(bundle_path: Path):
    """The displacement (mm) under each reference load at every 4th tagged voxel, (loads, ..., 3), and
    which of those voxels lie in the prostate."""
    from brachyprep.runtime.bundle import open_bundle

    with open_bundle(bundle_path) as b:
        us = reference_displacements(b)
        pts, tets = b.points, b.tets
        pro = b.region_names.index("prostate")
        if "/tags/element" in b:
            el = b.read("/tags/element")
            wt = np.stack([b.tag_weights(s) for s in range(len(el))])
            fields, sub_el = _voxel_field(us, tets, el, wt)
        else:  # no image series (an RTSTRUCT-only patient): the same fields on a fixed grid over the prostate
            fields, sub_el = _grid_field(us, pts, tets, pts[np.unique(tets[b.region == pro])])
        return fields, np.where(sub_el >= 0, b.region[np.maximum(sub_el, 0)] == pro, False)


def _fem_error(fields: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(median, largest) over the loads of the relative L2 displacement error on the masked points
    that both meshes cover."""
    m = mask & np.isfinite(fields).all(axis=(0, -1))
    err = np.linalg.norm((fields[:, m] - reference[:, m]).reshape(len(fields), -1), axis=1) / np.linalg.norm(
        reference[:, m].reshape(len(fields), -1), axis=1
    )
    return float(np.median(err)), float(err.max())


#: Spacing of the sample grid used instead of voxels when a patient has no image series (mm).
GRID_SPACING = 2.0


def _grid_field(us, pts, tets, target):
    """Each displacement field of ``us`` (loads, n, 3) at the points of a GRID_SPACING grid over the
    bounding box of ``target`` (whole-millimetre corners, so every mesh of the same surfaces samples the
    same points), (loads, q, 3), NaN outside the mesh, and the containing tet of each point (the tag
    stage's locate and barycentric weights, found once for all the loads)."""
    from brachyprep.pipeline.stages.tag import barycentric, locate

    lo = np.floor(target.min(axis=0))
    hi = np.ceil(target.max(axis=0))
    axes = [np.arange(a, b + 1e-9, GRID_SPACING) for a, b in zip(lo, hi)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    el = locate(pts, tets, q)
    ok = el >= 0
    return _interpolate(us, tets[el[ok]], barycentric(pts, tets, el[ok], q[ok]), ok), el


def _interpolate(us, corners, weights, where):
    """(loads,) + where.shape + (3,): each field of ``us`` (loads, n, 3) interpolated with ``weights``
    (k, 4) at its ``corners`` (k, 4) node indices where ``where`` is set (k of them), NaN elsewhere."""
    out = np.full((len(us),) + where.shape + (3,), np.nan)
    for field, u in zip(out, us):
        field[where] = np.einsum("ki,kij->kj", weights, u[corners])
    return out


def _stride_saves_bundle(data: dict) -> bool:
    """Whether a coarser tag stride made the bundle much smaller in this run (it did while bundles stored
    the tags' float64 weights, before format 2.0)."""
    tags = data.get("tags") or []
    return len(tags) < 2 or tags[-1]["bundle_mb"] < 0.8 * tags[0]["bundle_mb"]  # no rows: the older wording


def _has_images(bundle_path: Path) -> bool:
    from brachyprep.runtime.bundle import open_bundle

    with open_bundle(bundle_path) as b:
        return "/tags/element" in b


def _voxel_field(us, tets, el, wt, step: int = 4):
    """Each field of ``us`` (loads, n, 3) at every step-th tagged voxel (loads, s, r, c, 3), NaN
    outside the mesh, and the voxel elements (the tags are read once for all the loads)."""
    sub_el = np.asarray(el[:, ::step, ::step], np.int64)
    sub_w = np.asarray(wt[:, ::step, ::step, :], float)
    inside = sub_el >= 0
    return _interpolate(us, tets[sub_el[inside]], sub_w[inside], inside), sub_el


def _step_ms(bundle_path: Path, steps: int = 200) -> float:
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator

    with open_bundle(bundle_path) as b:
        sim = Simulator(b)
        list(sim.insert(LOAD_HOLE, 50.0, 0.5))
        base, R = sim.pose(LOAD_HOLE, 50.0)
        ts = []
        for i in range(steps):
            bb = base.copy()
            bb[2] += 0.05 * np.sin(2 * np.pi * i / 40)
            t0 = time.perf_counter()
            sim.step(bb, R)
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts) * 1e3)


def _trus_rows(bundle_path: Path, repeats: int) -> list[dict]:
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.runtime.trus import TrusSynthesizer

    with open_bundle(bundle_path) as b:
        sim = Simulator(b)
        tip = list(sim.insert(LOAD_HOLE, 40.0, 0.5))[-1].tip
        u = sim.displacements()
        synth = TrusSynthesizer(b)
        z = synth.plane_behind(float(tip[2]))
        X, _ = synth.nominal_positions(z, u, dtype=np.float64)
        ref = synth.sample(X, "linear")
        rows = []
        for order in ("nearest", "linear", "cubic"):
            synth.image(z, u, order=order)
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                img = synth.image(z, u, order=order)
                ts.append(time.perf_counter() - t0)
            d = np.abs(img.astype(float) - ref)
            rows.append(
                {
                    "interpolation": order,
                    "ms": float(np.median(ts) * 1e3),
                    "grey_error_mean": float(d.mean()),
                    "grey_error_p99": float(np.percentile(d, 99)),
                }
            )
        synth.close()
        return rows


def _stability_rows(bundle_path: Path | None = None) -> list[dict]:
    """FEM and needle hard cases on small meshes: condition numbers, residuals and errors; with a
    bundle, also 10,000 boundary-condition switches on its compliance along the D4 path."""
    from brachyprep.runtime import fem
    from brachyprep.runtime.needle import NeedleModel, needle_diameter

    rows = []
    n = 5
    g = np.stack(np.meshgrid(*[np.arange(n) * 2.0] * 2, np.arange(9) * 2.0, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(len(g)).reshape(n, n, 9)
    cubes = []
    for i in range(n - 1):
        for j in range(n - 1):
            for k in range(8):
                v = [
                    idx[i, j, k],
                    idx[i + 1, j, k],
                    idx[i + 1, j + 1, k],
                    idx[i, j + 1, k],
                    idx[i, j, k + 1],
                    idx[i + 1, j, k + 1],
                    idx[i + 1, j + 1, k + 1],
                    idx[i, j + 1, k + 1],
                ]
                cubes += [
                    [v[0], v[1], v[3], v[4]],
                    [v[1], v[2], v[3], v[6]],
                    [v[1], v[4], v[5], v[6]],
                    [v[3], v[4], v[6], v[7]],
                    [v[1], v[3], v[4], v[6]],
                ]
    tets = np.array(cubes)
    vol = signed_volumes(g, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    fixed = np.nonzero(g[:, 2] == 0)[0]
    cen = g[tets].mean(axis=1)
    inner = np.linalg.norm(cen - cen.mean(0), axis=1) < 2.5

    def case(name, E, nu):
        K = fem.apply_dirichlet(fem.assemble_stiffness(g, tets, E, nu), fixed).toarray()
        X = np.linalg.solve(K, np.eye(len(K)))
        R = K @ X - np.eye(len(K))
        rows.append(
            {
                "case": name,
                "condition": float(np.linalg.cond(K)),
                "residual": float(np.linalg.norm(R) / np.sqrt(len(K))),
                "backward_error": float(np.linalg.norm(R) / (np.linalg.norm(K) * np.linalg.norm(X))),
                "finite": bool(np.all(np.isfinite(X))),
            }
        )

    for nu in (0.45, 0.49, 0.499, 0.4999):
        case(f"Poisson's ratio {nu}", np.full(len(tets), 0.06), np.full(len(tets), nu))
    for ratio in (1e2, 1e4, 1e6):
        case(f"stiffness ratio {ratio:.0e}", np.where(inner, 0.06 * ratio, 0.06), np.full(len(tets), 0.45))
    # An element with a small dihedral angle: two tets on an equilateral base, one with its apex at the
    # height that gives `angle` at the base edges (tests/test_kinv.py has the same case).
    from brachyprep.pipeline.stages.kinv import solve_columns
    from brachyprep.pipeline.stages.renumber import right_handed

    for angle in (5.0, 2.0):
        base = np.array([[0, 0, 0], [2, 0, 0], [1, np.sqrt(3), 0]], float)
        c = base.mean(axis=0)
        pts = np.vstack([base, [c[0], c[1], c[1] * np.tan(np.radians(angle))], [c[0], c[1], -1.6]])
        tt, _ = right_handed(pts, np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))
        K = fem.apply_dirichlet(
            fem.assemble_stiffness(pts, tt, np.full(2, 0.06), np.full(2, 0.45)), np.array([0, 1, 2])
        )
        X, _ = solve_columns(K, np.array([3, 4]))
        E = np.zeros_like(X)
        E[[9, 10, 11, 12, 13, 14], np.arange(6)] = 1
        R = K @ X - E
        rows.append(
            {
                "case": f"element with a {angle:g} degree dihedral",
                "condition": float(np.linalg.cond(K.toarray())),
                "residual": float(np.linalg.norm(R) / np.linalg.norm(E)),
                "backward_error": float(np.linalg.norm(R) / (abs(K).max() * np.linalg.norm(X))),
                "finite": bool(np.all(np.isfinite(X))),
            }
        )
    if bundle_path is not None:
        rows.append(_switch_row(bundle_path))
    for E in (50000.0, 250000.0):
        for nu in (0.2, 0.45):
            nd = NeedleModel.build(
                length=100.0, diameter=needle_diameter(18), youngs_modulus=E, poissons_ratio=nu, sections=20
            )
            F = np.zeros((nd.sections + 1, 3))
            F[-1, 0] = 0.01
            u = nd.deflect(F)[-1]
            eb = 0.01 * nd.length**3 / (3 * E * nd.second_moment)
            rows.append(
                {
                    "case": f"needle E {E / 1000:g} GPa, nu {nu}",
                    "condition": float(np.linalg.cond(nd.C)),
                    "residual": abs(u[0] / eb - 1),
                    "backward_error": abs(u[1] / u[0]),
                    "finite": bool(np.all(np.isfinite(u))),
                }
            )
    return rows


def _switch_row(bundle_path: Path, switches: int = 10_000) -> dict:
    """10,000 random boundary-condition switches (rank-one updates, thesis App. B) on the compliance of
    the 12 K^-1 nodes nearest the D4 path: the drift of the working matrix from a fresh one."""
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.runtime.working import WorkingSystem, working_matrix

    with open_bundle(bundle_path) as b:
        xy = Simulator(b, needle="rigid").hole_xy(LOAD_HOLE)
        nodes = b.kinv_nodes()
        pick = nodes[np.argsort(np.linalg.norm(b.points[nodes, :2] - xy, axis=1))[:12]]
        C = b.compliance(pick, pick)
    C = 0.5 * (C + C.T)
    w = WorkingSystem(C)
    for i in np.random.default_rng(7).integers(0, len(C), switches):
        w.switch(int(i))
    fresh = working_matrix(C, w.force_known)
    drift = float(np.linalg.norm(w.KW - fresh) / np.linalg.norm(fresh))
    return {
        "case": f"{switches:,} boundary-condition switches",
        "condition": float(np.linalg.cond(C)),
        "residual": drift,
        "backward_error": drift / float(np.linalg.cond(fresh)),
        "finite": bool(np.all(np.isfinite(w.KW))),
    }


def _geometry_rows(work: Path) -> list[dict]:
    """The contour and meshing hard cases of tests/test_stability.py, built end to end on small
    synthetic patients (samples/synthetic.py): outcome, mesh size and quality, and the case's own
    error measure."""
    from brachyprep.pipeline.engine.build import build
    from brachyprep.pipeline.geometry import quality, surfcheck
    from brachyprep.runtime.errors import BrachyprepError
    from brachyprep.samples.generate import sample_dir
    from brachyprep.samples.synthetic import circle, make_patient

    zs = (0.0, 5.0, 10.0, 15.0, 20.0)
    sample_scene = (sample_dir() / "scene.toml").read_text()
    cases = [
        (
            "contour planes 0.01 mm apart",
            {"prostate": {**{z: [circle(40, 40, 15)] for z in zs}, 10.01: [circle(40, 40, 14.5)]}},
            None,
        ),
        (
            "2 mm urethra meshed at 7 mm",
            {"prostate": {z: [circle(40, 40, 15)] for z in zs}, "urethra": {z: [circle(40, 40, 1.0, 12)] for z in zs}},
            sample_scene.replace("element_size = 3.5\n", "element_size = 7.0\n"),
        ),
        (
            "structures 0.5 mm apart",
            {"prostate": {z: [circle(40, 40, 15)] for z in zs}, "rectum": {z: [circle(40, 61.5, 6)] for z in zs}},
            None,
        ),
        (
            "one ROI as two lobes 0.5 mm apart",
            {"prostate": {z: [circle(30, 40, 9.75), circle(50, 40, 9.75)] for z in zs}},
            None,
        ),
    ]
    rows = []
    for i, (name, rois, scene_text) in enumerate(cases):
        root = make_patient(work / f"geometry{i}" / "patient", rois)
        scene = None
        if scene_text is not None:
            scene = work / f"geometry{i}" / "scene.toml"
            scene.write_text(scene_text)
        row = {"case": name}
        try:
            r = build(root, outdir=work / f"geometry{i}" / "out", scene_file=scene, until="renumber")
        except BrachyprepError as exc:
            rows.append({**row, "outcome": f"error: {exc}"})
            continue
        m = r.artifacts["renumber"]
        q = quality.summary(m.points, m.tets)
        row.update(
            outcome="built",
            nodes=int(len(m.points)),
            dihedral_min_deg=q["dihedral_min_deg"],
            dihedral_max_deg=q["dihedral_max_deg"],
            conforming=all(c["conforming"] for c in m.conformity.values()),
        )
        if i == 0:
            s = r.artifacts["extract"].structures[0]
            merged = [p for p in s.planes if abs(p.z - 10.005) < 1e-9]
            row["measure"] = "merged plane's area / a single drawing's - 1"
            row["error"] = float(merged[0].area / s.planes[0].area - 1) if merged else float("nan")
        elif i == 1:
            ure = m.tets[m.region == list(m.region_names).index("urethra")]
            surf = r.artifacts["tile"].surface("urethra")
            v = float(np.abs(quality.signed_volumes(m.points, ure)).sum())
            row["measure"] = "meshed urethra volume / tiled - 1"
            row["error"] = v / abs(surfcheck.volume(surf.vertices, surf.faces)) - 1
        elif i == 2:
            cons = r.records["tile"].summary["consistency"]["prostate / rectum"]
            shared = set(m.tets[m.region == 1].ravel().tolist()) & set(m.tets[m.region == 2].ravel().tolist())
            row["measure"] = f"overlap {cons['overlap_mm3']:g} mm^3, gap {cons['min_gap_mm']:.2f} mm; nodes shared"
            row["error"] = float(len(shared))
        else:
            row["measure"] = "bodies tiled (2 expected) - 2"
            row["error"] = float(r.records["tile"].summary["structures"]["prostate"]["bodies"] - 2)
        rows.append(row)
    return rows


def _insertion_displacements(bundle_path: Path) -> np.ndarray:
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator

    with open_bundle(bundle_path) as b:
        sim = Simulator(b, needle="rigid")
        list(sim.insert(LOAD_HOLE, 40.0, 0.5))
        return sim.displacements()


def _stage_seconds(outdir: Path, stage: str) -> float:
    return float(json.loads((outdir / "build.json").read_text())["stages"][stage]["seconds"])


def _kinv_rows(patient: Path, work: Path, default: Path, mode: str, scene: Path | None) -> list[dict]:
    """K^-1 mode and precision: time, block size, residual, and the error of a simulated insertion's
    displacement field (D4 to 40 mm, rigid needle) against the full float64 inverse."""
    from brachyprep.runtime.bundle import open_bundle

    builds = [("needle", "float64", default)]
    for m, dt in KINV_VARIANTS[mode]:
        r, _ = _build(patient, work, f"kinv-{m}-{dt}", {"kinv": {"mode": m, "dtype": dt}}, scene)
        builds.append((m, dt, r.outdir))
    ref_dir = next((d for m, dt, d in builds if (m, dt) == ("full", "float64")), default)
    ref = _insertion_displacements(ref_dir / "bundle.vtkhdf")
    rows = []
    for m, dt, d in builds:
        with open_bundle(d / "bundle.vtkhdf") as b:
            attrs = b.attrs("/fem/kinv")
            block_mb = b.dataset("/fem/kinv/block").nbytes / 1e6
        u = _insertion_displacements(d / "bundle.vtkhdf")
        rows.append(
            {
                "mode": m,
                "dtype": dt,
                "kinv_s": _stage_seconds(d, "kinv"),
                "block_mb": block_mb,
                "bundle_mb": (d / "bundle.vtkhdf").stat().st_size / 1e6,
                "residual": float(attrs.get("residual", float("nan"))),
                "float32_error": float(attrs.get("float32_relative_error", 0.0)),
                "displacement_error": float(np.linalg.norm(u - ref) / np.linalg.norm(ref)),
                "reference": d == ref_dir,
            }
        )
    return rows


def _tag_rows(patient: Path, work: Path, default: Path, mode: str, repeats: int, scene: Path | None) -> list[dict]:
    """Tag stride: tag time, bundle size, and TRUS frame time and grey difference from stride 1."""
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.runtime.trus import TrusSynthesizer

    dirs = [(1, default)] + [
        (st, _build(patient, work, f"stride{st}", {"tag": {"stride": st}}, scene)[0].outdir) for st in TAG_STRIDES[mode]
    ]
    rows, ref = [], None
    for st, d in dirs:
        with open_bundle(d / "bundle.vtkhdf") as b:
            sim = Simulator(b, needle="rigid")
            tip = list(sim.insert(LOAD_HOLE, 40.0, 0.5))[-1].tip
            u = sim.displacements()
            synth = TrusSynthesizer(b)
            z = synth.plane_behind(float(tip[2]))
            synth.image(z, u)
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                img = synth.image(z, u).astype(float)
                ts.append(time.perf_counter() - t0)
            synth.close()
        ref = img if ref is None else ref
        rows.append(
            {
                "stride": st,
                "tag_s": _stage_seconds(d, "tag"),
                "bundle_mb": (d / "bundle.vtkhdf").stat().st_size / 1e6,
                "trus_ms": float(np.median(ts) * 1e3),
                "grey_difference_max": float(np.abs(img - ref).max()),
            }
        )
    return rows


def _growth(sizes: list[dict]) -> dict:
    """Per stage: fitted exponent b of seconds ~ nodes^b over the element-size sweep, and the peak
    resident memory (MiB) at the smallest and the largest mesh."""
    n = np.log([s["mesh_nodes"] for s in sizes])
    out = {}
    for stage in ("tile", "mesh", "renumber", "kinv", "tag", "report", "bundle"):
        t = np.array([s["stage_s"].get(stage, 0.0) for s in sizes])
        if np.all(t > 0) and np.ptp(n) > 0:
            peaks = [s.get("stage_peak_mb", {}).get(stage) for s in (sizes[0], sizes[-1])]
            out[stage] = {
                "exponent": float(np.polyfit(n, np.log(t), 1)[0]),
                "seconds_small": float(t[0]),
                "seconds_large": float(t[-1]),
                "peak_mb_small": peaks[0],
                "peak_mb_large": peaks[1],
            }
    return out


def _plot(path: Path, x, y, labels, xlabel, ylabel, front) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    ax.plot(x, y, "o-", color="C0")
    for xi, yi, lab, f in zip(x, y, labels, front):
        ax.annotate(lab + (" *" if f else ""), (xi, yi), fontsize=8, xytext=(4, 4), textcoords="offset points")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def mesher_table(rows: list[dict], baseline: str | None = None) -> str:
    """The Markdown table of :func:`mesher_rows`; with ``baseline`` (a mesher label's start) a column
    gives each mesher's speed relative to it."""
    base = next((r["seconds"] for r in rows if baseline and r["mesher"].startswith(baseline)), None)
    headers = ["mesher", "nodes", "tets", "s (median)"] + ([f"x vs {baseline}"] if base else [])
    headers += ["min dihedral", "max dihedral", "max aspect", "aspect > 10", "interface kept", "targets"]
    body = [
        [r["mesher"], r["nodes"], r["tets"], r["seconds"]]
        + ([base / r["seconds"]] if base else [])
        + [
            r["dihedral_min_deg"],
            r["dihedral_max_deg"],
            r["aspect_ratio_max"],
            r["aspect_over_10"],
            r["interface_kept"],
            "yes" if r["targets"] else "no",
        ]
        for r in rows
    ]
    return table(headers, body)


def mesher_rows(surfaces, placement, cfg, variants, repeats: int, others: bool = True) -> list[dict]:
    """The mesh stage on the same tiled surfaces for each (algorithm, optimise, repair), and TetGen and
    fTetWild on the same piecewise-linear complex if installed: nodes, tets, median seconds, quality,
    the fraction of interface triangles kept, and whether the mesh quality targets are met."""
    import dataclasses

    from brachyprep.pipeline.adapters import gmshio
    from brachyprep.pipeline.geometry import quality
    from brachyprep.pipeline.stages.mesh import mesh
    from brachyprep.pipeline.stages.renumber import right_handed

    def row(name, t, pts, tets, interfaces):
        tets, _ = right_handed(pts, tets, degenerate=0.0)
        q = quality.summary(pts, tets)
        tris = np.concatenate(interfaces)
        try:
            kept = float(np.mean(np.all(quality.face_owners(tets, tris) >= 0, axis=1)))
        except ValueError:
            kept = 0.0
        over10 = sum(r["count"] for r in q["aspect_ratio_table"] if r["range"] in ("10-15", ">15"))
        ok = (
            len(pts) <= TARGET["nodes"]
            and q["dihedral_min_deg"] >= TARGET["dihedral_min_deg"]
            and q["dihedral_max_deg"] <= TARGET["dihedral_max_deg"]
            and q["aspect_ratio_max"] <= TARGET["aspect_ratio_max"]
            and kept == 1.0
        )
        return {
            "mesher": name,
            "nodes": int(len(pts)),
            "tets": int(len(tets)),
            "seconds": float(t),
            "dihedral_min_deg": q["dihedral_min_deg"],
            "dihedral_max_deg": q["dihedral_max_deg"],
            "aspect_ratio_max": q["aspect_ratio_max"],
            "aspect_over_10": int(over10),
            "interface_kept": kept,
            "targets": bool(ok),
        }

    rows, ref = [], None
    for algo, opt, rep in variants:
        default = (algo, opt, rep) == (cfg.algorithm, cfg.optimize, cfg.repair)
        # each algorithm on its own: no fallback to another one, except in the default row
        c = dataclasses.replace(
            cfg, algorithm=algo, optimize=opt, repair=rep, fallback=cfg.fallback if default else "none"
        )
        t, m = median_time(lambda: mesh(surfaces, placement, c), repeats)
        label = f"gmsh {algo}" + ("" if opt else ", no optimisation") + (" + repair" if rep else ", no repair")
        if default:
            label += " (default)" + (
                " [kept the fallback's mesh]" if m.surface_report.get("fallback", {}).get("kept") else ""
            )
        rows.append(row(label, t, m.points, m.tets, [tr for _, tr in m.interfaces]))
        ref = m if ref is None else ref
    if not others or ref is None:
        return rows
    allv = np.concatenate([s.vertices for s in surfaces.surfaces])
    box = gmshio.box_surface(
        ref.box,
        gmshio.Grading(
            points=allv, near=cfg.box_size, far=cfg.box_far_size, start=cfg.box_grading[0], end=cfg.box_grading[1]
        ),
    )
    parts = [box] + [(s.vertices, s.faces) for s in surfaces.surfaces]
    offsets = np.cumsum([0] + [len(v) for v, _ in parts])
    V = np.concatenate([v for v, _ in parts])
    F = np.concatenate([f + o for (_, f), o in zip(parts, offsets)]).astype(np.int32)
    interfaces = [f + o for (_, f), o in zip(parts[1:], offsets[1:])]
    sizes = dict(cfg.sizes)
    try:
        import tetgen

        seeds = []
        for rid, name in enumerate(ref.region_names):
            sel = np.nonzero(ref.region == rid)[0]
            tet = ref.tets[sel[np.argmax(np.abs(quality.signed_volumes(ref.points, ref.tets[sel])))]]
            size = cfg.box_size if name == "box" else sizes[name]
            seeds.append((rid + 1, ref.points[tet].mean(axis=0), size**3 / (6 * np.sqrt(2))))

        def run_tetgen():
            tg = tetgen.TetGen(V.copy(), F.copy())
            for rid, p, vol in seeds:
                tg.add_region(rid, p, vol)
            return tg.tetrahedralize(
                plc=True, quality=True, minratio=1.5, mindihedral=15.0, regionattrib=True, nobisect=True
            )

        t, res = median_time(run_tetgen, repeats)
        # TetGen numbers its output points so that the input points come first.
        rows.append(row("TetGen -pq1.5/15 -Y, regions", t, res[0], np.asarray(res[1], np.int64), interfaces))
    except ImportError:
        log.info("bench: TetGen not installed (pip install tetgen); left out of the mesher comparison")
    try:
        import pytetwild

        def run_ftetwild():
            # fTetWild writes __tracked_surface.stl into the working directory: give it a scratch one
            with tempfile.TemporaryDirectory(prefix="brachyprep-ftetwild-") as scratch:
                here = os.getcwd()
                os.chdir(scratch)
                try:
                    return pytetwild.tetrahedralize(V, F, edge_length_abs=cfg.box_size / 2, quiet=True)
                finally:
                    os.chdir(here)

        t, res = median_time(run_ftetwild, repeats)
        rows.append(row(f"fTetWild, {cfg.box_size / 2:g} mm edge", t, res[0], np.asarray(res[1], np.int64), interfaces))
    except ImportError:
        log.info("bench: fTetWild not installed (pip install pytetwild); left out of the mesher comparison")
    return rows


#: The mesh quality targets (docs/meshing.md) at the default sizes.
TARGET = {"nodes": 600, "dihedral_min_deg": 15.0, "dihedral_max_deg": 150.0, "aspect_ratio_max": 10.0}


def _mesher_comparison(patient: Path, work: Path, mode: str, repeats: int, scene: Path | None) -> list[dict]:
    from brachyprep.pipeline.engine.build import build, resolve_scene
    from brachyprep.pipeline.stages.mesh import configure

    r = build(patient, outdir=work / "meshers", scene_file=scene, until="tile")
    placed = build(patient, outdir=work / "meshers", scene_file=scene, until="template")  # extract: a cache hit
    cfg = configure(resolve_scene(Path(patient), scene))
    return mesher_rows(
        r.artifacts["tile"],
        placed.artifacts["template"],
        cfg,
        MESHERS[mode],
        repeats=min(repeats, 3),
        others=mode == "full",
    )


def run_bench(patient: Path, out: Path, *, quick: bool = False, repeats: int = 5, scene: Path | None = None) -> dict:
    """Build the variants, measure, write ``out/bench.md``, ``out/bench.json`` and the plots; return the data.

    scene : a scene file for every variant (default: PATIENT_DIR/scene.toml, or the defaults)."""
    mode = "quick" if quick else "full"
    out = Path(out)
    data: dict = {"machine": machine(), "mode": mode, "patient": Path(patient).name}
    with tempfile.TemporaryDirectory(prefix="brachyprep-bench-") as td:
        work = Path(td)
        cull = []
        for th in CULL_THRESHOLDS[mode]:
            r, secs = _build(patient, work, f"cull{th:g}", {"cull": {"threshold": th}}, scene)
            s = _structure_summary(r)
            cull.append(
                {
                    "threshold_mm": th,
                    "contour_nodes": r.records["cull"].summary["structures"]["prostate"]["nodes_after"],
                    "hausdorff_mm": s["hausdorff_original_mm"],
                    "volume_error_pct": s["volume_error_pct"],
                    "mesh_nodes": r.records["mesh"].summary["nodes"],
                    "fixed_nodes": r.records["mesh"].summary["fixed_nodes"],
                    "kinv_s": r.records["kinv"].seconds,
                    "build_s": secs,
                }
            )
        front = pareto([c["mesh_nodes"] for c in cull], [c["hausdorff_mm"] for c in cull])
        for c, f in zip(cull, front):
            c["pareto"] = f
        data["culling"] = cull
        default = work / "cull5"  # the scene's defaults (threshold 5 mm is the default)
        data["kinv"] = _kinv_rows(patient, work, default, mode, scene)
        images = _has_images(default / "bundle.vtkhdf")
        data["images"] = images
        data["tags"] = _tag_rows(patient, work, default, mode, repeats, scene) if images else []
        sizes = []
        fields = []
        for h in ELEMENT_SIZES[mode]:
            # the box faces are held (the same boundary for every mesh: the default prostate patch is a
            # node set that changes with the mesh, and its change would swamp the discretisation error)
            r, secs = _build(
                patient,
                work,
                f"size{h:g}",
                {
                    "structures": {"prostate": {"element_size": h}},
                    "box": {"element_size": BOX_FACTOR * h, "far_element_size": BOX_FACTOR * h},
                    "fixed": {"method": "box_faces"},
                },
                scene,
            )
            bundle = r.outdir / "bundle.vtkhdf"
            fields.append(_load_fields(bundle))
            sizes.append(
                {
                    "prostate_element_mm": h,
                    "mesh_nodes": r.records["mesh"].summary["nodes"],
                    "stage_s": {n: rec.seconds for n, rec in r.records.items()},
                    "stage_peak_mb": {n: rec.peak_rss_mb for n, rec in r.records.items()},
                    "bundle_mb": bundle.stat().st_size / 1e6,
                    "step_ms": _step_ms(bundle),
                    "build_s": secs,
                }
            )
        ref_field, ref_mask = fields[-1]
        for row, (fld, _) in zip(sizes, fields):
            row["fem_error_rel_l2"], row["fem_error_max"] = _fem_error(fld, ref_field, ref_mask)
        sizes[-1]["reference"] = True
        front = pareto([s["mesh_nodes"] for s in sizes[:-1]], [s["fem_error_rel_l2"] for s in sizes[:-1]]) + [False]
        for s, f in zip(sizes, front):
            s["pareto"] = f
        data["element_size"] = sizes
        data["growth"] = _growth(sizes)
        # Box grading at the default sizes and the default boundary (the prostate patch: with the surfaces
        # kept it is the same node set in every build here), against a uniformly fine mesh of the same surfaces.
        h_ref = ELEMENT_SIZES[mode][-1]
        r, _ = _build(
            patient,
            work,
            "far-reference",
            {
                "structures": {"prostate": {"element_size": h_ref}},
                "box": {"element_size": BOX_FACTOR * h_ref, "far_element_size": BOX_FACTOR * h_ref},
            },
            scene,
        )
        g_field, g_mask = _load_fields(r.outdir / "bundle.vtkhdf")
        data["box_grading_reference"] = {
            "prostate_element_mm": h_ref,
            "box_element_mm": BOX_FACTOR * h_ref,
            "mesh_nodes": r.records["mesh"].summary["nodes"],
        }
        grading = []
        for far in FAR_SIZES[mode]:
            r, secs = _build(patient, work, f"far{far:g}", {"box": {"far_element_size": far}}, scene)
            bundle = r.outdir / "bundle.vtkhdf"
            fld, _ = _load_fields(bundle)
            err, err_max = _fem_error(fld, g_field, g_mask)
            grading.append(
                {
                    "far_element_mm": far,
                    "mesh_nodes": r.records["mesh"].summary["nodes"],
                    "kinv_s": r.records["kinv"].seconds,
                    "bundle_mb": bundle.stat().st_size / 1e6,
                    "step_ms": _step_ms(bundle),
                    "build_s": secs,
                    "fem_error_rel_l2": err,
                    "fem_error_max": err_max,
                }
            )
        front = pareto([g["mesh_nodes"] for g in grading], [g["fem_error_rel_l2"] for g in grading])
        for g, f in zip(grading, front):
            g["pareto"] = f
        data["box_grading"] = grading
        data["meshers"] = _mesher_comparison(patient, work, mode, repeats, scene)
        data["trus"] = _trus_rows(default / "bundle.vtkhdf", repeats) if images else []
        data["stability"] = _stability_rows(default / "bundle.vtkhdf")
        data["geometry_stability"] = _geometry_rows(work)
    write_report(out, data)
    return data


def write_report(out: Path, data: dict) -> None:
    """Render ``bench.md``, ``bench.json`` and the plots into ``out`` from the bench's data (also used
    by the docs build, which renders the committed results from their JSON)."""
    out.mkdir(parents=True, exist_ok=True)  # only now: a failed run leaves no folder behind
    cull, sizes = data["culling"], data["element_size"]
    _plot(
        out / "culling.png",
        [c["mesh_nodes"] for c in cull],
        [c["hausdorff_mm"] for c in cull],
        [f"{c['threshold_mm']:g} mm" for c in cull],
        "mesh nodes",
        "Hausdorff to the contours (mm)",
        [c["pareto"] for c in cull],
    )
    ss = sizes[:-1]
    _plot(
        out / "element_size.png",
        [s["mesh_nodes"] for s in ss],
        [s["fem_error_rel_l2"] for s in ss],
        [f"{s['prostate_element_mm']:g} mm" for s in ss],
        "mesh nodes",
        "FEM displacement error (rel. L2, median of the loads)",
        [s["pareto"] for s in ss],
    )
    g = data["box_grading"]
    _plot(
        out / "box_grading.png",
        [r["mesh_nodes"] for r in g],
        [r["fem_error_rel_l2"] for r in g],
        [f"{r['far_element_mm']:g} mm" for r in g],
        "mesh nodes",
        "FEM displacement error (rel. L2, median of the loads)",
        [r["pareto"] for r in g],
    )
    m = data["machine"]
    md = [
        f"# brachyprep bench ({data['mode']}) — {data['patient']}",
        "",
        f"machine: {m['platform']}, {m['cpus']} cores, python {m['python']}; "
        + ", ".join(f"{k} {v}" for k, v in m.items() if k not in ("platform", "cpus", "python")),
        "",
        "`*` / pareto = not beaten on both cost and error by another configuration of the sweep.",
        "",
        "## Culling threshold",
        "",
        "![culling](culling.png)",
        "",
        "Fixed nodes: the default boundary's prostate patch, which the culling changes (a patch of 3 is a "
        "near-point support, and the build warns).",
        "",
        table(
            [
                "threshold mm",
                "contour nodes",
                "Hausdorff to contours mm",
                "volume error %",
                "mesh nodes",
                "fixed nodes",
                "K^-1 s",
                "build s",
                "pareto",
            ],
            [
                [
                    c["threshold_mm"],
                    c["contour_nodes"],
                    c["hausdorff_mm"],
                    c["volume_error_pct"],
                    c["mesh_nodes"],
                    c.get("fixed_nodes", "n/a"),  # not recorded by runs before the column existed
                    c["kinv_s"],
                    c["build_s"],
                    "*" if c["pareto"] else "",
                ]
                for c in cull
            ],
        ),
        "",
        f"## Element size (prostate h, box {BOX_FACTOR:g} h)",
        "",
        (
            "FEM error: relative L2 of the displacement over the tagged voxels inside the prostate (every 4th pixel) "
            if data.get("images", True)
            else f"FEM error (no image series: sampled on a {GRID_SPACING:g} mm grid over the prostate instead of "
            "voxels): relative L2 of the displacement inside the prostate "
        )
        + f"under {3 * len(LOAD_HOLES) * len(LOAD_DEPTHS)} loads of {LOAD_N} N each (along x, y and z; Gaussian "
        f"density, {LOAD_SIGMA:g} mm wide, about hole {', '.join(LOAD_HOLES)}'s path at "
        f"{', '.join(f'{100 * d:g}' for d in LOAD_DEPTHS)} "
        "% of the gland's length), against the finest mesh (the last row): the median and the largest over the "
        "loads.  These builds hold the box faces zmin, zmax, ymin (the same boundary for every mesh; the default "
        "prostate patch is a node set that changes with the mesh).",
        "",
        "![element size](element_size.png)",
        "",
        table(
            [
                "prostate element mm",
                "mesh nodes",
                "mesh s",
                "K^-1 s",
                "tag s",
                "bundle MB",
                "step ms",
                "FEM error (median)",
                "FEM error (max)",
                "pareto",
            ],
            [
                [
                    s["prostate_element_mm"],
                    s["mesh_nodes"],
                    s["stage_s"].get("mesh", 0.0),
                    s["stage_s"].get("kinv", 0.0),
                    s["stage_s"].get("tag", 0.0),
                    s["bundle_mb"],
                    s["step_ms"],
                    "reference" if s.get("reference") else s["fem_error_rel_l2"],
                    "" if s.get("reference") else s["fem_error_max"],
                    "*" if s["pareto"] else "",
                ]
                for s in sizes
            ],
        ),
        "",
        "## Box grading (the default sizes and boundary)",
        "",
        "The box's element size grows from box.element_size (14 mm) within 5 mm of the structures to the far size "
        "at 30 mm and beyond; far = 14 mm is the thesis's uniform box.  FEM error as above, with the default "
        "prostate patch held (the same node set in all these builds: the surfaces are kept), against a uniform mesh "
        f"of prostate {data['box_grading_reference']['prostate_element_mm']:g} mm / box "
        f"{data['box_grading_reference']['box_element_mm']:g} mm ({data['box_grading_reference']['mesh_nodes']} "
        "nodes).",
        "",
        "![box grading](box_grading.png)",
        "",
        table(
            [
                "far element mm",
                "mesh nodes",
                "K^-1 s",
                "bundle MB",
                "step ms",
                "FEM error (median)",
                "FEM error (max)",
                "pareto",
            ],
            [
                [
                    g["far_element_mm"],
                    g["mesh_nodes"],
                    g["kinv_s"],
                    g["bundle_mb"],
                    g["step_ms"],
                    g["fem_error_rel_l2"],
                    g["fem_error_max"],
                    "*" if g["pareto"] else "",
                ]
                for g in data["box_grading"]
            ],
        ),
        "",
        "## Meshers on the same tiled surfaces (the default scene)",
        "",
        f"Mesh quality targets: at most {TARGET['nodes']} nodes, dihedral angles within {TARGET['dihedral_min_deg']:g}-"
        f"{TARGET['dihedral_max_deg']:g} degrees, aspect ratio at most {TARGET['aspect_ratio_max']:g}, every interface "
        "triangle kept.  Thesis (GiD): 570 nodes, 2801 tets, 9.94 / 159.49 degrees, aspect ratio < 15.",
        "",
        mesher_table(data["meshers"]),
        "",
        "## K^-1 mode and precision (the default scene)",
        "",
        "Displacement error: relative L2 over all nodes of a simulated insertion (D4 to 40 mm, rigid needle) "
        "against the full float64 inverse.",
        "",
        table(
            ["mode", "dtype", "K^-1 s", "block MB", "bundle MB", "residual", "float32 error", "displacement error"],
            [
                [
                    k["mode"],
                    k["dtype"],
                    k["kinv_s"],
                    k["block_mb"],
                    k["bundle_mb"],
                    k["residual"],
                    k["float32_error"],
                    "reference" if k["reference"] else k["displacement_error"],
                ]
                for k in data["kinv"]
            ],
        ),
        "",
        "## Tag stride (the default scene)" + ("" if data.get("images", True) else ": skipped, no image series"),
        "",
        "The walk corrects the coarser start elements, so the TRUS map differs from stride 1 by rounding at most; "
        + (
            "stride trades tag time and bundle size against the margin shortcut, which needs stride 1."
            if _stride_saves_bundle(data)
            else "stride trades tag time against the margin shortcut, which needs stride 1 (the bundle stores the "
            "tags' elements only, so it saves a few MB there at most)."
        ),
        "",
        table(
            ["stride", "tag s", "bundle MB", "TRUS ms per frame", "grey difference from stride 1 (max)"],
            [[t["stride"], t["tag_s"], t["bundle_mb"], t["trus_ms"], t["grey_difference_max"]] for t in data["tags"]],
        ),
        "",
        f"## Growth with mesh size ({sizes[0]['mesh_nodes']} to {sizes[-1]['mesh_nodes']} nodes, the element-size "
        "sweep)",
        "",
        "b is fitted to seconds ~ nodes^b; peak memory is the process's resident high-water mark during the stage "
        "(Linux VmHWM, reset before each stage; every variant is built in a fresh process, so it includes only what "
        "the same build's earlier stages hold).",
        "",
        table(
            [
                "stage",
                "b",
                f"s at {sizes[0]['mesh_nodes']}",
                f"s at {sizes[-1]['mesh_nodes']}",
                f"peak MiB at {sizes[0]['mesh_nodes']}",
                f"peak MiB at {sizes[-1]['mesh_nodes']}",
            ],
            [
                [
                    k,
                    v["exponent"],
                    v["seconds_small"],
                    v["seconds_large"],
                    "n/a" if v["peak_mb_small"] is None else v["peak_mb_small"],
                    "n/a" if v["peak_mb_large"] is None else v["peak_mb_large"],
                ]
                for k, v in data["growth"].items()
            ],
        ),
        "",
        f"## TRUS interpolation (the needle inserted 40 mm at {LOAD_HOLE}, the default scene)"
        + ("" if data.get("images", True) else ": skipped, no image series"),
        "",
        table(
            ["interpolation", "ms per frame", "grey error mean", "grey error p99"],
            [[t["interpolation"], t["ms"], t["grey_error_mean"], t["grey_error_p99"]] for t in data["trus"]],
        ),
        "",
        "## Stability",
        "",
        "FEM rows: a 5 x 5 x 9-node block, 2 mm tets, base fixed: condition number of K, relative residual ||K X - "
        "I|| / sqrt(n) and backward error of the inverse.  Small-dihedral rows: two tets, the solve's relative "
        "residual.  Switch row: condition number of the compliance C (12 nodes along the D4 path), relative drift of "
        "the updated working matrix from a fresh one (residual column) and that drift over cond (backward-error "
        "column).  Needle rows: condition number of the knot compliance, Euler-Bernoulli error of the tip deflection "
        "(residual column) and orthogonal coupling (backward-error column).",
        "",
        table(
            ["case", "condition", "residual / EB error", "backward error / coupling", "finite"],
            [[r["case"], r["condition"], r["residual"], r["backward_error"], r["finite"]] for r in data["stability"]],
        ),
        "",
        "Contour and meshing cases (small synthetic patients, built to renumbering): each builds, or fails with a "
        "one-line error; the error column is the case's own measure.",
        "",
        table(
            ["case", "outcome", "nodes", "min dihedral", "max dihedral", "conforming", "measure", "error"],
            [
                [
                    r["case"],
                    r["outcome"],
                    r.get("nodes", ""),
                    r.get("dihedral_min_deg", ""),
                    r.get("dihedral_max_deg", ""),
                    r.get("conforming", ""),
                    r.get("measure", ""),
                    r.get("error", ""),
                ]
                for r in data["geometry_stability"]
            ],
        ),
        "",
    ]
    atomic_write_text(out / "bench.md", "\n".join(md))
    atomic_write_text(out / "bench.json", json.dumps(data, indent=1, default=float))
