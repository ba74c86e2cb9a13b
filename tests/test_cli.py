"""The CLI, in-process: exit codes, one-line errors, build/stages/inspect output."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from helpers import make_patient, testdata

from brachyprep.cli.main import main
from brachyprep.samples.generate import sample_dir


def _one_line(err: str) -> str:
    lines = [l for l in err.strip().splitlines() if l.strip() and not l.startswith(("INFO", "WARNING"))]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_build_sample_then_all_cache_hits(tmp_path, capsys):
    out = tmp_path / "out"
    scene = tmp_path / "scene.toml"  # the sample's scene with the thesis's linear tets, which say they lock
    scene.write_text((sample_dir() / "scene.toml").read_text() + '\n[kinv]\nelement = "tet4"\n')
    assert main(["build", str(sample_dir()), "-o", str(out), "--json", "--scene", str(scene)]) == 0
    captured = capsys.readouterr()
    first = json.loads(captured.out)
    assert first["status"] == "ok" and {s["status"] for s in first["stages"].values()} == {"ran"}
    assert "Poisson's ratio 0.49" in captured.err  # said when kinv runs ...
    assert main(["--json", "build", str(sample_dir()), "-o", str(out), "--scene", str(scene)]) == 0  # options first
    captured = capsys.readouterr()
    second = json.loads(captured.out)
    assert {s["status"] for s in second["stages"].values()} == {"cached"}
    assert "WARNING" not in captured.err  # ... and not again on a cached rebuild
    assert any("Poisson's ratio" in w for w in second["warnings"])  # still in the record
    assert (out / "build.json").is_file()


def test_common_options_go_before_or_after_the_command_and_until_names_the_stages(capsys):
    from brachyprep.pipeline.engine.build import load_stages

    assert main(["--json", "stages"]) == 0
    before = json.loads(capsys.readouterr().out)
    assert main(["stages", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == before
    assert main(["-q", "build", "--help"]) == 0
    help_ = " ".join(capsys.readouterr().out.split())
    names = sorted(load_stages())
    assert f"STAGE is one of {', '.join(names)}" in help_  # each stage lives in the module of its name
    assert main(["build", "--until", "nope"]) == 2
    assert "invalid choice: 'nope'" in capsys.readouterr().err


def test_build_without_patient_dir_uses_the_bundled_sample(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["build", "-q"]) == 0
    record = json.loads((tmp_path / "brachyprep-out" / "trus_phantom" / "build.json").read_text())
    assert record["status"] == "ok" and record["scene"]["config"]["name"] == "trus_phantom"


def test_until_and_force(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["build", str(sample_dir()), "-o", str(out), "--until", "extract", "--json"]) == 0
    assert list(json.loads(capsys.readouterr().out)["stages"]) == ["extract"]
    assert main(["build", str(sample_dir()), "-o", str(out), "--force", "--json", "--jobs", "2"]) == 0
    assert {s["status"] for s in json.loads(capsys.readouterr().out)["stages"].values()} == {"ran"}


@pytest.mark.parametrize(
    "setup, args, match",
    [
        ("empty", [], r"holds no files"),
        ("missing", [], r"does not exist"),
        ("bad_scene", [], r"scene\.toml: cull\.threshold: -2 is less than the minimum of 0"),
        ("bad_toml", [], r"is not valid TOML"),
        ("no_prostate", [], r"structure 'prostate' is not in the structure set .*ROIs: 'Bladder'"),
        ("sample", ["--until", "mesher"], r"argument --until: invalid choice: 'mesher' \(choose from 'bundle',"),
        ("sample", ["--scene", "nope.toml"], r"scene file nope\.toml does not exist"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch, setup, args, match):
    monkeypatch.chdir(tmp_path)
    patient = tmp_path / "patient"
    if setup == "empty":
        patient.mkdir()
    elif setup in ("bad_scene", "bad_toml"):
        shutil.copytree(sample_dir(), patient)
        (patient / "scene.toml").write_text("[cull]\nthreshold = -2\n" if setup == "bad_scene" else "[cull\n")
    elif setup == "no_prostate":
        from helpers import circle

        make_patient(patient, {"Bladder": {0.0: [circle(40, 40, 10)]}})
    elif setup == "sample":
        patient = sample_dir()
    code = main(["build", str(patient), "-o", str(tmp_path / "out"), *args])
    err = capsys.readouterr().err
    assert code == 2
    line = _one_line(err)
    assert line.startswith("brachyprep build: error: ")
    assert __import__("re").search(match, line), line


def test_failed_build_leaves_a_complete_build_json(tmp_path, capsys):
    from helpers import circle

    make_patient(tmp_path / "p", {"Bladder": {0.0: [circle(40, 40, 10)]}})
    assert main(["build", str(tmp_path / "p"), "-o", str(tmp_path / "out"), "-q"]) == 2
    record = json.loads((tmp_path / "out" / "build.json").read_text())
    assert record["status"] == "failed" and "prostate" in record["error"]
    assert not list((tmp_path / "out").glob(".*.part"))
    capsys.readouterr()
    # with --json the failure is a JSON object on stdout too, naming the record
    assert main(["build", str(tmp_path / "p"), "-o", str(tmp_path / "out"), "--json"]) == 2
    captured = capsys.readouterr()
    err = json.loads(captured.out)
    assert err["status"] == "failed" and err["exit_code"] == 2 and "prostate" in err["error"]
    assert err["build_json"] == str(tmp_path / "out" / "build.json")
    assert captured.err.count("\n") == 1 and captured.err.startswith("brachyprep build: error:")


def test_debug_shows_the_traceback(tmp_path, capsys):
    (tmp_path / "p").mkdir()
    assert main(["build", str(tmp_path / "p"), "--debug", "-o", str(tmp_path / "o")]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_stages_lists_the_dag(capsys):
    assert main(["stages"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("extract   <- patient")
    assert "cull      <- extract" in out
    assert main(["stages", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["stage"] for r in rows][:2] == ["extract", "cull"]
    assert {r["stage"] for r in rows} >= {"tile", "mesh", "renumber", "kinv", "tag", "bundle", "report"}


def test_inspect_sample_prints_the_cull_table(capsys):
    assert main(["inspect", str(sample_dir()), "--cull-table"]) == 0
    out = capsys.readouterr().out
    row = next(l for l in out.splitlines() if l.startswith("Prostate"))
    assert row.split()[-3:] == ["193", "152", "116"]
    assert "images:   US 12 slices 640x480" in out


@pytest.mark.parametrize("case", ["eclipse_prostate_phantom", "dicompyler_breast", "mim_ct5", "oncentra_gyn"])
def test_inspect_every_real_file(case, capsys):
    assert main(["inspect", str(testdata(case)), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["rois"] and report["rtstruct"].endswith(".dcm")
    assert main(["inspect", str(testdata(case))]) == 0
    assert "RTSTRUCT:" in capsys.readouterr().out


def test_version_and_help(capsys):
    assert main(["--version"]) == 0
    assert "brachyprep" in capsys.readouterr().out
    assert main(["build", "--help"]) == 0
    assert "--until STAGE" in capsys.readouterr().out
    assert main(["frobnicate"]) == 2


def test_build_the_eclipse_phantom_end_to_end_and_with_its_touching_bladder(tmp_path, capsys):
    scene = tmp_path / "scene.toml"
    scene.write_text(
        '[structures.prostate]\naliases = ["PTV"]\n[structures.rectum]\naliases = ["Rectum"]\nrequired = false\n'
    )
    assert (
        main(
            [
                "build",
                str(testdata("eclipse_prostate_phantom")),
                "--scene",
                str(scene),
                "-o",
                str(tmp_path / "o"),
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)  # the mesher's own chatter must not reach stdout
    assert out["status"] == "ok" and out["stages"]["report"]["status"] == "ran"
    quality = json.loads((tmp_path / "o" / "quality.json").read_text())
    assert quality["overall"]["inverted"] == 0 and all(c["conforming"] for c in quality["conformity"].values())
    assert any("no image series" in w for w in out["warnings"])
    # culled at the thesis's 5 mm, gmsh alone leaves poor tets between the PTV and the rectum (1.3 mm apart); MMG's
    # surfaces, graded to the gap, meet every target: no warning, in the build's output or the report
    assert not [w for w in out["warnings"] + quality["warnings"] if "repair window" in w]
    o = quality["overall"]
    assert o["dihedral_min_deg"] >= 15.0 and o["dihedral_max_deg"] <= 150.0 and o["aspect_ratio_max"] <= 10.0
    record = json.loads((tmp_path / "o" / "build.json").read_text())
    assert record["stages"]["mesh"]["summary"]["surfaces"]["adapt"]["kept"]
    # the bladder touches the PTV (tile cut a 1.4 mm^3 overlap away): one shared interface, conforming
    scene.write_text(
        scene.read_text() + '[structures.bladder]\naliases = ["Bladder"]\nmaterial = "tissue"\nrequired = false\n'
    )
    o2 = tmp_path / "o2"
    args = ["build", str(testdata("eclipse_prostate_phantom")), "--scene", str(scene), "-o", str(o2)]
    assert main([*args, "--until", "renumber"]) == 0  # renumber checks conformity
    summary = json.loads((o2 / "build.json").read_text())["stages"]["mesh"]["summary"]["surfaces"]
    shared = [p for p in summary["arrangement"] if {p["inside"], p["outside"]} == {"prostate", "bladder"}]
    assert shared and sum(p["triangles"] for p in shared) > 0
    assert summary["regions"]["bladder"]["change_pct"] == pytest.approx(0.0, abs=1.0)


def test_simulate_writes_the_force_log_plot_and_trus_frames(sample_bundle, tmp_path, capsys):
    import csv

    import matplotlib.image as mpimg

    run = tmp_path / "run"
    assert (
        main(
            [
                "simulate",
                str(sample_bundle.parent),
                "--hole",
                "D4",
                "--depth",
                "30",
                "--speed",
                "0.5",
                "--trus-every",
                "20",
                "-o",
                str(run),
                "-q",
            ]
        )
        == 0
    )
    rows = list(csv.DictReader((run / "forces.csv").open()))
    assert len(rows) == 60 and float(rows[-1]["depth_mm"]) == 30.0
    assert rows[0]["events"].startswith("added") and any("punctured prostate" in r["events"] for r in rows)
    peak = max(float(r["axial_force_N"]) for r in rows)
    assert 0.5 < peak < 5.0
    frames = sorted((run / "trus").glob("frame_*.png"))
    assert [f.name for f in frames] == ["frame_0020.png", "frame_0040.png", "frame_0060.png"]
    img = mpimg.imread(frames[-1])
    assert img.shape[:2] == (480, 640) and img[..., 0].max() == 1.0  # the needle's white spot
    assert mpimg.imread(run / "force_vs_depth.png").shape[0] > 100
    summary = json.loads((run / "run.json").read_text())
    assert summary["steps"] == 60 and summary["trus_frames"] == 3 and summary["events"]
    assert summary["trus_warm_s"] > 0 and summary["trus_ms_max"] >= summary["trus_ms_median"] > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left
    # a second run replaces the folder whole, when asked to (--force)
    again = ["simulate", str(sample_bundle), "--hole", "c3.5", "--depth", "5", "-o", str(run), "-q"]
    assert main(again) == 2 and (run / "trus").exists()
    assert main([*again, "--force"]) == 0
    assert not (run / "trus").exists() and len(list(csv.DictReader((run / "forces.csv").open()))) == 20


def test_simulate_sweeps_the_trus_plane_there_and_back(sample_bundle, tmp_path):
    """--probe-sweep moves the plane a step a frame over the acquired slices and back, as a stepper does;
    every frame is a new plane, none is the tip's."""
    import matplotlib.image as mpimg

    from brachyprep.cli.simulate import _Sweep

    sweep = _Sweep(10.0, 12.0, 0.75)
    assert [sweep.next() for _ in range(7)] == [10.0, 10.75, 11.5, 11.75, 11.0, 10.25, 10.5]
    run = tmp_path / "run"
    args = ["simulate", str(sample_bundle), "--hole", "D4", "--depth", "12", "--speed", "0.5"]
    assert main([*args, "--trus-every", "2", "--probe-sweep", "1.5", "-o", str(run), "-q"]) == 0
    summary = json.loads((run / "run.json").read_text())
    assert summary["trus_plane"] == "sweep, 1.5 mm a frame" and summary["trus_frames"] == 12
    frames = [mpimg.imread(f)[..., 0] for f in sorted((run / "trus").glob("frame_*.png"))]
    assert len(frames) == 12 and all(np.abs(a - b).max() > 0 for a, b in zip(frames, frames[1:]))


