"""Meshing cases the docs cite (docs/stages/mesh.md): the sample at the default scene and the options
the page discusses, the prostate alone, and the Eclipse phantom at three culling thresholds.

    python benchmarks/bench_mesh_cases.py [--json benchmarks/results_mesh_cases.json]

Each case builds up to ``renumber`` in a fresh cache (one process, one run each: the meshing seconds
are single runs here, the medians of 3 are in results_meshers.md).  Columns: nodes and tets; the
extreme dihedral angles and the largest aspect ratio (longest edge / inscribed diameter); the tets
outside the targets (dihedral 15-150 deg, aspect <= 10); the repair's poor tets before and after it
(its window, tol.repair_*), the nodes it added and moved; the fallback's algorithm and whether its
mesh was kept; the mesh stage's seconds.  Remeshed surfaces add their volume change and Hausdorff
distance to the tiled surface per structure; each region's meshed volume against its structure's tiled
surface as drawn (where structures touch: shared interfaces, and the precedence takes the overlap).  The
JSON holds the same numbers, keyed by case, for
tests/test_docs.py to check the page's prose against.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import emit, machine_info

#: The Eclipse phantom's structures by their names in its RTSTRUCT (as tests/test_cli.py builds it).
ECLIPSE_SCENE = """[structures.prostate]
aliases = ["PTV"]
[structures.rectum]
aliases = ["Rectum"]
required = false
"""

#: The Eclipse phantom with its bladder too: it touches the PTV (tile cuts a 1.4 mm^3 overlap away).
ECLIPSE_BLADDER = {"structures": {"bladder": {"aliases": ["Bladder"], "material": "tissue", "required": False}}}

#: The Oncentra GYN set as the issue names it: the HR-CTV as the target, its rectum and bladder (which touches it).
ONCENTRA_SCENE = """[structures.prostate]
aliases = ["HR-CTV"]
[structures.rectum]
aliases = ["Rectum"]
required = false
[structures.bladder]
aliases = ["Bladder"]
material = "tissue"
required = false
"""

#: The sample with the prostate alone (the thesis's case): the other structures' aliases match nothing.
PROSTATE_ALONE = {"structures": {"urethra": {"aliases": ["absent-1"]}, "rectum": {"aliases": ["absent-2"]}}}

REMESH_ALL = {"structures": {n: {"surface": "remesh"} for n in ("prostate", "urethra", "rectum")}}


def cases(eclipse: Path | None, oncentra: Path | None = None) -> list[tuple[str, Path | None, dict]]:
    """(name, patient dir or None for the sample, scene overrides); the real sets' scene files are added
    later."""
    out: list[tuple[str, Path | None, dict]] = [
        ("sample, default", None, {}),
        ("sample, no repair", None, {"mesh": {"repair": False}}),
        ("sample, box.far_element_size 60", None, {"box": {"far_element_size": 60.0}}),
        ("sample, delaunay", None, {"mesh": {"algorithm": "delaunay"}}),
        ("sample, surfaces remeshed", None, {**REMESH_ALL, "mesh": {"adapt": "never"}}),
        ("prostate alone, no fallback", None, {**PROSTATE_ALONE, "mesh": {"fallback": "none", "adapt": "never"}}),
        ("prostate alone, default", None, PROSTATE_ALONE),
    ]
    never = {"mesh": {"adapt": "never"}}
    if eclipse is not None:
        out += [
            ("eclipse, cull 5 (default)", eclipse, {}),
            ("eclipse, cull 5, MMG off", eclipse, never),
            ("eclipse, cull 5, MMG off, no fallback", eclipse, {"mesh": {"fallback": "none", "adapt": "never"}}),
            (
                "eclipse, cull 5, no repair, no fallback",
                eclipse,
                {"mesh": {"repair": False, "fallback": "none", "adapt": "never"}},
            ),
            ("eclipse, cull 3, MMG off", eclipse, {"cull": {"threshold": 3.0}, **never}),
            ("eclipse, cull 2, MMG off", eclipse, {"cull": {"threshold": 2.0}, **never}),
            ("eclipse + bladder (touching), cull 5 (default)", eclipse, ECLIPSE_BLADDER),
            ("eclipse + bladder (touching), MMG off", eclipse, {**ECLIPSE_BLADDER, **never}),
        ]
    if oncentra is not None:
        out += [
            ("oncentra HR-CTV + rectum + bladder (touching), cull 5 (default)", oncentra, {}),
            ("oncentra HR-CTV + rectum + bladder (touching), MMG off", oncentra, never),
        ]
    return out


def measure(patient: Path, work: Path, overrides: dict, scene: Path | None) -> dict:
    """One case built up to renumber: the numbers of the table, as a dict."""
    from brachyprep.pipeline.engine.build import build
    from brachyprep.pipeline.geometry import quality
    from brachyprep.runtime.errors import BrachyprepError

    try:
        r = build(
            patient,
            outdir=work / "out",
            cache_dir=work / "cache",
            scene_file=scene,
            until="renumber",
            scene_overrides=overrides or None,
        )
    except BrachyprepError as e:
        return {"error": str(e).splitlines()[0]}
    m = r.artifacts["renumber"]
    q = quality.metrics(m.points, m.tets)
    rep = r.artifacts["mesh"].surface_report
    out = {
        "nodes": int(len(m.points)),
        "tets": int(len(m.tets)),
        "min_dihedral": float(q["min_dihedral"].min()),
        "max_dihedral": float(q["max_dihedral"].max()),
        "max_aspect": float(q["aspect_ratio"].max()),
        "outside_targets": int(np.sum(quality.outside_targets(q))),
        "radius_edge_over_2": int(np.sum(q["radius_edge"] > 2.0)),
        "mesh_seconds": float(r.records["mesh"].seconds),
        "interior_nodes_prostate": None,
    }
    if "repair" in rep:
        out["repair"] = {
            k: rep["repair"][k]
            for k in (
                "bad_before",
                "bad_after",
                "nodes_added",
                "nodes_moved",
                "min_dihedral_before",
                "max_dihedral_before",
            )
        }
    if "fallback" in rep:
        out["fallback"] = rep["fallback"]
    if "adapt" in rep:
        out["adapt"] = rep["adapt"]
    out["region_volume_change_pct"] = {
        n: v["change_pct"] for n, v in rep.get("regions", {}).items() if "change_pct" in v
    }
    out["shared_interfaces"] = "arrangement" in rep
    remeshed = {n: v for n, v in rep.items() if isinstance(v, dict) and "hausdorff_mm" in v}
    out["surfaces"] = {
        n: {"hausdorff_mm": v["hausdorff_mm"], "volume_change_pct": v["volume_change_pct"]} for n, v in remeshed.items()
    }
    # nodes strictly inside the prostate: in its tets and on no interface or box face
    pro = m.region_names.index("prostate")
    inside = np.zeros(len(m.points), bool)
    inside[np.unique(m.tets[m.region == pro])] = True
    for _, tri in m.interfaces:
        inside[np.unique(tri)] = False
    out["interior_nodes_prostate"] = int(inside.sum())
    return out


#: The columns of :func:`row`.
HEADERS = [
    "case",
    "nodes / tets",
    "prostate interior nodes",
    "dihedral min / max deg",
    "aspect max",
    "tets outside targets",
    "repair: poor before -> after",
    "fallback",
    "remeshed: volume / Hausdorff",
    "region volume vs tiled, %",
    "MMG: kept, poor tets; Hausdorff to tiled, mm",
    "mesh s",
]


def adapt_cell(c: dict) -> str:
    """MMG's part of a case (mesh summary 'adapt'): whether its mesh was kept, its poor tets, and each adapted
    structure surface's measured Hausdorff distance to its tiled surface."""
    a = c.get("adapt")
    if not a:
        return ""
    if "failed" in a:
        return "failed: " + a["failed"][:60]
    dev = " ".join(f"{n} {v['hausdorff_mm']:.2f}" for n, v in (a.get("surfaces") or {}).items())
    tries = a.get("attempts") or []
    ridges = (
        " (ridges " + ", ".join(f"{t['ridge_angle_deg']:g} deg: {t.get('poor_tets', 'failed')}" for t in tries) + ")"
        if len(tries) > 1
        else ""
    )
    return f"{'kept' if a.get('kept') else 'not kept'}, {a.get('poor_tets')}{ridges}" + (f"; {dev}" if dev else "")


