"""Stage ``report``: the mesh quality report (thesis 3.3, Table 3.1, Fig. 3.5), as JSON and HTML.

Computed for every build from the renumbered mesh: node and tet counts per
region; element volume, edge and dihedral extremes; the thesis's aspect-ratio
and radius-edge tables; cumulative histograms of minimum edge, maximum
dihedral, volume and minimum dihedral; a 3D rendering of the region
boundaries (pyvista, off-screen; left out with a note where no renderer is
available); the interface conformity check; the warnings of the mesh stages;
and the comparison with the thesis's GiD mesh.  ``mesh.npz`` holds what is
needed to regenerate it (``brachyprep report OUTDIR``).
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.fsutil import finite
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry import quality
from brachyprep.pipeline.stages.mesh import MeshResult
from brachyprep.pipeline.stages.renumber import TetMesh

__all__ = [
    "ReportConfig",
    "QualityReport",
    "report",
    "build_report",
    "mesh_npz",
    "load_mesh_npz",
    "regenerate",
    "THESIS_MESH",
]

log = logging.getLogger(__name__)

#: The thesis's GiD mesh (3.3): the bar to beat.
THESIS_MESH = {
    "nodes": 570,
    "tets": 2801,
    "dihedral_min_deg": 9.94,
    "dihedral_max_deg": 159.49,
    "aspect_ratio_max_bin": "10-15",
    "radius_edge_over_2": 20,
    "edge_min_mm": 3.06,
    "edge_max_mm": 24.04,
    "volume_min_mm3": 6.67,
    "volume_max_mm3": 719.41,
}


@dataclass(frozen=True)
class ReportConfig:
    render: bool = True


def configure(scene: Scene) -> ReportConfig:
    return ReportConfig()


#: Where the identification table goes in the HTML: filled when the files are written (:func:`identify`),
#: so that the cached report does not depend on scene keys it does not read.
IDENT_MARK = "<!--brachyprep:identification-->"


#: How many of the worst elements the report lists and marks.
WORST_LISTED = 20


@dataclass(frozen=True)
class QualityReport:
    data: dict
    html: bytes
    npz: bytes
    warnings: tuple[str, ...] = ()

    def summary(self) -> dict:
        d = self.data["overall"]
        return {k: d[k] for k in ("nodes", "tets", "dihedral_min_deg", "dihedral_max_deg", "aspect_ratio_max")}


def mesh_npz(m: TetMesh) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        points=m.points,
        tets=m.tets,
        region=m.region,
        region_names=np.array(m.region_names),
        interface_names=np.array([n for n, _ in m.interfaces]),
        **{f"interface_{i}": t for i, (_, t) in enumerate(m.interfaces)},
    )
    return buf.getvalue()


def load_mesh_npz(data: bytes) -> dict:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        names = [str(n) for n in z["interface_names"]]
        return {
            "points": z["points"],
            "tets": z["tets"],
            "region": z["region"],
            "region_names": [str(n) for n in z["region_names"]],
            "interfaces": {n: z[f"interface_{i}"] for i, n in enumerate(names)},
        }


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode()


def _histograms(m: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5))
    for ax, (key, label) in zip(
        axes.ravel(),
        [
            ("min_edge", "minimum edge (mm)"),
            ("max_dihedral", "maximum dihedral (deg)"),
            ("volume", "volume (mm^3)"),
            ("min_dihedral", "minimum dihedral (deg)"),
        ],
    ):
        v = np.sort(m[key])
        ax.step(v, np.arange(1, len(v) + 1), where="post")
        ax.set_xlabel(label)
        ax.set_ylabel("elements (cumulative)")
        ax.grid(alpha=0.3)
    fig.suptitle("Cumulative histograms (thesis Fig. 3.5)")
    out = _png(fig)
    plt.close(fig)
    return out


def _render(points: np.ndarray, interfaces: dict[str, np.ndarray], box: np.ndarray | None) -> str:
    import pyvista as pv
    import vtk

    vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_OFF)  # no X server here is expected, not news
    pl = pv.Plotter(off_screen=True, window_size=(900, 700))
    colours = ["tan", "gold", "sienna", "steelblue", "seagreen", "orchid"]
    for i, (name, tris) in enumerate(interfaces.items()):
        surf = pv.PolyData(points, np.c_[np.full(len(tris), 3), tris].ravel())
        pl.add_mesh(surf, color=colours[i % len(colours)], show_edges=True, opacity=0.5, label=name)
    if box is not None:
        pl.add_mesh(
            pv.Box(bounds=(box[0, 0], box[1, 0], box[0, 1], box[1, 1], box[0, 2], box[1, 2])).extract_all_edges(),
            color="black",
        )
    pl.add_legend()
    pl.camera_position = "iso"
    return _image(pl)


def _targets() -> dict:
    from brachyprep.runtime.tolerances import tol

    return {
        "dihedral_min_deg": tol.target_min_dihedral,
        "dihedral_max_deg": tol.target_max_dihedral,
        "aspect_ratio_max": tol.target_max_aspect,
    }


def _badness(m: dict, t: dict) -> np.ndarray:
    """Per tet, its worst exceedance of a target as a fraction of it (> 0: outside; the ranking of the
    report's worst elements)."""
    return np.max(
        [
            (t["dihedral_min_deg"] - m["min_dihedral"]) / t["dihedral_min_deg"],
            (m["max_dihedral"] - t["dihedral_max_deg"]) / (180.0 - t["dihedral_max_deg"]),
            (m["aspect_ratio"] - t["aspect_ratio_max"]) / t["aspect_ratio_max"],
        ],
        axis=0,
    )


def worst_elements(points, tets, region, region_names, m: dict, k: int = WORST_LISTED) -> list[dict]:
    """The k tets furthest from (or nearest to) the quality targets: id, region, centroid (mm, scene
    frame), dihedral range, aspect ratio, radius-edge ratio, volume."""
    bad = _badness(m, _targets())
    order = np.argsort(-bad, kind="stable")[:k]
    c = points[tets[order]].mean(axis=1)
    return [
        {
            "tet": int(e),
            "region": region_names[int(region[e])],
            "centroid_mm": [round(float(v), 2) for v in c[i]],
            "dihedral_min_deg": float(m["min_dihedral"][e]),
            "dihedral_max_deg": float(m["max_dihedral"][e]),
            "aspect_ratio": float(m["aspect_ratio"][e]),
            "radius_edge": float(m["radius_edge"][e]),
            "volume_mm3": float(m["volume"][e]),
            "outside_targets": bool(bad[e] > 0),
        }
        for i, e in enumerate(order)
    ]


def _gmsh_measures(points, tets, region, region_names) -> dict:
    """gmsh's minSICN and gamma (one call, :func:`gmshio.element_qualities`): overall and per region."""
    from brachyprep.pipeline.adapters.gmshio import element_qualities

    q = element_qualities(points, tets)
    out = {"overall": {k: {"min": float(v.min()), "median": float(np.median(v))} for k, v in q.items()}}
    out["regions"] = {
        name: {k: float(v[region == i].min()) for k, v in q.items()}
        for i, name in enumerate(region_names)
        if np.any(region == i)
    }
    return out


def _region_histograms(m: dict, region, region_names) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = _targets()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (key, label, lim) in zip(
        axes,
        [
            ("min_dihedral", "minimum dihedral (deg)", t["dihedral_min_deg"]),
            ("max_dihedral", "maximum dihedral (deg)", t["dihedral_max_deg"]),
            ("aspect_ratio", "aspect ratio", t["aspect_ratio_max"]),
        ],
        strict=True,
    ):
        for i, name in enumerate(region_names):
            v = m[key][region == i]
            if v.size:
                ax.hist(v, bins=30, histtype="step", label=f"{name} ({v.size})")
        ax.axvline(lim, color="red", lw=1, ls="--", label="target")
        ax.set_xlabel(label)
        ax.set_ylabel("elements")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Per region (the red line is the target)")
    out = _png(fig)
    plt.close(fig)
    return out


def _image(pl) -> str:
    img = pl.screenshot(return_img=True)
    pl.close()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    plt.imsave(buf, img, format="png")
    return base64.b64encode(buf.getvalue()).decode()


def _grid(points, tets, region):
    import pyvista as pv

    g = pv.UnstructuredGrid({pv.CellType.TETRA: np.asarray(tets)}, np.asarray(points, float))
    g.cell_data["region"] = np.asarray(region)
    return g


def _clip_view(points, tets, region, region_names) -> tuple[str, str]:
    """The volume mesh cut (whole cells) by the plane x = the prostate's (or the first structure's)
    centre, coloured by region, with axes (scene frame) and a ruler in mm; and the caption."""
    import pyvista as pv

    g = _grid(points, tets, region)
    target = next((i for i, n in enumerate(region_names) if n == "prostate"), 1 if len(region_names) > 1 else 0)
    sel = region == target
    x0 = float(points[np.unique(tets[sel])][:, 0].mean()) if sel.any() else float(points[:, 0].mean())
    cut = g.clip(normal=(-1.0, 0.0, 0.0), origin=(x0, 0.0, 0.0), crinkle=True)
    pl = pv.Plotter(off_screen=True, window_size=(900, 700))
    colours = ["lightgrey", "gold", "sienna", "steelblue", "seagreen", "orchid"]
    for i, name in enumerate(region_names):
        part = cut.extract_cells(np.flatnonzero(cut.cell_data["region"] == i)) if cut.n_cells else None
        if part is not None and part.n_cells:
            pl.add_mesh(part, color=colours[i % len(colours)], show_edges=True, label=name)
    lo, hi = points.min(axis=0), points.max(axis=0)
    pl.add_ruler(pointa=(x0, lo[1], lo[2]), pointb=(x0, lo[1], hi[2]), title="z (mm)", label_format="%.0f")
    pl.add_axes(xlabel="x", ylabel="y", zlabel="z")
    pl.add_legend()
    mid = ((lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2)
    pl.camera_position = [(x0 - 3 * (hi[0] - lo[0]), *mid), (x0, *mid), (0.0, -1.0, 0.0)]
    pl.reset_camera()
    pl.camera.zoom(1.4)
    caption = (
        f"cut at x = {x0:.1f} mm (whole cells on the far side), seen from -x; scene frame: x, y in the image "
        "plane, z along the probe and the needles"
    )
    return _image(pl), caption


def _worst_view(points, tets, region, interfaces, worst: list[dict]) -> str:
    """The structures' boundaries, translucent, and the listed worst tets in red, numbered by rank."""
    import pyvista as pv

    pl = pv.Plotter(off_screen=True, window_size=(900, 700))
    for tris in interfaces.values():
        pl.add_mesh(pv.PolyData(points, np.c_[np.full(len(tris), 3), tris].ravel()), color="tan", opacity=0.15)
    ids = np.array([w["tet"] for w in worst], np.int64)
    g = _grid(points, tets[ids], np.zeros(len(ids)))
    pl.add_mesh(g, color="red", show_edges=True)
    pl.add_point_labels(
        np.array([w["centroid_mm"] for w in worst]),
        [str(k + 1) for k in range(len(worst))],
        font_size=14,
        point_size=1,
        shape_opacity=0.5,
        always_visible=True,
    )
    lo, hi = points.min(axis=0), points.max(axis=0)
    pl.add_mesh(pv.Box(bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])).extract_all_edges(), color="black")
    pl.add_axes(xlabel="x", ylabel="y", zlabel="z")
    pl.camera_position = "iso"
    pl.camera.zoom(1.3)
    return _image(pl)


