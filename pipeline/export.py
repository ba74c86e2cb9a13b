"""``brachyprep export``: a bundle's mesh in the formats users carry it into (issue 20).

Formats (``FORMATS``), all written through meshio except where it has no writer:

* ``vtu``: VTK XML unstructured grid (ParaView, pyvista): cell data ``region`` (index into the bundle's
  ``/regions/names``), point data ``fixed`` (1 on a held node).
* ``msh`` / ``msh22``: Gmsh MSH 4.1 / 2.2, one physical group per region named after it (tag = region
  id + 1; gmsh's tags start at 1) and a physical group ``fixed`` of points (dimension 0) holding the
  held nodes.
* ``inp``: Abaqus input: an element set per region, a node set ``FIXED``, and, appended to meshio's
  mesh, one ``*MATERIAL`` (``*ELASTIC``: E, nu) and ``*SOLID SECTION`` per region and
  ``*BOUNDARY FIXED, ENCASTRE``.
* ``mesh``: MEDIT (MMG, FreeFEM): the tets' reference is region id + 1, a node's reference 1 if held.
* ``sofa``: a SOFA scene (``.scn`` XML) with the mesh beside it (Gmsh 2.2, which SOFA's
  ``MeshGmshLoader`` reads): one ``TetrahedronFEMForceField`` per region, on a child topology of that
  region's tets, with the region's E and nu, and the held nodes as a ``FixedConstraint``.  SOFA is
  not installable here: the tests check the XML, the files it names and its indices, not SOFA itself.
* ``slicer``: a folder for 3D Slicer in the patient frame (LPS, Slicer's file convention for models):
  each structure's tiled surface as ``<name>.vtp`` and ``<name>.stl``, and the volume mesh as
  ``volume.vtu``, to overlay on the original images.

Frames: ``scene`` (the bundle's, mm) or ``patient`` (DICOM patient LPS, mm, through
``/frames/patient_from_scene``); where that map reflects, each tet's corners are reordered so the tets
stay right-handed.  Units are mm, N, MPa throughout; each file says so (and which frame) where its
format has room: an XML comment (VTU, VTP, SCN), a ``$Comments`` section (MSH, which gmsh skips), ``**``
lines (INP), ``#`` lines (MEDIT); STL has none (its ASCII name line says it).

Order: a 10-node bundle exports 10-node tets (VTK_QUADRATIC_TETRA, C3D10, gmsh's tet10 through meshio's
node reordering) unless ``order=1``; MEDIT and SOFA (whose TetrahedronFEMForceField is linear) take the
corners only.  Every file is written to a temporary name and renamed when complete.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from brachyprep.pipeline.engine.fsutil import atomic_path
from brachyprep.runtime.bundle import Bundle, bundle_path, open_bundle
from brachyprep.runtime.errors import ConfigError, OutputError
from brachyprep.runtime.geometry import signed_volumes

__all__ = ["FORMATS", "ExportResult", "export_bundle"]

log = logging.getLogger(__name__)

#: format -> (file suffix, one-line description); "slicer" writes a folder.
FORMATS: dict[str, tuple[str, str]] = {
    "vtu": (".vtu", "VTK XML unstructured grid: region and fixed as cell / point data"),
    "msh": (".msh", "Gmsh MSH 4.1: a named physical group per region and one of the fixed nodes"),
    "msh22": (".msh", "Gmsh MSH 2.2 (older readers, SOFA): the same groups"),
    "inp": (".inp", "Abaqus input: element sets per region, node set FIXED, materials, sections, ENCASTRE"),
    "mesh": (".mesh", "MEDIT (MMG, FreeFEM): region and fixed as references; corners only"),
    "sofa": (".scn", "SOFA scene: a TetrahedronFEMForceField per region, FixedConstraint, the mesh beside it"),
    "slicer": ("", "3D Slicer folder, patient frame (LPS): <structure>.vtp/.stl surfaces and volume.vtu"),
}
FRAMES = ("scene", "patient")
#: The tet's corners 1 and 2 swapped (and the edge nodes with them, VTK order): a reflection keeps tets
#: right-handed.  Edges in VTK order: (0,1) (1,2) (0,2) (0,3) (1,3) (2,3).
FLIP4 = [0, 2, 1, 3]
FLIP10 = [0, 2, 1, 3, 6, 5, 4, 7, 9, 8]
#: SOFA mass density, t/mm^3 (1000 kg/m^3: soft tissue is nearly water) in the mm-N-s-t system.
SOFA_DENSITY = 1.0e-9


@dataclass
class ExportResult:
    """What an export wrote: format, frame, the files (the first is the main one), nodes, cells, order."""

    format: str
    frame: str
    files: list[Path]
    nodes: int
    cells: int
    order: int
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        return {
            "format": self.format,
            "frame": self.frame,
            "files": [str(p) for p in self.files],
            "nodes": self.nodes,
            "cells": self.cells,
            "order": self.order,
            "notes": self.notes,
        }


@dataclass
class _Mesh:
    points: np.ndarray  # (N, 3) mm, in the export's frame
    cells: np.ndarray  # (k, 4 or 10)
    region: np.ndarray  # (k,)
    fixed: np.ndarray  # (f,) node ids held
    names: list[str]
    youngs: np.ndarray  # (r,) MPa
    poisson: np.ndarray  # (r,)
    frame: str
    transform: np.ndarray  # (4, 4) scene -> export frame
    header: str  # one line: what, units, frame

    @property
    def order(self) -> int:
        return 2 if self.cells.shape[1] == 10 else 1

    @property
    def cell_type(self) -> str:
        return "tetra10" if self.order == 2 else "tetra"


def _transform(b: Bundle, frame: str) -> np.ndarray:
    if frame == "scene":
        return np.eye(4)
    return np.asarray(b.read("/frames/patient_from_scene"), float)


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _mesh(b: Bundle, frame: str, order: int, source: str) -> _Mesh:
    quadratic = order == 2 and b.element == "tet10"
    T = _transform(b, frame)
    if quadratic:
        points, cells = b.fe_points, np.asarray(b.tets10, np.int64)
        fixed = np.asarray(b.read("/fem/fixed_nodes"), np.int64)
    else:
        points, cells = b.points, np.asarray(b.tets, np.int64)
        fixed = np.flatnonzero(b.read("/VTKHDF/PointData/fixed"))
    if np.linalg.det(T[:3, :3]) < 0:  # a reflection: keep the tets right-handed
        cells = cells[:, FLIP10 if quadratic else FLIP4]
    names = list(b.region_names)
    header = (
        f"brachyprep export of {source}: units mm, N, MPa; frame "
        + (
            "scene (brachyprep's: x, y in the image plane, z along the probe and needles)"
            if frame == "scene"
            else "patient (DICOM LPS)"
        )
        + f"; {len(points)} nodes, {len(cells)} {'10' if quadratic else '4'}-node tets, regions "
        + ", ".join(f"{i + 1}={n}" for i, n in enumerate(names))
    )
    return _Mesh(
        points=_apply(T, np.asarray(points, float)),
        cells=cells,
        region=np.asarray(b.region, np.int64),
        fixed=fixed,
        names=names,
        youngs=np.asarray(b.read("/regions/youngs_modulus"), float),
        poisson=np.asarray(b.read("/regions/poissons_ratio"), float),
        frame=frame,
        transform=T,
        header=header,
    )


def _meshio():
    import meshio

    return meshio


def _fixed_mask(m: _Mesh) -> np.ndarray:
    mask = np.zeros(len(m.points), np.uint8)
    mask[m.fixed] = 1
    return mask


def _write_vtu(m: _Mesh, path: Path) -> None:
    mio = _meshio()
    mesh = mio.Mesh(
        m.points,
        [(m.cell_type, m.cells)],
        point_data={"fixed": _fixed_mask(m)},
        cell_data={"region": [m.region.astype(np.int32)]},
    )
    mio.write(path, mesh, file_format="vtu", binary=True)
    _xml_comment(path, m.header)


def _xml_comment(path: Path, text: str) -> None:
    """Put ``<!-- text -->`` after the XML declaration (or first), where every reader skips it."""
    raw = path.read_bytes()
    note = f"<!-- {text.replace('--', '-')} -->\n".encode()
    if raw.startswith(b"<?xml"):
        end = raw.index(b"?>") + 2
        raw = raw[:end] + b"\n" + note + raw[end:].lstrip(b"\n")
    else:
        raw = note + raw
    path.write_bytes(raw)


def _write_msh(m: _Mesh, path: Path, version: str) -> None:
    """gmsh's own writer (meshio's MSH 4.1 writer needs one entity per node, which a multi-region mesh with a
    point group has not); meshio reads the result back in the tests."""
    from brachyprep.pipeline.adapters.gmshio import write_msh

    write_msh(path, m.points, m.cells, m.region, m.names, m.fixed, version)
    with open(path, "a", encoding="utf-8") as fh:  # gmsh skips sections it does not know
        fh.write(f"$Comments\n{m.header}\n$EndComments\n")


def _write_inp(m: _Mesh, path: Path) -> None:
    mio = _meshio()
    sets = {_abaqus_name(n): [np.flatnonzero(m.region == i)] for i, n in enumerate(m.names)}
    mesh = mio.Mesh(
        m.points,
        [(m.cell_type, m.cells)],
        point_sets={"FIXED": m.fixed},
        cell_sets=sets,
    )
    mio.write(path, mesh, file_format="abaqus")
    lines = [f"** {m.header}"]
    for i, n in enumerate(m.names):
        if not np.any(m.region == i):
            continue
        name = _abaqus_name(n)
        lines += [
            f"*SOLID SECTION, ELSET={name}, MATERIAL=MAT_{name}",
            f"*MATERIAL, NAME=MAT_{name}",
            "*ELASTIC",
            f"{m.youngs[i]:.9g}, {m.poisson[i]:.9g}",
        ]
    lines += ["** the support: every held node clamped", "*BOUNDARY", "FIXED, ENCASTRE", ""]
    text = path.read_text()
    first, _, rest = text.partition("\n")
    path.write_text(first + "\n" + f"** {m.header}\n" + rest.rstrip("\n") + "\n" + "\n".join(lines[1:]))


def _abaqus_name(name: str) -> str:
    out = "".join(c if c.isalnum() or c == "_" else "_" for c in name.upper())
    return out if out[:1].isalpha() else "R_" + out


def _write_medit(m: _Mesh, path: Path) -> None:
    mio = _meshio()
    mesh = mio.Mesh(
        m.points,
        [("tetra", m.cells[:, :4])],
        point_data={"medit:ref": _fixed_mask(m).astype(np.int64)},
        cell_data={"medit:ref": [(m.region + 1).astype(np.int64)]},
    )
    mio.write(path, mesh, file_format="medit")
    text = path.read_text()
    first, _, rest = text.partition("\n")
    path.write_text(first + "\n" + f"# {m.header}\n" + rest)


def _write_sofa(m: _Mesh, path: Path, mesh_name: str) -> None:
    """The scene: one MechanicalObject on the loaded mesh; per region a child node with a topology of
    that region's tets (indices into the loaded mesh) and its TetrahedronFEMForceField."""
    vol = np.abs(signed_volumes(m.points, m.cells[:, :4]))
    mass = float(vol.sum()) * SOFA_DENSITY
    out = [
        '<?xml version="1.0"?>',
        f"<!-- {m.header.replace('--', '-')} -->",
        "<!-- SOFA reads the units as given: mm, N, s and tonnes (t/mm^3 density, 1000 kg/m^3 here); "
        "TetrahedronFEMForceField is linear, so the corners only.  A SOFA that refuses "
        "FixedConstraint (renamed FixedProjectiveConstraint in 2023-24) takes the same line under that name. -->",
        '<Node name="root" dt="0.01" gravity="0 0 0">',
        '  <RequiredPlugin name="Sofa.Component.IO.Mesh"/>',
        '  <RequiredPlugin name="Sofa.Component.Topology.Container.Dynamic"/>',
        '  <RequiredPlugin name="Sofa.Component.StateContainer"/>',
        '  <RequiredPlugin name="Sofa.Component.SolidMechanics.FEM.Elastic"/>',
        '  <RequiredPlugin name="Sofa.Component.Constraint.Projective"/>',
        '  <RequiredPlugin name="Sofa.Component.Mass"/>',
        '  <RequiredPlugin name="Sofa.Component.ODESolver.Backward"/>',
        '  <RequiredPlugin name="Sofa.Component.LinearSolver.Iterative"/>',
        "  <DefaultAnimationLoop/>",
        '  <Node name="tissue">',
        '    <EulerImplicitSolver name="odesolver" rayleighStiffness="0.1" rayleighMass="0.1"/>',
        '    <CGLinearSolver name="linear" iterations="500" tolerance="1e-12" threshold="1e-12"/>',
        f'    <MeshGmshLoader name="loader" filename={quoteattr(mesh_name)}/>',
        '    <TetrahedronSetTopologyContainer name="topology" src="@loader"/>',
        '    <MechanicalObject name="dofs" template="Vec3d" src="@loader"/>',
        f'    <UniformMass name="mass" totalMass="{mass:.9g}"/>',
        f'    <FixedConstraint name="fixed" indices="{" ".join(map(str, m.fixed.tolist()))}"/>',
    ]
    for i, name in enumerate(m.names):
        sel = np.flatnonzero(m.region == i)
        if sel.size == 0:
            continue
        tets = " ".join(map(str, m.cells[sel, :4].ravel().tolist()))
        out += [
            f"    <Node name={quoteattr(name)}>",
            f'      <TetrahedronSetTopologyContainer name="topology" tetrahedra="{tets}"/>',
            f'      <TetrahedronFEMForceField name="fem" template="Vec3d" topology="@topology" mstate="@../dofs" '
            f'method="large" youngModulus="{m.youngs[i]:.9g}" poissonRatio="{m.poisson[i]:.9g}"/>',
            "    </Node>",
        ]
    out += ["  </Node>", "</Node>", ""]
    path.write_text("\n".join(out), encoding="utf-8")


