"""Mesher chains on the real pelvic sets and the hardest generated patients, in one run.

    python benchmarks/bench_adapt.py [--json benchmarks/results_adapt.json]

Chains (each a scene override on the default scene, built up to ``renumber`` in a fresh cache):

* ``gmsh bare``: gmsh's advancing front and its optimisers on the tiled surfaces, nothing else
  (``mesh.repair = false``, ``mesh.fallback = "none"``, ``mesh.adapt = "never"``);
* ``gmsh + repair + delaunay``: the chain before MMG (``mesh.adapt = "never"``);
* ``gmsh surface remesh``: every structure's surface remeshed by gmsh first (``surface = "remesh"``,
  ``mesh.adapt = "never"``), the other candidate that was already in the tree;
* ``default (adapt auto)``: MMG (mmgpy) where the first mesh leaves poor tets;
* ``adapt always``: MMG on every build.

Columns as in ``bench_mesh_cases.py`` (MMG's part: whether its mesh was kept, its poor tets, and the
measured Hausdorff distance, mm, of each adapted structure surface to its tiled surface).  Single runs (the
meshing seconds vary by ~20 % between runs on this machine).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from brachyprep.benchmarks.bench_mesh_cases import (
    ECLIPSE_BLADDER,
    ECLIPSE_SCENE,
    HEADERS,
    ONCENTRA_SCENE,
    measure,
    row,
)
from brachyprep.benchmarks.common import emit, machine_info

CHAINS = {
    "gmsh bare": {"mesh": {"repair": False, "fallback": "none", "adapt": "never"}},
    "gmsh + repair + delaunay": {"mesh": {"adapt": "never"}},
    "gmsh surface remesh": {"mesh": {"adapt": "never", "surface": "remesh"}},
    "default (adapt auto)": {},
    "adapt always": {"mesh": {"adapt": "always"}},
}

#: Generated patients (samples.synthetic.anatomy_patient, seed 1) the anatomy bench found hardest.
SYNTHETIC = ("urethra_touching", "bladder_touching", "rectum_close", "tiny_gland", "tiny_gland_urethra_out")


def _merge(a: dict, b: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in a.items()}
    for k, v in b.items():
        out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None, help="write the numbers here too")
    ap.add_argument("--chains", default=",".join(CHAINS), help="comma-separated chain names")
    args = ap.parse_args(argv)
    from brachyprep.samples.generate import sample_dir
    from brachyprep.samples.synthetic import anatomy_patient

    data = Path(__file__).resolve().parent.parent / "tests" / "data" / "rtstruct"
    print(machine_info())
    results, rows = {}, []
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        (work / "eclipse.toml").write_text(ECLIPSE_SCENE)
        (work / "oncentra.toml").write_text(ONCENTRA_SCENE)
        cases: list[tuple[str, Path, Path | None, dict]] = [("sample", sample_dir(), None, {})]
        if (data / "eclipse_prostate_phantom").is_dir():
            cases += [
                ("eclipse PTV + rectum", data / "eclipse_prostate_phantom", work / "eclipse.toml", {}),
                ("eclipse + bladder", data / "eclipse_prostate_phantom", work / "eclipse.toml", ECLIPSE_BLADDER),
            ]
        if (data / "oncentra_gyn").is_dir():
            cases.append(("oncentra HR-CTV + rectum + bladder", data / "oncentra_gyn", work / "oncentra.toml", {}))
        for v in SYNTHETIC:
            cases.append((f"{v} (seed 1)", anatomy_patient(work / v, v, seed=1), None, {}))
        k = 0
        for case, patient, scene, over in cases:
            for chain in args.chains.split(","):
                k += 1
                c = measure(patient, work / f"b{k}", _merge(over, CHAINS[chain]), scene)
                name = f"{case} / {chain}"
                results[name] = c
                rows.append(row(name, c))
    emit(HEADERS, rows, results, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