@pytest.mark.parametrize(
    "args, match",
    [
        (["--hole", "Q7", "--depth", "10"], "template hole 'Q7'"),
        (["--hole", "D4", "--depth", "-3"], "--depth must be > 0"),
        (["--hole", "D4", "--depth", "10", "--speed", "0"], "--speed must be > 0"),
        (["--hole", "D4", "--depth", "10", "--footprint", "-1"], "--footprint MM"),
        (["--hole", "D4", "--depth", "10", "--remesh", "exact", "--contact", "footprint"], "--contact node"),
        (["--hole", "D4", "--depth", "10", "--probe-sweep", "0.5", "--probe-z", "30"], "pass one of them"),
        (["--hole", "D4", "--depth", "10", "--probe-sweep", "0"], "--probe-sweep must be a positive step"),
    ],
)
def test_simulate_bad_arguments_are_one_line_and_exit_2(sample_bundle, tmp_path, capsys, args, match):
    run = tmp_path / "run"
    assert main(["simulate", str(sample_bundle), *args, "-o", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]
    assert not run.exists() and not list(tmp_path.iterdir())


@pytest.mark.slow
def test_bench_quick_writes_the_report_with_real_numbers(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "--quick", "--repeats", "1", "-o", str(out), "-q"]) == 0
    data = json.loads((out / "bench.json").read_text())
    cull, sizes = data["culling"], data["element_size"]
    assert [c["threshold_mm"] for c in cull] == [3.0, 5.0]
    assert cull[0]["contour_nodes"] > cull[1]["contour_nodes"] and cull[0]["hausdorff_mm"] < cull[1]["hausdorff_mm"]
    # the default support (box faces and the rectum) does not hang on the prostate's culling, as the
    # thesis's node patch did (8 and 4 nodes at 3 and 5 mm)
    f3, f5 = cull[0]["fixed_nodes"], cull[1]["fixed_nodes"]
    assert min(f3, f5) > 100 and abs(f3 - f5) <= 0.1 * f5
    assert sizes[-1]["reference"] and sizes[0]["mesh_nodes"] < sizes[-1]["mesh_nodes"]
    assert 0.0 < sizes[0]["fem_error_rel_l2"] < 0.2 and sizes[-1]["fem_error_rel_l2"] == 0.0
    assert sizes[0]["fem_error_max"] > sizes[0]["fem_error_rel_l2"]  # the worst of the 27 loads above their median
    assert {t["interpolation"] for t in data["trus"]} == {"nearest", "linear", "cubic"}
    assert all(r["finite"] for r in data["stability"]) and len(data["stability"]) == 14
    k64, k32 = data["kinv"]
    assert (k64["dtype"], k32["dtype"]) == ("float64", "float32") and k32["block_mb"] < 0.6 * k64["block_mb"]
    assert 0 < k32["displacement_error"] < 1e-5  # float32 K^-1 moves the simulated tissue by < 1e-5 relative
    t1, t2 = data["tags"]
    assert (
        t2["bundle_mb"] <= t1["bundle_mb"] and t2["grey_difference_max"] <= 1.0
    )  # the TRUS map: within one grey level; the bundle holds no tag weights, so stride saves little there
    # growth exponents are timings: only their presence is checked here (the numbers live in the report)
    assert set(data["growth"]) >= {"mesh", "kinv"} and np.isfinite(data["growth"]["kinv"]["exponent"])
    assert data["growth"]["kinv"]["peak_mb_large"] > 50  # MiB, measured per stage on Linux
    # the box grading: the uniform 14 mm box against a 60 mm far size (--quick's two rows)
    uniform, graded = data["box_grading"]
    assert (uniform["far_element_mm"], graded["far_element_mm"]) == (14.0, 60.0)
    assert (
        graded["mesh_nodes"] < 0.7 * uniform["mesh_nodes"]
        and graded["fem_error_rel_l2"] > uniform["fem_error_rel_l2"] > 0
    )
    assert uniform["pareto"] and graded["pareto"]
    # the mesher comparison: the default meets the mesh quality targets (its node budget takes the 60 mm far
    # box, see test_mesh), the same mesh without the repair does not
    default, bare = data["meshers"]
    assert "(default)" in default["mesher"] and default["nodes"] <= 700 and default["interface_kept"] == 1.0
    assert (
        default["dihedral_min_deg"] >= 15.0
        and default["dihedral_max_deg"] <= 150.0
        and default["aspect_ratio_max"] <= 10.0
    )
    assert bare["dihedral_min_deg"] < 15.0 and bare["interface_kept"] == 1.0
    geo = {r["case"]: r for r in data["geometry_stability"]}
    assert len(geo) == 4 and all(r["outcome"] == "built" and r["conforming"] for r in geo.values())
    assert abs(geo["contour planes 0.01 mm apart"]["error"]) < 1e-9  # united, not holed
    assert abs(geo["2 mm urethra meshed at 7 mm"]["error"]) < 0.02  # keeps its tiled volume
    assert geo["structures 0.5 mm apart"]["error"] == 0.0 and geo["one ROI as two lobes 0.5 mm apart"]["error"] == 0.0
    md = (out / "bench.md").read_text()
    assert "## Culling threshold" in md and "## Stability" in md and (out / "element_size.png").stat().st_size > 1000
    assert "## Box grading" in md and "## Meshers" in md and (out / "box_grading.png").stat().st_size > 1000


