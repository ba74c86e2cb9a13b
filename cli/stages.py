"""``brachyprep stages``: the build DAG, implemented and planned stages."""

from __future__ import annotations

import argparse
import json

from brachyprep.pipeline.engine import dag
from brachyprep.pipeline.engine.build import load_stages


def add_arguments(p: argparse.ArgumentParser) -> None:
    pass


def run(args: argparse.Namespace) -> int:
    stages = load_stages()
    order = dag.stage_order(stages)
    rows = []
    for name in order + [n for n in dag.PLANNED_STAGES if n not in stages]:
        st = stages.get(name)
        inputs = st.inputs if st else dag.PLANNED_STAGES[name]
        rows.append({
            "stage": name,
            "inputs": list(inputs),
            "implemented": st is not None,
            "version": st.version if st else None,
            "summary": st.summary if st else "planned",
        })
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    width = max(len(", ".join(r["inputs"])) for r in rows)
    for r in rows:
        mark = "" if r["implemented"] else "  (planned)"
        print(f"{r['stage']:<9} <- {', '.join(r['inputs']):<{width}}  {r['summary']}{mark}")
    return 0
