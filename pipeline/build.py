"""The build entry point used by the CLI and by library users.

``build(patient_dir, ...)`` resolves the inputs (patient dir, scene file, output
folder), imports the stage modules (which registers them) and runs the DAG.
"""

from __future__ import annotations

import importlib
import logging
from pathlib import Path

from brachyprep.pipeline import dag
from brachyprep.pipeline.dicomio import PatientDir
from brachyprep.pipeline.runner import BuildResult, RunnerHooks, run_build
from brachyprep.pipeline.scene import SCENE_FILE_NAME, Scene, load_scene

__all__ = ["build", "load_stages", "resolve_scene", "default_outdir", "STAGE_MODULES", "DEFAULT_OUT_ROOT"]

log = logging.getLogger(__name__)

#: Modules whose import registers the implemented stages, in DAG order.
STAGE_MODULES = ("brachyprep.pipeline.extract", "brachyprep.pipeline.cull", "brachyprep.pipeline.tile", "brachyprep.pipeline.mesh", "brachyprep.pipeline.renumber", "brachyprep.pipeline.report", "brachyprep.pipeline.kinv", "brachyprep.pipeline.tag", "brachyprep.pipeline.bundle")

#: Default output root (relative to the current directory): OUT = ./brachyprep-out/<patient dir name>.
DEFAULT_OUT_ROOT = Path("brachyprep-out")


def load_stages() -> dict[str, dag.Stage]:
    """Import every stage module; return the registry."""
    for name in STAGE_MODULES:
        importlib.import_module(name)
    return dag.STAGES


def resolve_scene(patient_dir: Path, scene_file: Path | None) -> Scene:
    """``--scene FILE`` if given, else ``PATIENT_DIR/scene.toml`` if present, else the defaults."""
    if scene_file is not None:
        return load_scene(Path(scene_file))
    candidate = Path(patient_dir) / SCENE_FILE_NAME
    return load_scene(candidate if candidate.is_file() else None)


def default_outdir(patient_dir: Path) -> Path:
    return DEFAULT_OUT_ROOT / Path(patient_dir).resolve().name


def build(
    patient_dir: Path,
    *,
    scene_file: Path | None = None,
    outdir: Path | None = None,
    cache_dir: Path | None = None,
    force: bool = False,
    until: str | None = None,
    jobs: int = 1,
    hooks: RunnerHooks | None = None,
) -> BuildResult:
    """Build the simulation bundle for one patient directory (see README)."""
    source = PatientDir(Path(patient_dir))
    scene = resolve_scene(source.root, scene_file)
    stages = load_stages()
    out = Path(outdir) if outdir is not None else default_outdir(source.root)
    return run_build(
        source, scene, out, cache_dir=cache_dir, force=force, until=until, jobs=jobs, hooks=hooks, stages=stages,
        extra_record={"patient_dir": str(source.root)},
    )