def test_pareto_front():
    from brachyprep.benchmarks.report import pareto

    assert pareto([1, 2, 3, 4], [4, 3, 3.5, 1]) == [True, True, False, True]
    assert pareto([1, 1], [2, 2]) == [True, True]


def test_grid_field_interpolates_a_linear_field_exactly():
    """Without an image series the bench samples the FEM field on a 2 mm grid: barycentric
    interpolation in VTK-located tets must reproduce a linear field to rounding, and mark points
    outside the mesh."""
    import scipy.spatial

    from brachyprep.benchmarks.report import _grid_field

    rng = np.random.default_rng(3)
    pts = np.vstack(
        [np.stack(np.meshgrid(*[[0.0, 10.0]] * 3, indexing="ij"), -1).reshape(-1, 3), rng.uniform(1, 9, (40, 3))]
    )
    from brachyprep.pipeline.stages.renumber import right_handed

    tets, _ = right_handed(pts, scipy.spatial.Delaunay(pts).simplices)  # as in every bundle
    A = np.array([[0.1, -0.2, 0.3], [0.05, 0.0, -0.1], [0.2, 0.1, 0.0]])
    u = pts @ A.T + [1.0, 2.0, 3.0]
    target = np.array([[1.0, 1.0, 1.0], [12.0, 9.0, 9.0]])  # the grid runs past the cube along x
    [field], el = _grid_field(u[None], pts, tets, target)  # one load
    grid = np.stack(
        np.meshgrid(np.arange(1, 12.1, 2.0), np.arange(1, 9.1, 2.0), np.arange(1, 9.1, 2.0), indexing="ij"), -1
    ).reshape(-1, 3)
    inside = grid[:, 0] <= 10.0
    assert np.array_equal(el >= 0, inside)
    assert np.allclose(field[inside], grid[inside] @ A.T + [1.0, 2.0, 3.0], atol=1e-12)
    assert np.all(np.isnan(field[~inside]))