def _write_slicer(b: Bundle, m: _Mesh, folder: Path) -> list[Path]:
    """Per structure ``<name>.vtp`` and ``<name>.stl``, and ``volume.vtu``, in LPS.  Slicer (since 4.11)
    reads model files as LPS unless they say otherwise; the surfaces say so anyway as Slicer writes it:
    field data ``SPACE`` = "LPS" in the VTP, ``SPACE=LPS`` on the STL's solid line (the volume's VTU says
    it in its XML comment: string field data would keep meshio from reading it)."""
    import pyvista as pv

    files = []
    flip = np.linalg.det(m.transform[:3, :3]) < 0
    for name in _surface_names(b):
        V = _apply(m.transform, np.asarray(b.read(f"/surfaces/{name}/vertices"), float))
        F = np.asarray(b.read(f"/surfaces/{name}/faces"), np.int64)
        if flip:
            F = F[:, [0, 2, 1]]  # keep the normals outward
        poly = pv.PolyData(V, np.hstack([np.full((len(F), 1), 3), F]).ravel())
        poly.field_data["SPACE"] = ["LPS"]
        poly.field_data["units"] = ["mm"]
        vtp, stl = folder / f"{name}.vtp", folder / f"{name}.stl"
        poly.save(vtp)
        _xml_comment(vtp, m.header + f"; surface of {name}")
        poly.save(stl, binary=False)
        text = stl.read_text()
        stl.write_text(f"solid brachyprep {name} SPACE=LPS units=mm\n" + text.partition("\n")[2])
        files += [vtp, stl]
    vol = folder / "volume.vtu"
    _write_vtu(m, vol)  # meshio's: no string field data (meshio cannot read it back), LPS said in its comment
    files.append(vol)
    return files


