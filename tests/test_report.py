"""Stage report and `brachyprep report`: the quality report as JSON and HTML."""

from __future__ import annotations

import json

import numpy as np
import pytest

from brachyprep.cli.main import main
from brachyprep.pipeline.stages.report import build_report, load_mesh_npz


@pytest.fixture(scope="module")
def out(sample_build, tmp_path_factory):
    import shutil

    d = tmp_path_factory.mktemp("report") / "out"
    shutil.copytree(sample_build.outdir, d)  # the session build's outputs, in a folder this module may change
    return d


def test_report_files_and_content(out):
    data = json.loads((out / "quality.json").read_text())
    o = data["overall"]
    assert o["nodes"] == len(load_mesh_npz((out / "mesh.npz").read_bytes())["points"])
    assert o["inverted"] == 0 and o["tets"] > 1000
    assert [r["range"] for r in o["aspect_ratio_table"]][0] == "1.1547-2"
    assert sum(r["count"] for r in o["aspect_ratio_table"]) == o["tets"]
    assert sum(r["count"] for r in o["radius_edge_table"]) == o["tets"]
    assert set(data["regions"]) == {"box", "prostate", "urethra", "rectum"}
    assert all(c["conforming"] for c in data["conformity"].values())
    assert data["thesis"]["nodes"] == 570
    page = (out / "quality.html").read_text()
    assert (
        "thesis Table 3.1(a)" in page and "Cumulative histograms" in page and page.count("data:image/png;base64,") >= 1
    )
    assert (out / "quality.html").stat().st_mode & 0o044  # readable by others, not mkstemp's 0600


def test_cli_report_regenerates_the_same_numbers(out, capsys):
    before = json.loads((out / "quality.json").read_text())
    (out / "quality.json").unlink()
    assert main(["report", str(out)]) == 0
    assert "nodes" in capsys.readouterr().out
    after = json.loads((out / "quality.json").read_text())
    assert after["overall"] == before["overall"] and after["conformity"] == before["conformity"]


def test_cli_report_on_a_folder_without_a_mesh(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "holds no mesh.npz" in capsys.readouterr().err


def test_report_without_rendering_is_still_complete():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    data, page = build_report(pts, tets, np.array([0, 1]), ["box", "s"], {"s": np.array([[1, 2, 3]])}, render=False)
    assert data["render"] == "rendering switched off" and b"rendering switched off" in page
    assert data["overall"]["nodes"] == 5 and data["conformity"]["s"]["conforming"]


def test_report_marks_targets_lists_the_worst_elements_and_identifies_the_build(out):
    """Issue 20: pass/fail against the targets, the 20 worst elements with region and location, gmsh's
    SICN and gamma, the mesh stage's repair summary, and the scene's SHA-256, the version and the date."""
    from brachyprep.runtime.version import package_version

    data = json.loads((out / "quality.json").read_text())
    record = json.loads((out / "build.json").read_text())
    ident = data["identification"]
    assert ident["scene_sha256"] == record["scene"]["sha256"] and ident["brachyprep"] == package_version()
    assert ident["written_utc"].endswith("Z")
    assert all(data["checks"].values())  # the sample meets every target
    worst = data["worst_elements"]
    assert len(worst) == 20 and not any(w["outside_targets"] for w in worst)
    m = load_mesh_npz((out / "mesh.npz").read_bytes())
    from brachyprep.pipeline.geometry import quality

    q = quality.metrics(m["points"], m["tets"])
    first = worst[0]
    assert first["dihedral_min_deg"] == pytest.approx(q["min_dihedral"][first["tet"]])
    assert first["centroid_mm"] == pytest.approx(m["points"][m["tets"][first["tet"]]].mean(axis=0), abs=0.01)
    assert first["region"] == m["region_names"][m["region"][first["tet"]]]
    gm = data["gmsh_quality"]["overall"]
    assert 0 < gm["minSICN"]["min"] <= gm["minSICN"]["median"] <= 1 and 0 < gm["gamma"]["min"] <= 1
    assert data["mesh"]["repair"]["bad_after"] == 0 and "support" in data["mesh"]
    page = (out / "quality.html").read_text()
    assert page.count('class="pass"') >= 6 and 'class="fail"' not in page
    assert "The 20 worst elements" in page and "A cut through the volume mesh" in page
    assert page.count("data:image/png;base64,") == 5  # histograms x2, worst, cut, boundaries


def test_a_mesh_outside_the_targets_fails_its_marks_and_leads_the_worst_list():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0.02]], float)  # tet 1: a sliver
    tets = np.array([[0, 1, 2, 3], [0, 1, 2, 4]])
    data, page = build_report(pts, tets, np.array([0, 1]), ["box", "s"], {}, render=False)
    assert not data["checks"]["dihedral_min_deg"] and data["overall"]["outside_targets"] >= 1
    assert data["worst_elements"][0]["tet"] == 1 and data["worst_elements"][0]["outside_targets"]
    assert b'class="fail">FAIL' in page


def test_quality_measures_agree_with_vtk_and_an_independent_dihedral_computation(out):
    """pipeline/geometry/quality.py against VTK's Verdict (pyvista's cell_quality): the volume is VTK's and
    the aspect ratio VTK's times sqrt(6) (Verdict normalises it to 1 for the regular tet).  VTK's tet
    "min_angle" is not the minimum dihedral angle (on the sample it differs on about a quarter of the
    tets: an obtuse dihedral theta counts as 180 - theta), so the dihedral angles are checked against
    an independent computation: the angle between the two faces' edges projected off the shared edge."""
    import itertools

    import pyvista as pv

    from brachyprep.pipeline.geometry import quality

    m = load_mesh_npz((out / "mesh.npz").read_bytes())
    P, T = m["points"], m["tets"]
    q = quality.metrics(P, T)
    vtk = pv.UnstructuredGrid({pv.CellType.TETRA: T}, P).cell_quality(["volume", "aspect_ratio"]).cell_data
    assert np.allclose(q["volume"], vtk["volume"], rtol=1e-10)
    assert np.allclose(q["aspect_ratio"], np.sqrt(6.0) * vtk["aspect_ratio"], rtol=1e-10)
    D = quality.dihedral_angles(P, T)
    for e in np.random.default_rng(0).choice(len(T), 200, replace=False):
        X = P[T[e]]
        got = []
        for i, j in itertools.combinations(range(4), 2):
            k, l = (v for v in range(4) if v not in (i, j))
            a = (X[j] - X[i]) / np.linalg.norm(X[j] - X[i])
            u, w = X[k] - X[i], X[l] - X[i]
            u, w = u - (u @ a) * a, w - (w @ a) * a
            got.append(np.degrees(np.arccos(u @ w / np.linalg.norm(u) / np.linalg.norm(w))))
        assert np.allclose(np.sort(got), np.sort(D[e]), atol=1e-8)