def row(name: str, c: dict) -> list:
    if "error" in c:
        return [name, "does not build: " + c["error"][:100], *[""] * 10]
    rp = c.get("repair")
    fb = c.get("fallback")
    surf = "; ".join(
        f"{n} {v['volume_change_pct']:+.2f} % / {v['hausdorff_mm']:.2f} mm"
        for n, v in c["surfaces"].items()
        if abs(v["hausdorff_mm"]) > 0
    )
    return [
        name,
        f"{c['nodes']} / {c['tets']}",
        c["interior_nodes_prostate"],
        f"{c['min_dihedral']:.2f} / {c['max_dihedral']:.2f}",
        f"{c['max_aspect']:.2f}",
        c["outside_targets"],
        f"{rp['bad_before']} -> {rp['bad_after']} (+{rp['nodes_added']}, moved {rp['nodes_moved']})" if rp else "off",
        (f"{fb['algorithm']}: {fb.get('poor_tets', 'failed,')} poor, {'kept' if fb['kept'] else 'not kept'}")
        if fb
        else "",
        surf,
        ("shared interfaces: " if c.get("shared_interfaces") else "")
        + " ".join(f"{n} {v:+.1f}" for n, v in c.get("region_volume_change_pct", {}).items()),
        adapt_cell(c),
        c["mesh_seconds"],
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None, help="write the numbers here too")
    args = ap.parse_args(argv)
    from brachyprep.samples.generate import sample_dir

    data = Path(__file__).resolve().parent.parent / "tests" / "data" / "rtstruct"
    eclipse = data / "eclipse_prostate_phantom" if (data / "eclipse_prostate_phantom").is_dir() else None
    oncentra = data / "oncentra_gyn" if (data / "oncentra_gyn").is_dir() else None
    print(machine_info())
    results, rows = {}, []
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        scenes = {eclipse: work / "eclipse.toml", oncentra: work / "oncentra.toml"}
        scenes[eclipse].write_text(ECLIPSE_SCENE)
        scenes[oncentra].write_text(ONCENTRA_SCENE)
        for k, (name, patient, over) in enumerate(cases(eclipse, oncentra)):
            c = measure(patient or sample_dir(), work / f"c{k}", over, scenes.get(patient))
            results[name] = c
            rows.append(row(name, c))
    emit(HEADERS, rows, results, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
