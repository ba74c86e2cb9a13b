"""``brachyprep inspect PATIENT_DIR [--scene FILE] [--cull-table] [--json]``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from brachyprep.pipeline.engine.build import resolve_scene
from brachyprep.pipeline.inspection import inspect_patient


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "patient_dir", nargs="?", type=Path, help="folder with the DICOM files (default: the bundled sample)"
    )
    p.add_argument("--scene", type=Path, help="scene TOML (for ROI aliases and strictness)")
    p.add_argument(
        "--cull-table", action="store_true", help="also count the nodes left by culling at 3, 4 and 5 mm (thesis 3.1.3)"
    )


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v)


def run(args: argparse.Namespace) -> int:
    patient_dir = args.patient_dir
    if patient_dir is None:
        from brachyprep.samples.generate import sample_dir

        patient_dir = sample_dir()
    scene = resolve_scene(patient_dir, args.scene)
    report = inspect_patient(patient_dir, scene, (3.0, 4.0, 5.0) if args.cull_table else ())
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    img = report["image_series"]
    print(f"RTSTRUCT: {report['rtstruct']}")
    if img:
        print(
            f"images:   {img['modality']} {img['slices']} slices {img['columns']}x{img['rows']}, pixel "
            f"{img['pixel_spacing_mm'][0]:.4f} mm"
        )
    else:
        print("images:   none (RTSTRUCT only)")
    head = (
        f"{'ROI':<22}{'scene':<10}{'planes':>7}{'loops':>6}{'holes':>6}{'points':>7}"
        f"{'z min':>9}{'z max':>9}{'dz':>12} {'branch':<7}"
    )
    if args.cull_table:
        head += f"{'3mm':>6}{'4mm':>6}{'5mm':>6}"
    print(head)
    for name, r in report["rois"].items():
        if r["empty"]:
            print(f"{name[:21]:<22}{_fmt(r['scene_structure']):<10}  (empty)")
            continue
        if not r["planes"]:
            print(f"{name[:21]:<22}{_fmt(r['scene_structure']):<10}  ({r['markers']} marker points, no closed contour)")
            continue
        dz = (
            "-"
            if r["spacing_min"] is None
            else (
                f"{r['spacing_min']:.2f}" if r["uniform_spacing"] else f"{r['spacing_min']:.1f}-{r['spacing_max']:.1f}"
            )
        )
        line = (
            f"{name[:21]:<22}{_fmt(r['scene_structure']):<10}{r['planes']:>7}{r['loops']:>6}{r['holes']:>6}{r['points']:>7}"
            f"{r['z_min']:>9.2f}{r['z_max']:>9.2f}{dz:>12} {'yes' if r['branching'] else 'no':<7}"
        )
        if args.cull_table:
            c = r["cull_nodes"]
            line += f"{c['3 mm']:>6}{c['4 mm']:>6}{c['5 mm']:>6}"
        print(line)
    for r in report["rois"].values():
        for w in r["warnings"]:
            print(f"warning: {w}")
    for w in report["warnings"]:
        print(f"warning: {w}")
    return 0
