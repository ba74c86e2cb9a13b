"""``brachyprep build [PATIENT_DIR] [-o OUT] [--scene FILE] [--force] [--until STAGE] [--jobs N]
[--blas-threads N]``."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

from brachyprep.pipeline.engine.build import DEFAULT_OUT_ROOT, build, stage_module_names
from brachyprep.pipeline.engine.runner import RunnerHooks, StageRecord
from brachyprep.runtime.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "patient_dir",
        nargs="?",
        type=Path,
        help="folder with the DICOM image series and RTSTRUCT (default: the bundled sample)",
    )
    p.add_argument("-o", "--out", type=Path, help=f"output folder (default: ./{DEFAULT_OUT_ROOT}/<patient dir name>)")
    p.add_argument(
        "--scene", type=Path, help="scene TOML (default: PATIENT_DIR/scene.toml if present, else the defaults)"
    )
    p.add_argument("--force", action="store_true", help="ignore cached stage results")
    names = stage_module_names()
    p.add_argument(
        "--until",
        metavar="STAGE",
        choices=names,
        help=f"run only STAGE and the stages it needs; STAGE is one of {', '.join(names)}",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="independent stages run at once (default: the cores)",
    )
    p.add_argument(
        "--blas-threads",
        type=int,
        default=None,
        metavar="N",
        help="BLAS/OpenMP threads per stage (default 1: measured faster for these stages, even on an idle machine)",
    )
    p.add_argument("--cache-dir", type=Path, help="stage cache folder (default: OUT/.cache)")
    p.add_argument(
        "--record-patient-dir",
        action="store_true",
        help="write the patient folder's path into build.json (default: a keyed hash; folders are often named "
        "after the patient)",
    )


def _hooks(args: argparse.Namespace) -> tuple[RunnerHooks, object | None]:
    if args.quiet or args.json or not sys.stderr.isatty():
        return RunnerHooks(), None
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    progress = Progress(
        SpinnerColumn(), TextColumn("{task.description}", markup=False), TimeElapsedColumn(), transient=False
    )
    tasks: dict[str, int] = {}

    def start(name: str) -> None:
        tasks[name] = progress.add_task(f"{name}", total=1)

    def finish(rec: StageRecord) -> None:
        progress.update(tasks[rec.name], completed=1, description=f"{rec.name} [{rec.status}]")

    return RunnerHooks(on_start=start, on_finish=finish), progress


def run(args: argparse.Namespace) -> int:
    patient_dir = args.patient_dir
    if patient_dir is None:
        from brachyprep.samples.generate import sample_dir

        patient_dir = sample_dir()
    for opt in ("jobs", "blas_threads"):
        value = getattr(args, opt)
        if value is not None and value < 1:
            raise ConfigError(
                f"--{opt.replace('_', '-')} must be >= 1 (got {value})", hint="leave it out for the default"
            )
    hooks, progress = _hooks(args)
    with progress if progress is not None else contextlib.nullcontext():  # type: ignore[attr-defined]
        result = build(
            patient_dir,
            scene_file=args.scene,
            outdir=args.out,
            cache_dir=args.cache_dir,
            force=args.force,
            until=args.until,
            jobs=args.jobs,
            blas_threads=args.blas_threads,
            hooks=hooks,
            record_patient_dir=args.record_patient_dir,
        )
    if args.json:
        record = json.loads(result.build_json.read_text())
        print(
            json.dumps(
                {
                    "status": record["status"],
                    "outdir": str(result.outdir),
                    "build_json": str(result.build_json),
                    "stages": {
                        n: {"status": r.status, "seconds": round(r.seconds, 4)} for n, r in result.records.items()
                    },
                    "warnings": result.warnings,
                },
                indent=1,
            )
        )
    elif not args.quiet and progress is None:  # the progress display already listed the stages
        for name, rec in result.records.items():
            print(
                f"{name:<9} {rec.status:<7} {rec.seconds:8.3f} s"
                + (f"  ({len(rec.warnings)} warnings)" if rec.warnings else "")
            )
    if not args.quiet and not args.json:
        print(f"wrote {result.build_json}")
    return 0
