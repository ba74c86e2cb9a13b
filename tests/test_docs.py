"""The docs cannot go stale: their examples run, their tables match what the code prints, and the
committed benchmark pages are what the bench renders from the committed JSON."""

from __future__ import annotations

import json
import re

import pytest
from helpers import REPO

from brachyprep.cli.main import main

DOCS = REPO / "docs"


def test_the_scene_example_is_valid(tmp_path):
    from brachyprep.pipeline.engine.scene import load_scene

    toml = (DOCS / "scene.md").read_text().split("```toml", 1)[1].split("```", 1)[0]
    (tmp_path / "scene.toml").write_text(toml)
    scene = load_scene(tmp_path / "scene.toml")
    assert scene.get("structures.urethra.inside") == "prostate"
    assert scene.get("materials.prostate.friction_per_mm") == 0.02  # merged from the defaults


def test_the_cull_table_matches_the_sample(capsys):
    page = (DOCS / "stages" / "cull.md").read_text()
    row = next(line for line in page.splitlines() if line.startswith("| sample (11 contours)"))
    numbers = [int(x) for x in re.findall(r"\d+", row.split("|", 2)[2])]
    assert main(["inspect", str(REPO / "samples" / "trus_phantom"), "--cull-table", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    c = report["rois"]["Prostate"]["cull_nodes"]
    assert numbers == [c["original"], c["3 mm"], c["4 mm"], c["5 mm"]]


def test_the_design_page_shows_the_dag_as_registered(capsys):
    assert main(["stages"]) == 0
    assert (DOCS / "stages.txt").read_text() == capsys.readouterr().out


@pytest.mark.parametrize("folder", ["bench_report", "bench_report_eclipse"])
def test_committed_bench_pages_are_rendered_from_their_json(folder, tmp_path):
    from brachyprep.benchmarks.report import write_report

    committed = REPO / "benchmarks" / folder
    write_report(tmp_path, json.loads((committed / "bench.json").read_text()))
    assert (tmp_path / "bench.md").read_text() == (committed / "bench.md").read_text()


def test_every_page_is_in_the_nav_and_every_nav_entry_exists():
    nav = (REPO / "mkdocs.yml").read_text()
    listed = set(re.findall(r":\s+([\w/]+\.md)", nav))
    pages = {str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md")}
    generated = {"results/sample/index.md", "results/eclipse/index.md"}  # by benchmarks/docs_hook.py
    assert listed - generated == pages


def test_the_kinv_page_counts_are_the_sample_builds(sample_build):
    page = (DOCS / "stages" / "kinv.md").read_text()
    m = re.search(r"(\d+) candidate nodes \((\d+) columns, [\d.]+ MB\)\s+out of (\d+)", page)
    k, mesh = sample_build.artifacts["kinv"], sample_build.artifacts["renumber"]
    assert (int(m.group(1)), int(m.group(2)), int(m.group(3))) == (len(k.nodes), k.block.shape[1], len(mesh.points))


def test_the_mesh_page_default_column_is_the_sample_builds_quality_report(sample_build):
    """The headline table of docs/stages/mesh.md against the sample's quality.json."""
    page = (DOCS / "stages" / "mesh.md").read_text()
    rows = {
        line.split("|")[1].strip(): line.split("|")[2].strip() for line in page.splitlines() if line.startswith("| ")
    }
    q = json.loads((sample_build.outdir / "quality.json").read_text())["overall"]
    assert rows["nodes / tets"] == f"{q['nodes']} / {q['tets']}"
    assert rows["min / max dihedral"] == f"{q['dihedral_min_deg']:.2f}° / {q['dihedral_max_deg']:.2f}°"
    assert rows["max aspect ratio"] == f"{q['aspect_ratio_max']:.2f}"


def test_the_mesh_page_meshing_time_is_the_committed_mesher_runs():
    page = (DOCS / "stages" / "mesh.md").read_text()
    cell = re.search(r"\| meshing time \(median of 3, `benchmarks/results_meshers.md`\) \| ([\d.]+) s \|", page)
    run = re.search(r"meshing ([\d.]+) s \(median", (REPO / "benchmarks" / "results_meshers.md").read_text())
    assert cell and run and cell.group(1) == run.group(1)
