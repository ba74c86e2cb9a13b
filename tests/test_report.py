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
