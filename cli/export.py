"""``brachyprep export BUNDLE --format F -o PATH [--frame scene|patient] [--order 1|2] [--force]``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from brachyprep.pipeline.export import FORMATS, FRAMES, export_bundle


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", type=Path, help="a bundle file (bundle.vtkhdf) or a build output folder holding one")
    p.add_argument(
        "--format",
        "-f",
        required=True,
        choices=list(FORMATS),
        help="; ".join(f"{k}: {v[1]}" for k, v in FORMATS.items()),
    )
    p.add_argument("-o", "--output", type=Path, required=True, help="the file to write (for slicer: a folder)")
    p.add_argument(
        "--frame", choices=FRAMES, help="scene (default) or patient (DICOM LPS, mm); slicer is always patient"
    )
    p.add_argument("--order", type=int, choices=(1, 2), help="1: corners only; 2: 10-node tets (default: the bundle's)")
    p.add_argument("--force", action="store_true", help="replace the output if it exists")


def run(args: argparse.Namespace) -> int:
    res = export_bundle(args.bundle, args.format, args.output, frame=args.frame, order=args.order, force=args.force)
    if args.json:
        print(json.dumps(res.summary(), indent=1))
    elif not args.quiet:
        more = [] if res.format == "slicer" else res.files[1:]  # a folder: its files are listed in --json
        print(
            f"wrote {res.files[0]} ({res.format}, frame {res.frame}, {res.nodes} nodes, {res.cells} "
            f"{'10' if res.order == 2 else '4'}-node tets)"
            + "".join(f"\n  and {f}" for f in more)
            + "".join(f"\n  note: {n}" for n in res.notes)
        )
    return 0
