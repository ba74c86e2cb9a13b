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
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry import quality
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
    img = pl.screenshot(return_img=True)
    pl.close()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    plt.imsave(buf, img, format="png")
    return base64.b64encode(buf.getvalue()).decode()


def build_report(
    points: np.ndarray,
    tets: np.ndarray,
    region: np.ndarray,
    region_names: list[str],
    interfaces: dict[str, np.ndarray],
    box: np.ndarray | None = None,
    warnings: list[str] | None = None,
    render: bool = True,
) -> tuple[dict, bytes]:
    """The report as (JSON-compatible dict, HTML bytes)."""
    m = quality.metrics(points, tets)
    overall = {"nodes": int(len(points)), **quality.summary(points, tets)}
    overall["radius_edge_over_2"] = int(np.sum(m["radius_edge"] > 2.0))
    per_region = {}
    for i, name in enumerate(region_names):
        sel = region == i
        per_region[name] = {
            "tets": int(sel.sum()),
            "nodes": int(len(np.unique(tets[sel]))),
            "dihedral_min_deg": float(m["min_dihedral"][sel].min()) if sel.any() else None,
            "dihedral_max_deg": float(m["max_dihedral"][sel].max()) if sel.any() else None,
        }
    conf = quality.conformity(tets, region, interfaces, {n: i for i, n in enumerate(region_names)})
    data = {
        "overall": overall,
        "regions": per_region,
        "conformity": conf,
        "thesis": THESIS_MESH,
        "warnings": list(warnings or []),
    }
    hist = _histograms(m)
    try:
        render_png = _render(points, interfaces, box) if render else None
        render_note = "" if render else "rendering switched off"
    except Exception as exc:  # noqa: BLE001 - no OpenGL here: the report is still complete without the picture
        render_png, render_note = None, f"3D rendering unavailable: {type(exc).__name__}: {exc}"
    data["render"] = render_note or "ok"
    rows = "".join(
        f"<tr><td>{k}</td><td>{v['count']}</td></tr>"
        for k, v in ((r["range"], r) for r in overall["aspect_ratio_table"])
    )
    rows2 = "".join(f"<tr><td>{r['range']}</td><td>{r['count']}</td></tr>" for r in overall["radius_edge_table"])
    regions = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{r['nodes']}</td><td>{r['tets']}</td><td>{r['dihedral_min_deg']:.2f}</td><td>{r['dihedral_max_deg']:.2f}</td></tr>"
        for n, r in per_region.items()
        if r["tets"]
    )
    confrows = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{c['triangles']}</td><td>{c['one_inside_one_outside']}</td><td>{'yes' if c['conforming'] else 'NO'}</td></tr>"
        for n, c in conf.items()
    )
    thesis = THESIS_MESH
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>brachyprep mesh quality</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:2em auto}}table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}</style></head><body>
<h1>Mesh quality</h1>
<table><tr><th></th><th>this mesh</th><th>thesis (GiD)</th></tr>
<tr><td>nodes</td><td>{overall["nodes"]}</td><td>{thesis["nodes"]}</td></tr>
<tr><td>tetrahedra</td><td>{overall["tets"]}</td><td>{thesis["tets"]}</td></tr>
<tr><td>min / max dihedral (deg)</td><td>{overall["dihedral_min_deg"]:.2f} / {overall["dihedral_max_deg"]:.2f}</td><td>{thesis["dihedral_min_deg"]} / {thesis["dihedral_max_deg"]}</td></tr>
<tr><td>shortest / longest edge (mm)</td><td>{overall["edge_min_mm"]:.2f} / {overall["edge_max_mm"]:.2f}</td><td>{thesis["edge_min_mm"]} / {thesis["edge_max_mm"]}</td></tr>
<tr><td>min / max volume (mm<sup>3</sup>)</td><td>{overall["volume_min_mm3"]:.2f} / {overall["volume_max_mm3"]:.2f}</td><td>{thesis["volume_min_mm3"]} / {thesis["volume_max_mm3"]}</td></tr>
<tr><td>max aspect ratio</td><td>{overall["aspect_ratio_max"]:.2f}</td><td>&lt; 15</td></tr>
<tr><td>radius-edge &gt; 2</td><td>{overall["radius_edge_over_2"]}</td><td>{thesis["radius_edge_over_2"]}</td></tr>
<tr><td>inverted</td><td>{overall["inverted"]}</td><td></td></tr></table>
<h2>Regions</h2><table><tr><th>region</th><th>nodes</th><th>tets</th><th>min dihedral</th><th>max dihedral</th></tr>{regions}</table>
<h2>Aspect ratio (longest edge / inscribed diameter), thesis Table 3.1(a)</h2><table><tr><th>range</th><th>elements</th></tr>{rows}</table>
<h2>Radius-edge ratio, thesis Table 3.1(b)</h2><table><tr><th>range</th><th>elements</th></tr>{rows2}</table>
<h2>Interfaces</h2><table><tr><th>surface</th><th>triangles</th><th>one tet each side</th><th>conforming</th></tr>{confrows}</table>
<h2>Cumulative histograms</h2><img src="data:image/png;base64,{hist}" alt="histograms">
<h2>Region boundaries</h2>{f'<img src="data:image/png;base64,{render_png}" alt="rendering">' if render_png else f"<p>{html.escape(render_note)}</p>"}
<h2>Warnings</h2><ul>{"".join(f"<li>{html.escape(w)}</li>" for w in (warnings or [])) or "<li>none</li>"}</ul>
</body></html>"""
    return data, page.encode("utf-8")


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
            warnings = list(b.json("/quality/report_json").get("warnings", []))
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
                stages = json.loads(record.read_text()).get("stages", {})
                warnings = [w for name in ("mesh", "renumber") for w in stages.get(name, {}).get("warnings", [])]
            except (OSError, ValueError):
                pass
    pts = m["points"]
    box = np.stack([pts.min(axis=0), pts.max(axis=0)])
    data, page = build_report(pts, m["tets"], m["region"], m["region_names"], m["interfaces"], box, warnings)
    try:
        atomic_write_bytes(outdir / "quality.json", (json.dumps(data, indent=1) + "\n").encode())
        atomic_write_bytes(outdir / "quality.html", page)
    except OSError as exc:
        raise output_error(exc, outdir, "quality report") from None
    return data


def _outputs(r: QualityReport) -> dict[str, bytes]:
    return {"quality.json": (json.dumps(r.data, indent=1) + "\n").encode(), "quality.html": r.html, "mesh.npz": r.npz}


@register_stage("report", inputs=("renumber",), configure=configure, version="1", outputs=_outputs)
def report(m: TetMesh, cfg: ReportConfig) -> QualityReport:
    """Mesh quality report (JSON + HTML with plots and a 3D rendering)."""
    data, page = build_report(
        m.points,
        m.tets,
        m.region,
        list(m.region_names),
        dict(m.interfaces),
        m.box,
        list(m.mesh_warnings) + list(m.warnings),
        cfg.render,
    )
    return QualityReport(data=data, html=page, npz=mesh_npz(m))
