"""``brachyprep stages``: the build DAG as the stages registered it."""

from __future__ import annotations

import argparse
import json

from brachyprep.pipeline.engine import dag
from brachyprep.pipeline.engine.build import load_stages


def add_arguments(p: argparse.ArgumentParser) -> None:
    pass


def run(args: argparse.Namespace) -> int:
    stages = load_stages()
    rows = [
        {
            "stage": name,
            "inputs": list(stages[name].inputs),
            "version": stages[name].version,
            "code_hash": stages[name].code_hash,
            "modules": list(stages[name].modules),
            "summary": stages[name].summary,
        }
        for name in dag.stage_order(stages)
    ]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    width = max(len(", ".join(r["inputs"])) for r in rows)
    for r in rows:
        print(f"{r['stage']:<9} <- {', '.join(r['inputs']):<{width}}  {r['summary']}")
    return 0