def _surface_names(b: Bundle) -> list[str]:
    """The structures whose tiled surfaces the bundle holds (``/surfaces/<name>``)."""
    return sorted(b._f["/surfaces"].keys()) if "/surfaces" in b._f else []


def export_bundle(
    bundle: str | Path | Bundle,
    fmt: str,
    out: str | Path,
    *,
    frame: str | None = None,
    order: int | None = None,
    force: bool = False,
) -> ExportResult:
    """Write the bundle's mesh as ``fmt`` (a key of :data:`FORMATS`) to ``out`` (a file; for "sofa" the
    scene, the mesh written beside it as ``<stem>.msh``; for "slicer" a folder).

    frame : "scene" or "patient" (default: "patient" for "slicer", else "scene").
    order : 1 (corners) or 2 (10-node tets, when the bundle has them); default: the bundle's.
    force : replace ``out`` if it exists (else an :class:`OutputError`).
    """
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}", hint="use one of " + ", ".join(FORMATS))
    frame = frame or ("patient" if fmt == "slicer" else "scene")
    if frame not in FRAMES:
        raise ConfigError(f"unknown frame {frame!r}", hint="use --frame scene or --frame patient")
    if fmt == "slicer" and frame != "patient":
        raise ConfigError(
            "the Slicer export is in the patient frame (LPS), where Slicer overlays models on the images",
            hint="drop --frame, or use --format vtu --frame scene for the scene frame",
        )
    if order not in (None, 1, 2):
        raise ConfigError(f"order must be 1 or 2 (got {order!r})", hint="use --order 1 (corners) or --order 2")
    out = Path(out)
    suffix = FORMATS[fmt][0]
    if suffix and out.suffix.lower() != suffix:
        raise ConfigError(f"{out}: a {fmt} export is a {suffix} file", hint=f"name it {out.with_suffix(suffix).name}")
    targets = [out] + ([out.with_suffix(".msh")] if fmt == "sofa" else [])
    for t in targets:
        if t.exists() and not force:
            raise OutputError(f"{t} exists", hint="choose another -o, or pass --force to replace it")
    if not out.parent.exists():
        raise OutputError(f"{out.parent}: no such folder", hint="create it, or choose another -o")
    own = not isinstance(bundle, Bundle)
    b = open_bundle(bundle_path(Path(bundle))) if own else bundle
    try:
        source = Path(getattr(b, "path", "bundle")).name
        want = 1 if fmt in ("mesh", "sofa") else (order or (2 if b.element == "tet10" else 1))
        m = _mesh(b, frame, want, source)
        notes = []
        if order == 2 and m.order == 1:
            notes.append(f"the bundle's element is {b.element}: corners only")
        if fmt in ("mesh", "sofa") and b.element == "tet10":
            notes.append(f"{fmt}: corners only (the bundle's 10-node tets are not written)")
        files: list[Path] = []
        if fmt == "slicer":
            files = _replace_folder(out, lambda tmp: _write_slicer(b, m, tmp), force)
        else:
            with atomic_path(out) as tmp:
                if fmt == "vtu":
                    _write_vtu(m, tmp)
                elif fmt in ("msh", "msh22"):
                    _write_msh(m, tmp, "4.1" if fmt == "msh" else "2.2")
                elif fmt == "inp":
                    _write_inp(m, tmp)
                elif fmt == "mesh":
                    _write_medit(m, tmp)
                elif fmt == "sofa":
                    mesh_path = out.with_suffix(".msh")
                    with atomic_path(mesh_path) as tmp_mesh:
                        _write_msh(m, tmp_mesh, "2.2")
                    files.append(mesh_path)
                    _write_sofa(m, tmp, mesh_path.name)
            files.insert(0, out)
        log.info("export: %s (%s, frame %s): %d nodes, %d cells", out, fmt, frame, len(m.points), len(m.cells))
        return ExportResult(fmt, frame, files, len(m.points), len(m.cells), m.order, notes)
    finally:
        if own:
            b.close()


def _replace_folder(out: Path, write, force: bool) -> list[Path]:
    """Write a folder's files into a temporary sibling, then rename it onto ``out`` (replacing it only
    with ``force``): a reader never sees a half-written folder."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=f".{os.getpid()}.part", dir=out.parent))
    try:
        files = write(tmp)
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's folder is owner-only
        if out.exists():
            if not force:
                raise OutputError(f"{out} exists", hint="choose another -o, or pass --force to replace it")
            old = out.with_name(f".{out.name}.{os.getpid()}.old")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
        return [out] + [out / f.name for f in files]
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
