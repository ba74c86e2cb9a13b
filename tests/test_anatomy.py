"""The everyday contour variations of samples/synthetic.py: each patient carries its variation (read
back by ``extract``), and (slow) each builds end to end at the default scene as
benchmarks/results_anatomy.md says, the ones that do not yet meet the targets marked as such."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.pipeline.engine.build import build
from brachyprep.runtime.bundle import BUNDLE_FILE_NAME
from brachyprep.runtime.errors import BrachyprepError
from brachyprep.samples.synthetic import VARIATIONS, anatomy_patient


def _structures(tmp_path, variation):
    r = build(anatomy_patient(tmp_path / "p", variation, seed=1), outdir=tmp_path / "out", until="extract")
    return {s.name: s for s in r.artifacts["extract"].structures}


def test_each_variation_is_in_the_extracted_contours(tmp_path):
    seen = {}
    for v in (
        "plain",
        "bilobed_base",
        "missing_plane",
        "uneven_spacing",
        "tiny_apex",
        "urethra_exits_apex",
        "urethra_exits_base",
        "bladder_touching",
        "urethra_touching",
        "tiny_gland",
        "tiny_gland_urethra_out",
    ):
        seen[v] = _structures(tmp_path / v, v)
    pz = {v: [p.z for p in s["prostate"].planes] for v, s in seen.items()}
    uz = {v: [p.z for p in s["urethra"].planes] for v, s in seen.items()}
    assert len(pz["plain"]) == 11 and np.allclose(np.diff(pz["plain"]), 5.0)
    assert [len(p.loops) for p in seen["bilobed_base"]["prostate"].planes][-2:] == [2, 2]
    assert len(pz["missing_plane"]) == 10 and np.isclose(max(np.diff(pz["missing_plane"])), 10.0)
    gaps = np.diff(pz["uneven_spacing"])
    assert gaps.min() == pytest.approx(2.0) and gaps.max() == pytest.approx(7.0)
    apex = seen["tiny_apex"]["prostate"].planes[0].loops[0].points
    assert len(apex) == 3 and np.ptp(apex[:, 0]) == pytest.approx(2.0, abs=0.01)
    assert min(uz["urethra_exits_apex"]) < min(pz["urethra_exits_apex"]) - 9.0
    assert max(uz["urethra_exits_base"]) > max(pz["urethra_exits_base"]) + 9.0
    assert "bladder" in seen["bladder_touching"] and "bladder" not in seen["plain"]
    # the touching urethra's edge lies on the capsule: its most anterior point is within 0.3 mm of it
    s = seen["urethra_touching"]
    k = 4
    gland = s["prostate"].planes[k].loops[0].points
    ure = s["urethra"].planes[k].loops[0].points
    assert abs(ure[:, 1].min() - gland[:, 1].min()) < 0.3
    # the small gland's urethra lies inside it at mid-gland; placed as in a typical gland, it runs out anteriorly
    for v, outside in (("tiny_gland", False), ("tiny_gland_urethra_out", True)):
        gland, ure = (seen[v][n].planes[5].loops[0].points for n in ("prostate", "urethra"))
        assert (ure[:, 1].min() < gland[:, 1].min()) == outside, v


def test_an_unknown_variation_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown variation"):
        anatomy_patient(tmp_path, "twisted")


#: What each variation does at the default scene today (benchmarks/results_anatomy.md, seed 1):
#: "ok" meets every target; "poor" builds with tets outside the targets; "refused" is a one-line error.
#: Every variation builds: structures that touch or leave their container get shared interfaces, and where
#: gmsh leaves poor tets MMG remeshes the surfaces (mesh.adapt = "auto").
EXPECTED = {
    "plain": "ok",  # MMG (1 tet, aspect 10.7, with the urethra's Hausdorff bound at 0.1 x its thickness)
    "urethra_touching": "ok",  # grazes the capsule: pulled 0.5 mm inside it; MMG: every target (22 poor before)
    "urethra_exits_apex": "ok",  # shared interfaces, MMG (seed 2 keeps 1 tet at 13.3 deg)
    "urethra_exits_base": "ok",
    "bilobed_base": "ok",
    "missing_plane": "ok",
    "uneven_spacing": "ok",
    "tiny_apex": "ok",
    "rectum_close": "ok",  # the rectum 1 mm behind the gland: MMG grades the gap
    "bladder_touching": "ok",  # shared contact patch: MMG (seed 3 keeps 1 tet at its rim)
    "noisy": "ok",
    "oblique": "ok",
    "tiny_gland": "ok",  # its urethra 0.1-0.3 mm inside the capsule and out at apex and base: the film is pulled
    # open (arrangement.close_wedges; 128 poor tets before)
    "huge_gland": "ok",
    "tiny_gland_urethra_out": "poor",  # the urethra runs along the capsule and out of it: 76 poor (211 before)
}


#: The variations whose structures touch or leave their container: meshed through shared interfaces.
SHARED = {
    "urethra_touching",
    "urethra_exits_apex",
    "urethra_exits_base",
    "bladder_touching",
    "tiny_gland",
    "tiny_gland_urethra_out",
}


@pytest.mark.slow
@pytest.mark.parametrize("variation", VARIATIONS)
def test_each_variation_builds_end_to_end_as_the_bench_says(tmp_path, variation):
    from brachyprep.pipeline.geometry import quality

    patient = anatomy_patient(tmp_path / "p", variation, seed=1)
    try:
        # End to end, with TET4's K^-1: the table is about the mesh, and on adapted meshes (up to 3500 nodes,
        # the finer ones near the needle paths) the default tet10 K^-1 takes up to 7 minutes here: issue 18's.
        r = build(patient, outdir=tmp_path / "out", scene_overrides={"kinv": {"element": "tet4"}})
    except BrachyprepError as e:
        outcome, detail = "refused", str(e)
        assert "\n" not in detail and "(fix: " in detail and "gmsh" not in detail, detail  # ours, one line
    else:
        m = r.artifacts["renumber"]
        q = quality.metrics(m.points, m.tets)
        poor = int(np.sum((q["min_dihedral"] < 15.0) | (q["max_dihedral"] > 150.0) | (q["aspect_ratio"] > 10.0)))
        outcome, detail = ("ok" if poor == 0 else "poor"), f"{poor} tets outside the targets"
        assert (r.outdir / BUNDLE_FILE_NAME).is_file()
        rep = r.artifacts["mesh"].surface_report
        assert ("arrangement" in rep) == (variation in SHARED), variation
        # the drawn volumes survive the arrangement (the precedence takes overlaps; the prostate's structure
        # volume holds its urethra): the gland's within 1 %, the others' within 5 %, but a urethra pulled in off
        # the capsule it runs along (tiny_gland_urethra_out: -15 %)
        assert ("structure_mm3" in rep["regions"]["prostate"]) == ("urethra" in rep["regions"])
        changes = {n: v["change_pct"] for n, v in rep["regions"].items() if "change_pct" in v}
        assert abs(changes["prostate"]) < 1.0, changes
        for n, v in changes.items():
            assert abs(v) < (20.0 if (n, variation) == ("urethra", "tiny_gland_urethra_out") else 5.0), (n, changes)
    assert outcome == EXPECTED[variation], detail


@pytest.mark.slow
def test_the_same_contours_mesh_to_the_same_arrays_whatever_the_folder(tmp_path):
    """gmsh numbers its nodes and orders its tets differently from run to run (its sets are ordered by memory
    address); the repair and MMG follow that order, so a touching bladder meshed to 1340-1561 nodes and 6-10
    poor tets with the folder name alone changed.  The mesher's output is put in one canonical order."""
    meshes = []
    for name in ("first", "second-folder"):
        patient = anatomy_patient(tmp_path / name, "bladder_touching", seed=1)
        meshes.append(build(patient, outdir=tmp_path / f"{name}-out", until="mesh").artifacts["mesh"])
    a, b = meshes
    assert np.array_equal(a.points, b.points) and np.array_equal(a.tets, b.tets)
    assert np.array_equal(a.region, b.region)


