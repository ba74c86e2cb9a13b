"""The README's commands are the ones CI and users run."""

from __future__ import annotations

import json
import re
import shlex
import shutil

from helpers import REPO

from brachyprep.cli.main import main

README = (REPO / "README.md").read_text()


def _block_after(heading: str) -> str:
    section = README.split(f"## {heading}", 1)[1]
    return re.search(r"^    (\S.*)$", section, re.M).group(1).strip()


def test_ci_runs_exactly_the_readme_install_and_test_commands():
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    install, test = _block_after("Install"), _block_after("Test")
    assert test == "python -m pytest -n 2"
    assert f"python -m {install}" in ci
    assert test in ci
    assert f"{test} -m slow" in ci  # the slow cases run in CI too


def test_readme_main_job_runs(tmp_path, monkeypatch, capsys):
    command = _block_after("The main job, on the bundled sample")
    assert command == "brachyprep build samples/trus_phantom"
    shutil.copytree(REPO / "samples" / "trus_phantom", tmp_path / "samples" / "trus_phantom")
    monkeypatch.chdir(tmp_path)
    argv = shlex.split(command)
    assert main(argv[1:]) == 0
    record = json.loads((tmp_path / "brachyprep-out" / "trus_phantom" / "build.json").read_text())
    assert record["status"] == "ok"
    assert set(record["stages"]) == {
        "extract",
        "cull",
        "template",
        "tile",
        "mesh",
        "renumber",
        "report",
        "kinv",
        "tag",
        "bundle",
    }
    # the README's validate command accepts what the main job wrote
    assert main(["validate", "brachyprep-out/trus_phantom/bundle.vtkhdf"]) == 0


def test_readme_is_a_quick_start_whose_links_resolve():
    lines = README.splitlines()
    assert len(lines) <= 150
    first_screen = "\n".join(lines[:40])
    assert "pip install" in first_screen and "python -m pytest" in first_screen
    for target in re.findall(r"\]\(([^)#]+)\)", README):
        assert (REPO / target).exists(), target


def test_the_readme_scale_table_is_the_committed_bench_run():
    """Every figure of the README's scale table is in benchmarks/results_scale.md, on its build's rows."""
    bench = (REPO / "benchmarks" / "results_scale.md").read_text()
    rows: dict[str, list[str]] = {}
    for line in bench.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) > 4 and (cells[0].startswith("sample") or cells[0].startswith("CT patient")):
            rows.setdefault(cells[0], []).extend(v for c in cells[1:] for v in c.split(" / "))
    table = README[README.index("## Scale") :].split("\n\n")[2]
    lines = table.splitlines()[2:]
    assert len(lines) == 4
    for line in lines:
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
        assert cells[0] in rows, cells[0]
        for value in cells[1:]:
            assert value in rows[cells[0]], (cells[0], value)


def test_the_readme_accuracy_table_is_the_committed_bench_run():
    """Every figure of the README's accuracy table is in benchmarks/results_accuracy.md's sample table."""
    bench = (REPO / "benchmarks" / "results_accuracy.md").read_text()
    rows = {}
    for line in bench.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 6 and cells[0] in ("tet4", "tet4-anp", "tet10") and cells[1].isdigit():
            rows[cells[0]] = [float(c) for c in cells[2:5]]
    assert set(rows) == {"tet4", "tet4-anp", "tet10"}
    table = README[README.index("## Accuracy") :].split("\n\n")[2]
    for line in table.splitlines()[2:]:
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
        element = cells[0].split()[0]
        median, worst, amplitude = (float(c.rstrip(" %")) for c in cells[1:4])
        ref = rows[element]
        assert abs(median - 100 * ref[0]) < 0.05 and abs(worst - 100 * ref[1]) < 0.05 and abs(amplitude - ref[2]) < 5e-4
