"""brachyprep export (issue 20): round trips through meshio and gmsh, the SOFA scene's references, and the
3D Slicer folder in the patient frame against the RTSTRUCT's own coordinates."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest

from brachyprep.benchmarks.common import rtstruct_points
from brachyprep.cli.main import main
from brachyprep.pipeline.export import FLIP4, FLIP10, export_bundle
from brachyprep.runtime.errors import ConfigError, OutputError
from brachyprep.runtime.geometry import signed_volumes


def _corner_fixed(b) -> np.ndarray:
    return np.flatnonzero(b.read("/VTKHDF/PointData/fixed"))


def test_vtu_round_trip_keeps_points_tet10s_regions_and_fixed_nodes(bundle, tmp_path):
    res = export_bundle(bundle, "vtu", tmp_path / "m.vtu")
    assert res.order == 2 and res.nodes == len(bundle.fe_points)
    m = meshio.read(tmp_path / "m.vtu")
    assert np.array_equal(m.points, bundle.fe_points)
    assert m.cells[0].type == "tetra10" and np.array_equal(m.cells[0].data, bundle.tets10)
    assert np.array_equal(m.cell_data["region"][0], bundle.region)
    assert np.array_equal(np.flatnonzero(m.point_data["fixed"]), np.sort(bundle.read("/fem/fixed_nodes")))
    assert b"units mm, N, MPa; frame scene" in (tmp_path / "m.vtu").read_bytes()[:2000]
    lin = export_bundle(bundle, "vtu", tmp_path / "l.vtu", order=1)
    m1 = meshio.read(tmp_path / "l.vtu")
    assert lin.order == 1 and m1.cells[0].type == "tetra" and np.array_equal(m1.cells[0].data, bundle.tets)
    assert np.array_equal(np.flatnonzero(m1.point_data["fixed"]), _corner_fixed(bundle))


@pytest.mark.parametrize("fmt", ["msh", "msh22"])
def test_gmsh_files_have_a_named_physical_group_per_region_and_the_fixed_nodes(bundle, tmp_path, fmt):
    import gmsh

    path = tmp_path / "m.msh"
    export_bundle(bundle, fmt, path)
    m = meshio.read(path)
    assert np.allclose(m.points, bundle.fe_points)
    # one block per region, in region order; meshio undoes gmsh's node order
    tets = np.concatenate([c.data for c in m.cells if c.type == "tetra10"])
    order = np.concatenate([np.flatnonzero(bundle.region == r) for r in range(len(bundle.region_names))])
    assert np.array_equal(tets, bundle.tets10[order])
    from brachyprep.pipeline.adapters.gmshio import keep_signal_dispositions

    with keep_signal_dispositions():  # gmsh resets SIGPIPE and SIGINT: keep the test worker's
        gmsh.initialize(["-nopopup"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.open(str(path))
        groups = {gmsh.model.getPhysicalName(d, t): (d, t) for d, t in gmsh.model.getPhysicalGroups()}
        assert set(groups) == set(bundle.region_names) | {"fixed"}
        assert groups["fixed"][0] == 0 and all(groups[n][0] == 3 for n in bundle.region_names)
        held = gmsh.model.mesh.getNodesForPhysicalGroup(0, groups["fixed"][1])[0]
        assert np.array_equal(np.sort(held.astype(np.int64) - 1), np.sort(bundle.read("/fem/fixed_nodes")))
        # gmsh's own tet10 order: each of its edge nodes is the midpoint of the edge gmsh says it is on
        types, elem_tags, nodes = gmsh.model.mesh.getElements(3)
        assert list(types) == [11]
        t = nodes[0].astype(np.int64).reshape(-1, 10) - 1
        if fmt == "msh":  # MSH 4.1 keeps the element tags: a tet's is its index + 1 (gmsh renumbers 2.2's)
            assert np.array_equal(np.sort(t[:, :4], axis=1), np.sort(bundle.tets[elem_tags[0] - 1], axis=1))
        P = bundle.fe_points
        for k, (a, c) in zip(range(4, 10), ((0, 1), (1, 2), (2, 0), (3, 0), (3, 2), (3, 1)), strict=True):
            assert np.abs(P[t[:, k]] - 0.5 * (P[t[:, a]] + P[t[:, c]])).max() < 1e-9
        for name in bundle.region_names:
            d, tag = groups[name]
            n_el = sum(
                len(e)
                for ent in gmsh.model.getEntitiesForPhysicalGroup(d, tag)
                for e in gmsh.model.mesh.getElements(d, ent)[1]
            )
            assert n_el == int(np.sum(bundle.region == bundle.region_names.index(name)))
    finally:
        gmsh.finalize()


def test_abaqus_input_has_element_sets_materials_the_fixed_set_and_encastre(bundle, tmp_path):
    path = tmp_path / "m.inp"
    export_bundle(bundle, "inp", path)
    m = meshio.read(path)
    assert np.allclose(m.points, bundle.fe_points) and m.cells[0].type == "tetra10"
    assert np.array_equal(m.cells[0].data, bundle.tets10)
    for i, name in enumerate(bundle.region_names):
        got = np.sort(np.concatenate([s for s in m.cell_sets[name.upper()] if s is not None]))
        assert np.array_equal(got, np.flatnonzero(bundle.region == i))
    assert np.array_equal(np.sort(m.point_sets["FIXED"]), np.sort(bundle.read("/fem/fixed_nodes")))
    text = path.read_text()
    E = bundle.read("/regions/youngs_modulus")
    nu = bundle.read("/regions/poissons_ratio")
    for i, name in enumerate(bundle.region_names):
        block = text.split(f"*MATERIAL, NAME=MAT_{name.upper()}\n*ELASTIC\n")[1].splitlines()[0]
        assert [float(v) for v in block.split(",")] == pytest.approx([E[i], nu[i]])
        assert f"*SOLID SECTION, ELSET={name.upper()}, MATERIAL=MAT_{name.upper()}" in text
    assert "*BOUNDARY\nFIXED, ENCASTRE" in text and "** brachyprep export" in text


def test_medit_keeps_regions_and_fixed_as_references(bundle, tmp_path):
    res = export_bundle(bundle, "mesh", tmp_path / "m.mesh")
    assert res.order == 1 and res.notes  # the corners only, said
    m = meshio.read(tmp_path / "m.mesh")
    assert np.allclose(m.points, bundle.points) and np.array_equal(m.cells[0].data, bundle.tets)
    assert np.array_equal(m.cell_data["medit:ref"][0], bundle.region + 1)
    assert np.array_equal(np.flatnonzero(m.point_data["medit:ref"]), _corner_fixed(bundle))


def test_the_sofa_scene_is_well_formed_and_refers_to_the_mesh_regions_and_fixed_nodes(bundle, tmp_path):
    res = export_bundle(bundle, "sofa", tmp_path / "scene.scn")
    assert [p.name for p in res.files] == ["scene.scn", "scene.msh"] and all(p.exists() for p in res.files)
    root = ET.parse(tmp_path / "scene.scn").getroot()  # well-formed XML
    loader = root.find(".//MeshGmshLoader")
    assert loader is not None and (tmp_path / loader.get("filename")).exists()
    mesh = meshio.read(tmp_path / loader.get("filename"))
    n = len(mesh.points)
    assert n == len(bundle.points) and np.allclose(mesh.points, bundle.points)
    fixed = np.array(root.find(".//FixedConstraint").get("indices").split(), np.int64)
    assert np.array_equal(np.sort(fixed), _corner_fixed(bundle))
    E = bundle.read("/regions/youngs_modulus")
    nu = bundle.read("/regions/poissons_ratio")
    fems = root.findall(".//TetrahedronFEMForceField")
    assert len(fems) == len(bundle.region_names)
    for i, name in enumerate(bundle.region_names):
        node = root.find(f".//Node[@name='{name}']")
        tets = np.array(node.find("TetrahedronSetTopologyContainer").get("tetrahedra").split(), np.int64)
        tets = tets.reshape(-1, 4)
        assert tets.max() < n and np.array_equal(tets, bundle.tets[bundle.region == i])
        f = node.find("TetrahedronFEMForceField")
        assert float(f.get("youngModulus")) == pytest.approx(E[i]) and float(f.get("poissonRatio")) == pytest.approx(
            nu[i]
        )
        assert f.get("mstate") == "@../dofs"


def test_slicer_surfaces_lie_on_the_rtstruct_contours_in_the_patient_frame(bundle, tmp_path):
    import pyvista as pv
    from scipy.spatial import cKDTree

    from brachyprep.samples.generate import sample_dir

    res = export_bundle(bundle, "slicer", tmp_path / "slicer")
    assert res.frame == "patient"
    names = {p.name for p in res.files[1:]}
    assert res.files[0] == tmp_path / "slicer" and oct(res.files[0].stat().st_mode)[-3:] != "700"
    assert {"prostate.vtp", "prostate.stl", "volume.vtu"} <= names and all(p.exists() for p in res.files)
    assert "SPACE=LPS" in (tmp_path / "slicer" / "prostate.stl").read_text().splitlines()[0]
    surf = pv.read(tmp_path / "slicer" / "prostate.vtp")
    contour = rtstruct_points(sample_dir(), ["prostate"])
    assert contour is not None
    d, _ = cKDTree(contour).query(np.asarray(surf.points))
    # the kept surface's vertices are the culled contour nodes: they land back on the RTSTRUCT's points
    # (the tiling's few cap vertices close the ends and are not contour points)
    assert np.mean(d < 1e-3) > 0.8 and np.median(d) < 1e-6
    stl = pv.read(tmp_path / "slicer" / "prostate.stl")
    ds, _ = cKDTree(np.asarray(surf.points)).query(np.asarray(stl.points))  # STL lists its points its own way
    assert stl.n_cells == surf.n_cells and ds.max() < 1e-4  # ASCII STL: 6+ significant digits
    assert surf.field_data["SPACE"][0] == "LPS"
    vol = meshio.read(tmp_path / "slicer" / "volume.vtu")
    tets = vol.cells[0].data[:, :4]
    assert vol.cells[0].type == "tetra10" and np.array_equal(vol.cell_data["region"][0], bundle.region)
    assert np.all(signed_volumes(vol.points, tets) > 0)  # right-handed in LPS too
    with pytest.raises(ConfigError, match="patient frame"):
        export_bundle(bundle, "slicer", tmp_path / "again", frame="scene")


def test_patient_frame_keeps_tets_right_handed_and_maps_points(bundle, tmp_path):
    T = bundle.read("/frames/patient_from_scene")
    export_bundle(bundle, "vtu", tmp_path / "p.vtu", frame="patient")
    m = meshio.read(tmp_path / "p.vtu")
    assert np.allclose(m.points, bundle.fe_points @ T[:3, :3].T + T[:3, 3])
    flipped = np.linalg.det(T[:3, :3]) < 0
    want = bundle.tets10[:, FLIP10] if flipped else bundle.tets10
    assert np.array_equal(m.cells[0].data, want)
    assert np.all(signed_volumes(m.points, m.cells[0].data[:, :4]) > 0)
    assert FLIP4 == FLIP10[:4]


def test_cli_export_writes_once_and_refuses_bad_requests_with_one_line(sample_bundle, tmp_path, capsys):
    out = tmp_path / "m.vtu"
    assert main(["export", str(sample_bundle), "--format", "vtu", "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["files"] == [str(out)] and summary["order"] == 2
    assert main(["export", str(sample_bundle), "--format", "vtu", "-o", str(out)]) == 2  # exists
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0] and "--force" in err[0]
    assert main(["export", str(sample_bundle), "--format", "vtu", "-o", str(out), "--force"]) == 0
    assert main(["export", str(sample_bundle), "--format", "vtu", "-o", str(tmp_path / "m.msh")]) == 2  # suffix
    assert "a vtu export is a .vtu file" in capsys.readouterr().err
    assert main(["export", str(sample_bundle), "--format", "obj", "-o", str(tmp_path / "m.obj")]) == 2
    assert main(["export", str(tmp_path / "missing.vtkhdf"), "--format", "vtu", "-o", str(tmp_path / "x.vtu")]) == 2
    assert not list(tmp_path.glob(".*part"))  # no temporary left behind
    with pytest.raises(OutputError, match="no such folder"):
        export_bundle(sample_bundle, "vtu", tmp_path / "nowhere" / "m.vtu")


@pytest.mark.parametrize("fmt,suffix", [("vtu", ".vtu"), ("msh", ".msh"), ("inp", ".inp")])
def test_a_tet4_bundle_exports_its_linear_tets(tet4_bundle, tmp_path, fmt, suffix):
    res = export_bundle(tet4_bundle, fmt, tmp_path / f"m{suffix}", order=2)
    assert res.order == 1 and "corners only" in res.notes[0]  # asked for 10 nodes, told why not
    m = meshio.read(tmp_path / f"m{suffix}")
    tets = np.concatenate([c.data for c in m.cells if c.type == "tetra"])
    assert np.allclose(m.points, tet4_bundle.points) and len(tets) == len(tet4_bundle.tets)
    assert np.array_equal(
        np.unique(np.sort(tets, axis=1), axis=0), np.unique(np.sort(tet4_bundle.tets, axis=1), axis=0)
    )
