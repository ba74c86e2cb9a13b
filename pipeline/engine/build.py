"""The build entry point used by the CLI and by library users.

``build(patient_dir, ...)`` resolves the inputs (patient dir, scene file, output
folder), imports the stage modules (which registers them) and runs the DAG.
"""

from __future__ import annotations

import importlib
import logging
import pkgutil
from pathlib import Path

from brachyprep.pipeline.adapters.dicomio import PatientDir
from brachyprep.pipeline.engine import dag
from brachyprep.pipeline.engine.privacy import PATIENT_DIR_TOKEN, site_hmac
from brachyprep.pipeline.engine.runner import BuildResult, RunnerHooks, run_build
from brachyprep.pipeline.engine.scene import SCENE_FILE_NAME, Scene, load_scene, scene_from_mapping

__all__ = ["build", "load_stages", "stage_module_names", "resolve_scene", "default_outdir", "DEFAULT_OUT_ROOT"]

log = logging.getLogger(__name__)

#: Default output root (relative to the current directory): OUT = ./brachyprep-out/<patient dir name>.
DEFAULT_OUT_ROOT = Path("brachyprep-out")


def stage_module_names() -> list[str]:
    """The modules of :mod:`brachyprep.pipeline.stages`, sorted, without importing them.  Each stage
    lives in the module of its name (a test keeps it so), so these are also the stage names."""
    from brachyprep.pipeline import stages

    return sorted(info.name for info in pkgutil.iter_modules(stages.__path__))


def load_stages() -> dict[str, dag.Stage]:
    """Import every module of :mod:`brachyprep.pipeline.stages` (each registers its stage); return the
    registry.  The graph is what the modules' ``register_stage(inputs=...)`` say, nothing else."""
    for name in stage_module_names():
        importlib.import_module(f"brachyprep.pipeline.stages.{name}")
    return dag.STAGES


def resolve_scene(patient_dir: Path, scene_file: Path | None, overrides: dict | None = None) -> Scene:
    """``--scene FILE`` if given, else ``PATIENT_DIR/scene.toml`` if present, else the defaults;
    ``overrides`` (a nested mapping, e.g. ``{"cull": {"threshold": 3.0}}``) are merged on top."""
    path = Path(scene_file) if scene_file is not None else Path(patient_dir) / SCENE_FILE_NAME
    if scene_file is None and not path.is_file():
        path = None
    if not overrides:
        return load_scene(path)
    import sys

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    raw = tomllib.loads(path.read_text(encoding="utf-8")) if path is not None else {}
    return scene_from_mapping(_merge(raw, overrides), source=f"{path or '<defaults>'} + overrides")


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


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
    jobs: int | None = 1,
    hooks: RunnerHooks | None = None,
    scene_overrides: dict | None = None,
    record_patient_dir: bool = False,
    blas_threads: int | None = None,
) -> BuildResult:
    """Build the simulation bundle for one patient directory (see README).

    ``build.json`` records the patient folder as ``patient_dir_hash`` (keyed like the bundle's
    study_hash) and writes ``<PATIENT_DIR>`` wherever its path would appear, unless
    ``record_patient_dir`` (then ``patient_dir`` holds the path as given).
    ``jobs`` : stages at once (None: the free cores; the CLI's default); ``blas_threads`` : BLAS threads
    per stage (None: one; :mod:`brachyprep.pipeline.engine.threads`).
    """
    source = PatientDir(Path(patient_dir))
    scene = resolve_scene(source.root, scene_file, scene_overrides)
    stages = load_stages()
    out = Path(outdir) if outdir is not None else default_outdir(source.root)
    return run_build(
        source,
        scene,
        out,
        cache_dir=cache_dir,
        force=force,
        until=until,
        jobs=jobs,
        blas_threads=blas_threads,
        hooks=hooks,
        stages=stages,
        extra_record=_patient_record(source.root, record_patient_dir),
        redact_paths={} if record_patient_dir else _patient_paths(source.root),
    )


def _patient_record(root: Path, record_path: bool) -> dict:
    if record_path:
        return {"patient_dir": str(root)}
    digest, mode = site_hmac(str(Path(root).resolve()).encode())
    return {"patient_dir_hash": digest, "patient_dir_hash_salt": mode}


def _patient_paths(root: Path) -> dict[str, str]:
    """The spellings of the patient folder that may appear in messages -> the token."""
    return {str(root): PATIENT_DIR_TOKEN, str(Path(root).resolve()): PATIENT_DIR_TOKEN}
