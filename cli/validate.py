"""``brachyprep validate BUNDLE``: check a bundle against its layout, checksums and invariants."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from brachyprep.runtime.bundle import bundle_path, validate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", type=Path, help="a bundle file (bundle.vtkhdf) or a build output folder holding one")
    p.add_argument("--no-checksums", action="store_true", help="skip reading every dataset to verify its SHA-256")


def run(args: argparse.Namespace) -> int:
    path = bundle_path(args.bundle)
    res = validate(path, checksums=not args.no_checksums)
    if args.json:
        print(
            json.dumps(
                {
                    "path": res.path,
                    "ok": res.ok,
                    "violations": res.violations,
                    "unknown": res.unknown,
                    "summary": res.summary,
                },
                indent=1,
            )
        )
    elif res.ok:
        if not args.quiet:
            s = res.summary
            print(
                f"{path}: valid brachyprep bundle {s.get('format_version')}: {s.get('n')} nodes, {s.get('k')} tets, "
                f"{s.get('r')} regions, K^-1 {s.get('kinv_mode')} ({s.get('c')} nodes), {s.get('size_mb', 0):.1f} MB"
                + (f"; {len(res.unknown)} entries unknown to this version (ignored)" if res.unknown else "")
            )
    else:
        print(f"brachyprep validate: {path}: {len(res.violations)} violation(s):", file=sys.stderr)
        for v in res.violations:
            print(f"  - {v}", file=sys.stderr)
    return 0 if res.ok else 2
