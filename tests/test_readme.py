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
