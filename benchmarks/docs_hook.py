"""MkDocs hook: the committed benchmark results as documentation pages, rendered from their JSON.

``benchmarks/bench_report/bench.json`` (the sample) and ``benchmarks/bench_report_eclipse/bench.json``
become ``results/sample/`` and ``results/eclipse/``: the page and its plots are drawn from the JSON
at docs build time by the bench's own renderer (:func:`brachyprep.benchmarks.report.write_report`),
so a number on those pages is the committed run's and cannot drift from it.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
REPORTS = {"sample": ROOT / "benchmarks" / "bench_report", "eclipse": ROOT / "benchmarks" / "bench_report_eclipse"}
_TMP = tempfile.TemporaryDirectory(prefix="brachyprep-docs-")


def on_files(files, config):
    from brachyprep.benchmarks.report import write_report

    for name, folder in REPORTS.items():
        out = Path(_TMP.name) / name
        write_report(out, json.loads((folder / "bench.json").read_text()))
        source = folder.relative_to(ROOT) / "bench.json"
        page = (out / "bench.md").read_text()
        page = page.replace("\n", f"\n\n*Rendered from `{source}` by the docs build.*\n\n", 1)
        files.append(File.generated(config, f"results/{name}/index.md", content=page))
        for png in sorted(out.glob("*.png")):
            files.append(File.generated(config, f"results/{name}/{png.name}", abs_src_path=str(png)))
    return files
