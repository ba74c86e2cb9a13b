"""Meshers on the same surfaces: gmsh Frontal / Delaunay / HXT (with and without optimisation and
brachyprep's repair), TetGen and fTetWild -> nodes, tets, time, dihedral range, aspect ratio,
conformity, and whether issue 5's targets are met.

    pip install tetgen pytetwild        # optional: the comparison meshers
    python benchmarks/bench_meshers.py [--repeats N]

The surfaces are the sample's tiled structures (kept, as the default scene does)
and its box faces graded from 14 mm near the structures to 60 mm (the default scene).
Targets (issue 5): at most 600 nodes, dihedral angles within 15-150 degrees, no aspect
ratio above 10, every interface triangle kept.  "conforming" is the fraction of the structures'
interface triangles that are faces of the volume mesh (fTetWild does not keep
its input surface, only an envelope of it).  Times are medians of --repeats
runs on the 2-core machine; the baseline in the same run is gmsh Delaunay.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine_info, median_time, table  # noqa: E402

from brachyprep.pipeline import gmshio, quality  # noqa: E402
from brachyprep.pipeline.build import build  # noqa: E402
from brachyprep.pipeline.mesh import configure as mesh_cfg, mesh  # noqa: E402
from brachyprep.pipeline.renumber import right_handed  # noqa: E402
from brachyprep.pipeline.scene import load_scene  # noqa: E402
from brachyprep.samples.generate import sample_dir  # noqa: E402


def _conforming(tets: np.ndarray, interfaces: list[np.ndarray]) -> float:
    tris = np.concatenate(interfaces)
    try:
        own = quality.face_owners(tets, tris)
    except ValueError:
        return 0.0
    return float(np.mean(np.all(own >= 0, axis=1)))


def _row(name, t, base, pts, tets, interfaces):
    tets, flipped = right_handed(pts, tets, degenerate=0.0)
    s = quality.summary(pts, tets)
    over10 = sum(r["count"] for r in s["aspect_ratio_table"] if r["range"] in ("10-15", ">15"))
    conf = _conforming(tets, interfaces)
    ok = (len(pts) <= 600 and s["dihedral_min_deg"] >= 15.0 and s["dihedral_max_deg"] <= 150.0
          and s["aspect_ratio_max"] <= 10.0 and conf == 1.0)
    return [name, len(pts), len(tets), t, base / t, s["dihedral_min_deg"], s["dihedral_max_deg"], s["aspect_ratio_max"], over10,
            conf, "yes" if ok else "no"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(machine_info())
    with tempfile.TemporaryDirectory() as tmp:
        res = build(sample_dir(), outdir=Path(tmp), until="tile")
    surfaces = res.artifacts["tile"]
    cfg = mesh_cfg(load_scene(sample_dir() / "scene.toml"))
    rows = []
    runs = {}
    variants = {"": (True, True), " (no repair)": (True, False), " (no optimisation, no repair)": (False, False)}
    for algo in ("delaunay", "frontal", "hxt"):
        for label, (opt, rep) in variants.items():
            c = dataclasses.replace(cfg, algorithm=algo, optimize=opt, repair=rep)
            t, m = median_time(lambda: mesh(surfaces, c), args.repeats)
            runs[(algo, label)] = (t, m)
    base = runs[("delaunay", "")][0]
    for (algo, label), (t, m) in runs.items():
        name = f"gmsh {algo}{label}" + (" = brachyprep default" if (algo, label) == (cfg.algorithm, "") else "")
        rows.append(_row(name, t, base, m.points, m.tets, [tr for _, tr in m.interfaces]))
    # The same piecewise-linear complex for TetGen and fTetWild: box + structure surfaces, one vertex table.
    ref = runs[("frontal", "")][1]
    allv = np.concatenate([s.vertices for s in surfaces.surfaces])
    box = gmshio.box_surface(ref.box, gmshio.Grading(points=allv, near=cfg.box_size, far=cfg.box_far_size,
                                                     start=cfg.box_grading[0], end=cfg.box_grading[1]))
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
            return tg.tetrahedralize(plc=True, quality=True, minratio=1.5, mindihedral=15.0, regionattrib=True, nobisect=True)

        t, out = median_time(run_tetgen, args.repeats)
        # TetGen numbers its output points so that the input points come first.
        rows.append(_row("TetGen (-pq1.5/15 -Y, regions)", t, base, out[0], np.asarray(out[1], np.int64), interfaces))
    except ImportError:
        rows.append(["TetGen: not installed (pip install tetgen)"] + [""] * 10)
    try:
        import pytetwild

        t, out = median_time(lambda: pytetwild.tetrahedralize(V, F, edge_length_abs=cfg.box_size / 2, quiet=True), args.repeats)
        rows.append(_row("fTetWild (edge 7 mm)", t, base, out[0], np.asarray(out[1], np.int64), interfaces))
    except ImportError:
        rows.append(["fTetWild: not installed (pip install pytetwild)"] + [""] * 10)
    print(table(["mesher", "nodes", "tets", "time s (median)", "x vs gmsh delaunay", "min dihedral deg", "max dihedral deg",
                 "max aspect ratio", "tets with aspect > 10", "interface triangles kept", "issue-5 targets"], rows))
    print("thesis (GiD, advancing front): 570 nodes, 2801 tets, dihedral 9.94 / 159.49 deg, aspect ratio < 15")
    t, d = runs[(cfg.algorithm, "")]
    s = quality.summary(d.points, right_handed(d.points, d.tets)[0])
    print(f"brachyprep default against the thesis: {len(d.points)} / 570 nodes ({len(d.points) / 570:.2f}x), "
          f"min dihedral {s['dihedral_min_deg']:.2f} vs 9.94 deg (+{s['dihedral_min_deg'] - 9.94:.2f}), "
          f"max dihedral {s['dihedral_max_deg']:.2f} vs 159.49 deg ({s['dihedral_max_deg'] - 159.49:+.2f}), "
          f"max aspect ratio {s['aspect_ratio_max']:.2f} vs < 15; meshing {t:.2f} s (median; target < 2 s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