def _mark(ok: bool | None) -> str:
    return "" if ok is None else ('<td class="pass">pass</td>' if ok else '<td class="fail">FAIL</td>')


def _kv_rows(d: dict, prefix: str = "") -> str:
    rows = []
    for k, v in d.items():
        if isinstance(v, dict):
            rows.append(_kv_rows(v, f"{prefix}{k}."))
        else:
            val = f"{v:.4g}" if isinstance(v, float) else html.escape(json.dumps(v) if isinstance(v, list) else str(v))
            rows.append(f"<tr><td style='text-align:left'>{html.escape(prefix + str(k))}</td><td>{val}</td></tr>")
    return "".join(rows)


def build_report(
    points: np.ndarray,
    tets: np.ndarray,
    region: np.ndarray,
    region_names: list[str],
    interfaces: dict[str, np.ndarray],
    box: np.ndarray | None = None,
    warnings: list[str] | None = None,
    render: bool = True,
    mesh_summary: dict | None = None,
    ident: dict | None = None,
) -> tuple[dict, bytes]:
    """The report as (JSON-compatible dict, HTML bytes).

    mesh_summary : the mesh stage's summary (repair, fallback, MMG adaptation, surfaces, support), shown as
        it is; ident : identification (e.g. the scene's SHA-256; with the brachyprep version and the date,
        see :func:`identify`), shown at the top; None leaves its place to be filled when the files are written."""
    m = quality.metrics(points, tets)
    overall = {"nodes": int(len(points)), **quality.summary(points, tets)}
    overall["radius_edge_over_2"] = int(np.sum(m["radius_edge"] > 2.0))
    targets = _targets()
    outside = quality.outside_targets(m)
    overall["outside_targets"] = int(outside.sum())
    per_region = {}
    for i, name in enumerate(region_names):
        sel = region == i
        per_region[name] = {
            "tets": int(sel.sum()),
            "nodes": int(len(np.unique(tets[sel]))),
            "dihedral_min_deg": float(m["min_dihedral"][sel].min()) if sel.any() else None,
            "dihedral_max_deg": float(m["max_dihedral"][sel].max()) if sel.any() else None,
            "aspect_ratio_max": float(m["aspect_ratio"][sel].max()) if sel.any() else None,
            "outside_targets": int(outside[sel].sum()),
        }
    conf = quality.conformity(tets, region, interfaces, {n: i for i, n in enumerate(region_names)})
    checks = {
        "dihedral_min_deg": bool(overall["dihedral_min_deg"] >= targets["dihedral_min_deg"]),
        "dihedral_max_deg": bool(overall["dihedral_max_deg"] <= targets["dihedral_max_deg"]),
        "aspect_ratio_max": bool(overall["aspect_ratio_max"] <= targets["aspect_ratio_max"]),
        "inverted": overall["inverted"] == 0,
        "conforming": all(c["conforming"] for c in conf.values()),
    }
    worst = worst_elements(points, tets, region, region_names, m)
    try:
        gm = _gmsh_measures(points, tets, region, region_names)
    except Exception as exc:  # noqa: BLE001 - gmsh missing or failing: the rest of the report stands
        gm = {"error": f"{type(exc).__name__}: {exc}"}
    data = {
        "overall": overall,
        "targets": targets,
        "checks": checks,
        "regions": per_region,
        "conformity": conf,
        "gmsh_quality": gm,
        "worst_elements": worst,
        "mesh": mesh_summary or {},
        "thesis": THESIS_MESH,
        "warnings": list(warnings or []),
    }
    hist = _histograms(m)
    region_hist = _region_histograms(m, region, region_names)
    pictures: dict[str, str | None] = {}
    notes: dict[str, str] = {}
    for key, fn in (
        ("boundaries", lambda: _render(points, interfaces, box)),
        ("clip", lambda: _clip_view(points, tets, region, region_names)),
        ("worst", lambda: _worst_view(points, tets, region, interfaces, worst)),
    ):
        if not render:
            pictures[key], notes[key] = None, "rendering switched off"
            continue
        try:
            got = fn()
        except Exception as exc:  # noqa: BLE001 - no OpenGL here: the report is still complete without the pictures
            pictures[key], notes[key] = None, f"3D rendering unavailable: {type(exc).__name__}: {exc}"
            continue
        if isinstance(got, tuple):
            pictures[key], notes[key] = got
        else:
            pictures[key] = got
    data["render"] = "ok" if all(pictures.values()) else next(v for k, v in notes.items() if pictures[k] is None)

    def picture(key: str, alt: str) -> str:
        img = pictures.get(key)
        cap = notes.get(key, "")
        if img is None:
            return f"<p>{html.escape(cap)}</p>"
        return f'<img src="data:image/png;base64,{img}" alt="{alt}">' + (f"<p>{html.escape(cap)}</p>" if cap else "")

    rows = "".join(
        f"<tr><td>{k}</td><td>{v['count']}</td></tr>"
        for k, v in ((r["range"], r) for r in overall["aspect_ratio_table"])
    )
    rows2 = "".join(f"<tr><td>{r['range']}</td><td>{r['count']}</td></tr>" for r in overall["radius_edge_table"])

    def f2(v) -> str:
        return "-" if v is None else f"{v:.2f}"

    regions = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{r['nodes']}</td><td>{r['tets']}</td><td>{f2(r['dihedral_min_deg'])}</td>"
        f"<td>{f2(r['dihedral_max_deg'])}</td><td>{f2(r['aspect_ratio_max'])}</td><td>{r['outside_targets']}</td>"
        + (
            f"<td>{gm['regions'][n]['minSICN']:.3f}</td><td>{gm['regions'][n]['gamma']:.3f}</td>"
            if "regions" in gm and n in gm["regions"]
            else "<td>-</td><td>-</td>"
        )
        + "</tr>"
        for n, r in per_region.items()
        if r["tets"]
    )
    confrows = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{c['triangles']}</td><td>{c['one_inside_one_outside']}</td>"
        f"<td>{'yes' if c['conforming'] else 'NO'}</td></tr>"
        for n, c in conf.items()
    )
    worstrows = "".join(
        f"<tr><td>{i + 1}</td><td>{w['tet']}</td><td>{html.escape(w['region'])}</td>"
        f"<td>{', '.join(f'{v:.1f}' for v in w['centroid_mm'])}</td><td>{w['dihedral_min_deg']:.2f}</td>"
        f"<td>{w['dihedral_max_deg']:.2f}</td><td>{w['aspect_ratio']:.2f}</td><td>{w['volume_mm3']:.2f}</td>"
        f"{_mark(not w['outside_targets'])}</tr>"
        for i, w in enumerate(worst)
    )
    gmrow = (
        f"<tr><td>gmsh minSICN (min / median; 1 = regular, &lt; 0 inverted)</td><td>{gm['overall']['minSICN']['min']:.3f}"
        f" / {gm['overall']['minSICN']['median']:.3f}</td><td></td><td>&gt; 0</td>"
        f"{_mark(gm['overall']['minSICN']['min'] > 0)}</tr>"
        f"<tr><td>gmsh gamma (min / median; 1 = regular)</td><td>{gm['overall']['gamma']['min']:.3f} / "
        f"{gm['overall']['gamma']['median']:.3f}</td><td></td><td></td><td></td></tr>"
        if "overall" in gm
        else f"<tr><td>gmsh measures</td><td colspan=4>{html.escape(gm.get('error', ''))}</td></tr>"
    )
    repair = (mesh_summary or {}).get("repair")
    mesh_rows = _kv_rows(mesh_summary or {})
    thesis = THESIS_MESH
    t = targets
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>brachyprep mesh quality</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}td.pass{{color:#070;font-weight:bold}}td.fail{{color:#b00;font-weight:bold}}img{{max-width:100%}}</style></head><body>
<h1>Mesh quality</h1>
{IDENT_MARK}
<p>{"All quality targets met." if all(checks.values()) else "<b>Some quality targets are not met</b> (FAIL below)."}
{overall["outside_targets"]} of {overall["tets"]} tets are outside the targets (dihedral angles {t["dihedral_min_deg"]:g}-{t["dihedral_max_deg"]:g} deg, aspect ratio at most {t["aspect_ratio_max"]:g}).</p>
<table><tr><th></th><th>this mesh</th><th>thesis (GiD)</th><th>target</th><th></th></tr>
<tr><td>nodes</td><td>{overall["nodes"]}</td><td>{thesis["nodes"]}</td><td></td><td></td></tr>
<tr><td>tetrahedra</td><td>{overall["tets"]}</td><td>{thesis["tets"]}</td><td></td><td></td></tr>
<tr><td>min dihedral (deg)</td><td>{overall["dihedral_min_deg"]:.2f}</td><td>{thesis["dihedral_min_deg"]}</td><td>&ge; {t["dihedral_min_deg"]:g}</td>{_mark(checks["dihedral_min_deg"])}</tr>
<tr><td>max dihedral (deg)</td><td>{overall["dihedral_max_deg"]:.2f}</td><td>{thesis["dihedral_max_deg"]}</td><td>&le; {t["dihedral_max_deg"]:g}</td>{_mark(checks["dihedral_max_deg"])}</tr>
<tr><td>max aspect ratio</td><td>{overall["aspect_ratio_max"]:.2f}</td><td>&lt; 15</td><td>&le; {t["aspect_ratio_max"]:g}</td>{_mark(checks["aspect_ratio_max"])}</tr>
<tr><td>inverted</td><td>{overall["inverted"]}</td><td></td><td>0</td>{_mark(checks["inverted"])}</tr>
<tr><td>interfaces conforming</td><td>{"yes" if checks["conforming"] else "NO"}</td><td></td><td>yes</td>{_mark(checks["conforming"])}</tr>
<tr><td>shortest / longest edge (mm)</td><td>{overall["edge_min_mm"]:.2f} / {overall["edge_max_mm"]:.2f}</td><td>{thesis["edge_min_mm"]} / {thesis["edge_max_mm"]}</td><td></td><td></td></tr>
<tr><td>min / max volume (mm<sup>3</sup>)</td><td>{overall["volume_min_mm3"]:.2f} / {overall["volume_max_mm3"]:.2f}</td><td>{thesis["volume_min_mm3"]} / {thesis["volume_max_mm3"]}</td><td></td><td></td></tr>
<tr><td>radius-edge &gt; 2</td><td>{overall["radius_edge_over_2"]}</td><td>{thesis["radius_edge_over_2"]}</td><td></td><td></td></tr>
{gmrow}</table>
<h2>Regions</h2><table><tr><th>region</th><th>nodes</th><th>tets</th><th>min dihedral</th><th>max dihedral</th><th>max aspect</th><th>outside targets</th><th>gmsh min SICN</th><th>gmsh min gamma</th></tr>{regions}</table>
<img src="data:image/png;base64,{region_hist}" alt="per-region histograms">
<h2>The {len(worst)} worst elements</h2><p>Ranked by their largest exceedance of a target, as a fraction of it (the worst first; "pass" where even that one is inside every target). Centroids in mm, scene frame.</p>
<table><tr><th>rank</th><th>tet</th><th>region</th><th>centroid x, y, z</th><th>min dihedral</th><th>max dihedral</th><th>aspect</th><th>volume mm<sup>3</sup></th><th></th></tr>{worstrows}</table>
{picture("worst", "the worst elements, numbered")}
<h2>A cut through the volume mesh</h2>{picture("clip", "clipped volume mesh")}
<h2>Repair, fallback and adaptation</h2>{"<p>Repair: " + html.escape(f"{repair.get('bad_before')} poor tets before, {repair.get('bad_after')} after; {repair.get('nodes_added')} nodes added, {repair.get('nodes_moved')} moved") + "</p>" if isinstance(repair, dict) else ""}
{f"<table><tr><th>mesh stage</th><th>value</th></tr>{mesh_rows}</table>" if mesh_rows else "<p>not recorded (a report regenerated without the build's record)</p>"}
<h2>Aspect ratio (longest edge / inscribed diameter), thesis Table 3.1(a)</h2><table><tr><th>range</th><th>elements</th></tr>{rows}</table>
<h2>Radius-edge ratio, thesis Table 3.1(b)</h2><table><tr><th>range</th><th>elements</th></tr>{rows2}</table>
<h2>Interfaces</h2><table><tr><th>surface</th><th>triangles</th><th>one tet each side</th><th>conforming</th></tr>{confrows}</table>
<h2>Cumulative histograms</h2><img src="data:image/png;base64,{hist}" alt="histograms">
<h2>Region boundaries</h2>{picture("boundaries", "rendering")}
<h2>Warnings</h2><ul>{"".join(f"<li>{html.escape(w)}</li>" for w in (warnings or [])) or "<li>none</li>"}</ul>
</body></html>"""
    out = page.encode("utf-8")
    return identify(data, out, ident) if ident is not None else (data, out)


def identify(data: dict, page: bytes, ident: dict | None = None) -> tuple[dict, bytes]:
    """The report with its identification: ``ident`` (e.g. the scene's SHA-256) plus the brachyprep
    version and the time it is written (UTC), in the JSON and in the HTML's table."""
    import datetime

    from brachyprep.runtime.version import package_version

    info = {
        "brachyprep": package_version(),
        "written_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **(ident or {}),
    }
    rows = "".join(
        f"<tr><td style='text-align:left'>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>"
        for k, v in info.items()
    )
    return {"identification": info, **data}, page.replace(IDENT_MARK.encode(), f"<table>{rows}</table>".encode(), 1)


def regenerate(target) -> dict:
    """Rewrite ``quality.json`` and ``quality.html`` from a bundle file or a build output folder.

    A bundle (``bundle.vtkhdf``) is read through :mod:`brachyprep.runtime.bundle`
    (checksums verified) and the report is written next to it; a folder needs the
    ``mesh.npz`` that ``brachyprep build`` writes (or a bundle inside it).
    """
    from pathlib import Path

    from brachyprep.pipeline.engine.fsutil import atomic_write_bytes, output_error
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
    from brachyprep.runtime.errors import BundleFormatError

    target = Path(target)
    warnings: list[str] = []
    mesh_summary: dict = {}
    ident: dict = {}
    if target.is_dir() and not (target / "mesh.npz").is_file() and (target / BUNDLE_FILE_NAME).is_file():
        target = target / BUNDLE_FILE_NAME
    if target.is_file():
        outdir = target.parent
        with open_bundle(target) as b:
            names = b.region_names
            m = {
                "points": b.points,
                "tets": b.tets,
                "region": b.region,
                "region_names": names,
                "interfaces": {n: b.read(f"/mesh/interfaces/{n}") for n in names[1:] if f"/mesh/interfaces/{n}" in b},
            }
            before = b.json("/quality/report_json")
            warnings = list(before.get("warnings", []))
            mesh_summary = dict(before.get("mesh", {}))
            ident = {k: v for k, v in before.get("identification", {}).items() if k == "scene_sha256"}
    else:
        outdir = target
        src = outdir / "mesh.npz"
        if not src.is_file():
            raise BundleFormatError(
                f"{outdir} holds no mesh.npz or {BUNDLE_FILE_NAME}",
                hint="pass a bundle file or a build output folder (brachyprep build writes both)",
            )
        try:
            m = load_mesh_npz(src.read_bytes())
        except (OSError, ValueError, KeyError) as exc:
            raise BundleFormatError(f"{src} is not a brachyprep mesh file: {exc}") from None
        record = outdir / "build.json"
        if record.is_file():
            try:
                rec = json.loads(record.read_text())
                stages = rec.get("stages", {})
                warnings = [w for name in ("mesh", "renumber") for w in stages.get(name, {}).get("warnings", [])]
                mesh_summary = dict(stages.get("mesh", {}).get("summary", {}).get("surfaces", {}))
                sha = rec.get("scene_sha256") or rec.get("scene", {}).get("sha256")
                ident = {"scene_sha256": sha} if sha else {}
            except (OSError, ValueError, AttributeError):
                pass
    pts = m["points"]
    box = np.stack([pts.min(axis=0), pts.max(axis=0)])
    data, page = build_report(
        pts,
        m["tets"],
        m["region"],
        m["region_names"],
        m["interfaces"],
        box,
        warnings,
        mesh_summary=mesh_summary,
        ident=ident,
    )
    try:
        atomic_write_bytes(
            outdir / "quality.json", (json.dumps(finite(data), indent=1, allow_nan=False) + "\n").encode()
        )
        atomic_write_bytes(outdir / "quality.html", page)
    except OSError as exc:
        raise output_error(exc, outdir, "quality report") from None
    return data


def _outputs(r: QualityReport, scene: Scene | None = None) -> dict[str, bytes]:
    """The files, identified as they are written (this build's scene SHA-256, version, date)."""
    data, page = identify(r.data, r.html, {"scene_sha256": scene.digest} if scene is not None else {})
    return {
        "quality.json": (json.dumps(finite(data), indent=1, allow_nan=False) + "\n").encode(),
        "quality.html": page,
        "mesh.npz": r.npz,
    }


@register_stage("report", inputs=("renumber", "mesh"), configure=configure, version="2", outputs=_outputs)
def report(m: TetMesh, meshed: MeshResult, cfg: ReportConfig) -> QualityReport:
    """Mesh quality report (JSON + HTML with plots, targets, the worst elements and 3D renderings)."""
    summary = dict(meshed.surface_report)  # per surface; repair, fallback, MMG adaptation, support
    data, page = build_report(
        m.points,
        m.tets,
        m.region,
        list(m.region_names),
        dict(m.interfaces),
        m.box,
        list(m.mesh_warnings) + list(m.warnings),
        cfg.render,
        mesh_summary=summary,
    )
    return QualityReport(data=data, html=page, npz=mesh_npz(m))