@pytest.mark.slow
def test_a_touching_bladder_gmsh_cannot_mesh_is_arranged_again_with_another_crossing(tmp_path):
    """Seed 3's bladder: with the vertices moved 0.5 mm across the contact, one landed 0.003 mm from a cut curve
    (an edge no collapse may remove) and gmsh's front and Delaunay both failed (gmsh ends with a segmentation
    fault there): the build stopped with a mesher error.  The arrangement is made again with the next crossing
    distance and meshes.  Built in a fresh interpreter, so the test runner's own process never forks the
    crashing gmsh child (that took an xdist worker down)."""
    import json
    import subprocess
    import sys

    from brachyprep.runtime.tolerances import tol

    patient = anatomy_patient(tmp_path / "p", "bladder_touching", seed=3)
    code = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "import numpy as np\n"
        "from brachyprep.pipeline.engine.build import build\n"
        "from brachyprep.pipeline.geometry import quality\n"
        "m = build(Path(sys.argv[1]), outdir=Path(sys.argv[2]), until='mesh').artifacts['mesh']\n"
        "q = quality.metrics(m.points, m.tets)\n"
        "rep = m.surface_report\n"
        "from brachyprep.runtime.errors import MeshingError\n"
        "from brachyprep.runtime.tolerances import tol\n"
        "object.__setattr__(tol, 'arrangement_cross_retries', ())  # without the retry: the one-line error\n"
        "try:\n"
        "    build(Path(sys.argv[1]), outdir=Path(sys.argv[2]) / 'bare', until='mesh')\n"
        "    refused = ''\n"
        "except MeshingError as e:\n"
        "    refused = str(e)\n"
        "print(json.dumps({'retries': rep['arrangement_retries'], 'cross': rep['arrangement_cross_mm'],\n"
        "    'poor': int(quality.outside_targets(q).sum()), 'min': float(q['min_dihedral'].min()),\n"
        "    'refused': refused}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(patient), str(tmp_path / "out")], capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert [x["cross_mm"] for x in r["retries"]] == [tol.arrangement_cross]
    assert r["cross"] == tol.arrangement_cross_retries[0]
    assert r["poor"] <= 1 and r["min"] > 12.0
    # with no other crossing to try: our one line, naming what was tried, never gmsh's words
    assert "(frontal and delaunay and arrangements crossing 0.5 mm tried)" in r["refused"], r["refused"]
    assert "\n" not in r["refused"] and "(fix: " in r["refused"] and "gmsh" not in r["refused"].lower()


