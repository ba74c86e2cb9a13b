"""``brachyprep export`` on data it was not written against: every format for the sample (tet10 and tet4),
generated patients of other seeds and sizes, everyday contour variations (a touching urethra, a bilobed
base, a touching bladder) and the Eclipse phantom's real RTSTRUCT; each file read back and checked.

    python -m brachyprep.benchmarks.bench_export [--patients 3]

Per case: nodes, 10-node or 4-node; for each format whether it read back with the bundle's points, tets,
region ids and fixed set (meshio; gmsh's physical groups for MSH; the SOFA scene's references), and its
export time; for the Slicer folder the distance (mm) from the exported prostate surface's vertices, in
LPS, to the nearest ContourData point of the case's RTSTRUCT (median / 90th percentile): about 0 where the
mesh keeps the tiled surface (its vertices are culled contour nodes), up to the MMG adaptation's
deviation where it remeshed the surfaces.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine_info, rtstruct_points, table

FORMATS = (("vtu", ".vtu"), ("msh", ".msh"), ("msh22", ".msh"), ("inp", ".inp"), ("mesh", ".mesh"), ("sofa", ".scn"))


def _check(b, fmt: str, path: Path) -> bool:
    """The exported file holds the bundle's points, tets, regions and fixed nodes."""
    import meshio

    quadratic = b.element == "tet10" and fmt not in ("mesh", "sofa")
    pts = b.fe_points if quadratic else b.points
    tets = b.tets10 if quadratic else b.tets
    fixed = np.sort(b.read("/fem/fixed_nodes")) if quadratic else np.flatnonzero(b.read("/VTKHDF/PointData/fixed"))
    kind = "tetra10" if quadratic else "tetra"
    if fmt == "sofa":
        root = ET.parse(path).getroot()
        mesh = meshio.read(path.parent / root.find(".//MeshGmshLoader").get("filename"))
        held = np.sort(np.array(root.find(".//FixedConstraint").get("indices").split(), np.int64))
        per = [
            np.array(root.find(f".//Node[@name='{n}']/TetrahedronSetTopologyContainer").get("tetrahedra").split(), int)
            for i, n in enumerate(b.region_names)
            if np.any(b.region == i)
        ]
        return bool(
            np.allclose(mesh.points, pts)
            and np.array_equal(held, fixed)
            and np.array_equal(
                np.concatenate(per).reshape(-1, 4),
                np.concatenate([b.tets[b.region == i] for i in range(len(b.region_names)) if np.any(b.region == i)]),
            )
        )
    m = meshio.read(path)
    blocks = [c for c in m.cells if c.type == kind]
    got = np.concatenate([c.data for c in blocks])
    if fmt in ("msh", "msh22"):
        order = np.concatenate([np.flatnonzero(b.region == r) for r in range(len(b.region_names))])
        region_ok = np.array_equal(got, tets[order])
        held = np.sort(np.concatenate([c.data.ravel() for c in m.cells if c.type == "vertex"]))
    elif fmt == "inp":
        region_ok = np.array_equal(got, tets) and all(
            np.array_equal(
                np.sort(np.concatenate([s for s in m.cell_sets[n.upper()] if s is not None])),
                np.flatnonzero(b.region == i),
            )
            for i, n in enumerate(b.region_names)
            if np.any(b.region == i)
        )
        held = np.sort(m.point_sets["FIXED"])
    else:
        key = "region" if fmt == "vtu" else "medit:ref"
        want = b.region if fmt == "vtu" else b.region + 1
        region_ok = np.array_equal(got, tets) and np.array_equal(m.cell_data[key][0], want)
        held = np.flatnonzero(m.point_data["fixed" if fmt == "vtu" else "medit:ref"])
    return bool(np.allclose(m.points, pts) and region_ok and np.array_equal(held, fixed))


def _case(name: str, patient: Path, out: Path, work: Path, scene: Path | None, overrides=None, aliases=("prostate",)):
    from scipy.spatial import cKDTree

    from brachyprep.pipeline.engine.build import build
    from brachyprep.pipeline.export import export_bundle
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
    from brachyprep.runtime.errors import BrachyprepError

    try:
        r = build(patient, outdir=out, scene_file=scene, scene_overrides=overrides)
    except BrachyprepError as e:
        return [name, "does not build: " + str(e).splitlines()[0][:100]] + [""] * (len(FORMATS) + 3)
    row: list = [name]
    with open_bundle(r.outdir / BUNDLE_FILE_NAME) as b:
        row += [len(b.points), b.element]
        for fmt, suffix in FORMATS:
            path = work / f"{fmt}{suffix}"
            t0 = time.perf_counter()
            export_bundle(b, fmt, path, force=True)
            dt = time.perf_counter() - t0
            row.append(f"{'ok' if _check(b, fmt, path) else 'MISMATCH'} {dt:.2f} s")
        t0 = time.perf_counter()
        export_bundle(b, "slicer", work / "slicer", force=True)
        dt = time.perf_counter() - t0
        contour = rtstruct_points(patient, aliases)
        surf = work / "slicer" / "prostate.vtp"
        if contour is not None and surf.exists():
            import pyvista as pv

            d, _ = cKDTree(contour).query(np.asarray(pv.read(surf).points))
            row.append(f"{np.median(d):.3g} / {np.percentile(d, 90):.3g} ({dt:.2f} s)")
        else:
            row.append(f"no prostate contour ({dt:.2f} s)")
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=3, help="generated patients (bench_mechanics's generator)")
    args = ap.parse_args(argv)
    from brachyprep.benchmarks.bench_mechanics import ECLIPSE_SCENE, generated_specs
    from brachyprep.samples.generate import generate, sample_dir
    from brachyprep.samples.synthetic import VARIATION_SCENE, anatomy_patient

    print(machine_info())
    rows = []
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        scratch = work / "x"
        scratch.mkdir()
        rows.append(_case("sample", sample_dir(), work / "s", scratch, None))
        rows.append(_case("sample, tet4", sample_dir(), work / "s4", scratch, None, {"kinv": {"element": "tet4"}}))
        for name, spec in generated_specs(args.patients, 7):
            d = work / f"g{len(rows)}"
            generate(d, spec)
            shutil.copy(sample_dir() / "scene.toml", d / "scene.toml")
            rows.append(_case(name, d, work / f"o{len(rows)}", scratch, None))
        vscene = work / "variation.toml"
        vscene.write_text(VARIATION_SCENE)
        for variation in ("urethra_touching", "bilobed_base", "bladder_touching"):
            d = anatomy_patient(work / f"v{len(rows)}", variation, seed=3)
            rows.append(_case(f"variation {variation} (seed 3)", d, work / f"o{len(rows)}", scratch, vscene))
        eclipse = Path(__file__).resolve().parent.parent / "tests" / "data" / "rtstruct" / "eclipse_prostate_phantom"
        if eclipse.is_dir():
            scene = work / "eclipse.toml"
            scene.write_text(ECLIPSE_SCENE)
            rows.append(
                _case(
                    "Eclipse phantom (real RTSTRUCT, PTV as prostate)",
                    eclipse,
                    work / "ecl",
                    scratch,
                    scene,
                    None,
                    ("ptv",),
                )
            )
    print(
        "Each format exported and read back (meshio; MSH: the region-ordered tets and the fixed point group; SOFA: "
        "the scene's mesh, fixed indices and per-region tets): ok or MISMATCH, and the export's time"
    )
    print(
        table(
            [
                "case",
                "nodes",
                "element",
                *[f for f, _ in FORMATS],
                "slicer: prostate vertices to RTSTRUCT points mm, median / p90",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
