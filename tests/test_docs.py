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


def test_the_mesh_page_prose_is_the_committed_mesh_cases():
    """The figures docs/stages/mesh.md quotes from benchmarks/results_mesh_cases.json, as it rounds them."""
    page = " ".join((DOCS / "stages" / "mesh.md").read_text().split())
    c = json.loads((REPO / "benchmarks" / "results_mesh_cases.json").read_text())

    def angles(case):
        return f"{c[case]['min_dihedral']:.2f}° / {c[case]['max_dihedral']:.2f}°"

    default, bare, far = c["sample, default"], c["sample, no repair"], c["sample, box.far_element_size 60"]
    remeshed = c["sample, surfaces remeshed"]["surfaces"]
    alone, alone_bare = c["prostate alone, default"], c["prostate alone, no fallback"]
    ecl, ecl_off, ecl_front, ecl_bare = (
        c["eclipse, cull 5 (default)"],
        c["eclipse, cull 5, MMG off"],
        c["eclipse, cull 5, MMG off, no fallback"],
        c["eclipse, cull 5, no repair, no fallback"],
    )
    c2 = c["eclipse, cull 2, MMG off"]
    ebn, oncn = (
        "eclipse + bladder (touching), cull 5 (default)",
        "oncentra HR-CTV + rectum + bladder (touching), cull 5 (default)",
    )
    eb, onc = c[ebn], c[oncn]
    ebo, onco = c["eclipse + bladder (touching), MMG off"], c["oncentra HR-CTV + rectum + bladder (touching), MMG off"]
    assert eb["shared_interfaces"] and onc["shared_interfaces"] and not ecl["shared_interfaces"]
    a, surf = ecl["adapt"], ecl["adapt"]["surfaces"]
    expected = [
        " / ".join(f"{remeshed[n]['volume_change_pct']:.2f} %" for n in ("prostate", "urethra", "rectum")),
        " / ".join(f"{remeshed[n]['hausdorff_mm']:.2f}" for n in ("prostate", "urethra", "rectum")) + " mm",
        f"keeps {c['sample, surfaces remeshed']['repair']['bad_after']} poor tets",
        f"has {bare['min_dihedral']:.2f}° at worst",
        f"give {angles('sample, no repair')} with {bare['outside_targets']} tets outside the targets",
        f"the {default['repair']['bad_before']} tets outside its window",
        f"for {default['repair']['nodes_added']} new nodes and {default['repair']['nodes_moved']} moves",
        f"at {far['nodes']} nodes",
        f"at {c['sample, delaunay']['nodes']} nodes with the default box",
        f"| {far['nodes']} / {far['tets']} |",
        f"| {angles('sample, box.far_element_size 60')} |",
        f"| {far['max_aspect']:.2f} |",
        f"| {default['radius_edge_over_2']} of {default['tets']} | {far['radius_edge_over_2']} of {far['tets']} |",
        f"({alone_bare['interior_nodes_prostate']} nodes inside the prostate off its surface)",
        f"{alone_bare['repair']['bad_after']} poor tets stay, {angles('prostate alone, no fallback')}",
        f"gives {alone['nodes']} nodes at {angles('prostate alone, default')}, aspect {alone['max_aspect']:.2f}",
        f"bulges up to {a['projected_max_mm']:.1f} mm off the tiled facets",
        f"MMG's volume has {a['nodes_mmg']} nodes, gmsh's on its surfaces {a['nodes']}",
        f"{ecl_front['repair']['bad_after']} poor tets stay, against the {ecl_bare['outside_targets']} of the "
        "unrepaired mesh",
        f"has {a['poor_tets_gmsh_unrepaired']} tets outside the repair window",
        f"fallback: {angles('eclipse, cull 5, no repair, no fallback')}, aspect {ecl_bare['max_aspect']:.2f})",
        f"every target: {ecl['nodes']} nodes, {angles('eclipse, cull 5 (default)')}, aspect {ecl['max_aspect']:.2f}, "
        f"in {ecl['mesh_seconds']:.1f} s of meshing",
        f"within {surf['prostate']['hausdorff_mm']:.2f} / {surf['rectum']['hausdorff_mm']:.2f} mm of the tiled ones",
        f"keeps {ecl_off['repair']['bad_after']} poor tets, against the front's {ecl_front['repair']['bad_after']}: "
        f"{ecl_off['nodes']} nodes, {angles('eclipse, cull 5, MMG off')}, aspect {ecl_off['max_aspect']:.2f}, in "
        f"{ecl_off['mesh_seconds']:.1f} s",
        f"({angles('eclipse, cull 2, MMG off')}, aspect {c2['max_aspect']:.2f}, {c2['nodes']} nodes, through the "
        "fallback",
        f"leaves {eb['outside_targets']} tets outside the targets ({angles(ebn)}, {eb['nodes']} nodes, conforming) "
        f"where gmsh alone left {ebo['outside_targets']}",
        f"Bladder {onc['outside_targets']} ({angles(oncn)}) where gmsh alone left {onco['outside_targets']}",
        f"mesh in {eb['mesh_seconds']:.1f} and {onc['mesh_seconds']:.1f} s",
    ]
    missing = [e for e in expected if e not in page]
    assert not missing, missing
    assert c2["outside_targets"] == 0 and c["eclipse, cull 3, MMG off"]["repair"]["bad_after"] == 1
    assert c2["fallback"]["kept"] and ecl_off["fallback"]["kept"]
    assert ecl["outside_targets"] == 0 and a["kept"] and a["poor_tets_gmsh_unrepaired"] > 30


def test_the_view_page_speed_is_the_committed_bench():
    """The figures docs/view.md and docs/status.md quote from benchmarks/results_view.json, as they round them."""
    rows = {r["client"]: r for r in json.loads((REPO / "benchmarks" / "results_view.json").read_text())["rows"]}
    alone, trus = rows["server alone"], rows["server with TRUS"]
    page = next(r for k, r in rows.items() if k.startswith("the page") and "TRUS frames off" not in k)
    off = next(r for k, r in rows.items() if k.startswith("the page") and "TRUS frames off" in k)
    text = " ".join((DOCS / "view.md").read_text().split())
    for phrase in (
        f"answers a move in {alone['round trip ms (median)']:.1f} ms alone (median)",
        f"and {trus['round trip ms (median)']:.1f} ms while TRUS frames are made beside it",
        f"the page applied {page['updates/s']:.1f} updates a second with TRUS frames ({page['TRUS frames/s']:.1f} "
        f"frames a second) and {off['updates/s']:.1f} without",
        f"it drew the 3D view {page['3D draws/s']:.1f} times a second",
    ):
        assert phrase in text, phrase