def test_bench_on_a_missing_patient_dir_is_one_line_and_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", str(tmp_path / "nope"), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    assert not out.exists()


def test_the_bench_reference_loads_leave_the_fixed_nodes_fixed(bundle):
    """K has identity rows at the fixed dofs, so a load there would move a fixed node by itself."""
    from brachyprep.benchmarks.report import LOAD_N, reference_displacements

    us = reference_displacements(bundle)
    assert us.shape == (27, len(bundle.points), 3)
    fixed = bundle.read("/fem/fixed_nodes")
    assert np.all(us[:, fixed[fixed < len(bundle.points)]] == 0.0)
    assert np.all(np.isfinite(us)) and np.abs(us).max() > 1e-4  # the loads (LOAD_N each) do move the tissue
    assert LOAD_N == 0.1


def test_bench_accuracy_quick_writes_the_analytic_tables(tmp_path, capsys):
    """``brachyprep bench --accuracy --quick``: the three elements on Lamé's sphere and the cantilever
    against their analytic answers, in seconds; the locking shows (tet4 far off at nu = 0.499)."""
    assert main(["bench", "--accuracy", "--quick", "-o", str(tmp_path)]) == 0
    text = (tmp_path / "accuracy.md").read_text()
    assert text == capsys.readouterr().out
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 7 and cells[0] in ("tet4", "tet4-anp", "tet10"):  # the sphere's table
            rows[cells[0], float(cells[1]), float(cells[2])] = float(cells[4])
    assert len(rows) == 3 * 4 * 2
    assert rows["tet10", 0.499, 4.0] < 0.06 and rows["tet4", 0.499, 4.0] > 0.5  # measured 0.041, 0.82
    assert all(rows["tet10", nu, 4.0] < rows["tet4-anp", nu, 4.0] < rows["tet4", nu, 4.0] for nu in (0.45, 0.49))