@pytest.mark.slow
def test_a_bladder_cut_to_the_prostate_s_faces_is_arranged(tmp_path):
    """Seed 105's bladder: the tile stage cut its overlap with the prostate away, so the bladder's cut face is
    made of the prostate's own faces: two solids sharing faces, with no overlap for the arrangement's booleans
    to cut along, and vertices exactly on the other's surface, which the crossing moved none of (they were not
    outside it).  The box's boundary then held those faces twice ("repeated edges") and the build stopped
    with that error at every crossing distance.  Vertices on the other surface are moved across it too."""
    from brachyprep.pipeline.geometry import quality

    patient = anatomy_patient(tmp_path / "p", "bladder_touching", seed=105)
    m = build(patient, outdir=tmp_path / "out", until="mesh").artifacts["mesh"]
    moves = m.surface_report["arrangement_moves"]
    assert moves["prostate"]["vertices_moved"] >= 1 and moves["bladder"]["vertices_moved"] >= 1
    assert "arrangement_retries" not in m.surface_report  # the first crossing distance closes
    q = quality.metrics(m.points, m.tets)
    assert int(quality.outside_targets(q).sum()) <= 1 and float(q["min_dihedral"].min()) > 12.0


def test_build_json_is_strict_json_where_a_surface_misses_a_contoured_plane(tmp_path):
    """Seed 2's urethra jumps to the capsule between two planes and the tiler caps its pieces, so its surface
    misses two contoured planes: the tile stage's distance there is infinite, which build.json wrote as
    ``Infinity`` (not JSON: a browser's JSON.parse and jq refuse the file).  It is null now."""
    import json

    def strict(text: str):
        def refuse(name):
            raise ValueError(f"not JSON: {name}")

        return json.loads(text, parse_constant=refuse)

    r = build(anatomy_patient(tmp_path / "p", "urethra_touching", seed=2), outdir=tmp_path / "out", until="tile")
    assert r.records["tile"].summary["structures"]["urethra"]["hausdorff_original_mm"] == float("inf")
    record = strict((tmp_path / "out" / "build.json").read_text())
    urethra = record["stages"]["tile"]["summary"]["structures"]["urethra"]
    assert urethra["hausdorff_original_mm"] is None
    assert [p["z"] for p in urethra["planes"] if p["hausdorff_original"] is None]  # the planes it misses
