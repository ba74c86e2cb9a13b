"""``brachyprep report BUNDLE_OR_OUTDIR``: regenerate quality.json and quality.html from a bundle or a build's mesh."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from brachyprep.pipeline.stages.report import regenerate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "outdir", type=Path, metavar="BUNDLE_OR_OUTDIR", help="a bundle file, or a build output folder (holds mesh.npz)"
    )


def run(args: argparse.Namespace) -> int:
    data = regenerate(args.outdir)
    o = data["overall"]
    if args.json:
        print(json.dumps(data, indent=1))
    elif not args.quiet:
        print(
            f"{o['nodes']} nodes, {o['tets']} tets, dihedral {o['dihedral_min_deg']:.2f}..{o['dihedral_max_deg']:.2f} "
            f"deg, max aspect ratio {o['aspect_ratio_max']:.2f}; wrote "
            f"{(args.outdir if args.outdir.is_dir() else args.outdir.parent) / 'quality.html'}"
        )
    return 0
