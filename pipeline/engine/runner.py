"""The DAG runner: ordering, I/O, caching, timing, logging and ``build.json``.

Stages never touch the file system; this module does, for them:

* the source node ``patient`` is the patient directory: its file manifest
  (relative path, size, SHA-256) keys the cache, and the files are parsed only
  when a stage that reads them has to run;
* each stage's cache key is the SHA-256 of (stage name, version, its code hash
  (:func:`~brachyprep.pipeline.engine.dag.code_hash`: the source of every brachyprep
  module it imports, transitively, the installed brachyprep version and the versions
  of the third-party packages those modules import), its configuration object, the
  content hashes of its inputs), so changing one material's Young's modulus re-runs
  only the stages whose configuration contains materials, and their descendants;
* artifacts are stored in an :class:`~brachyprep.pipeline.engine.cache.ArtifactStore`,
  their numpy arrays read-only (:func:`~brachyprep.pipeline.engine.cache.freeze`);
* stage outputs (files) and ``build.json`` are written atomically.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import hashlib
import json
import logging
import platform
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

from brachyprep.pipeline.engine import dag
from brachyprep.pipeline.engine.cache import ArtifactStore
from brachyprep.pipeline.engine.fsutil import (
    FS_ERRNOS,
    FolderLock,
    atomic_write_bytes,
    atomic_write_text,
    ensure_writable,
    finite,
    output_error,
    remove_stale_temporaries,
)
from brachyprep.pipeline.engine.privacy import redact
from brachyprep.pipeline.engine.scene import Scene, canonical_json
from brachyprep.pipeline.engine.threads import ThreadPlan, plan
from brachyprep.runtime.errors import BrachyprepError, ConfigError, InternalError
from brachyprep.runtime.version import package_version

__all__ = ["BuildResult", "StageRecord", "run_build", "BUILD_JSON", "RunnerHooks", "package_versions"]

log = logging.getLogger(__name__)

#: Name of the build record written to the output folder.
BUILD_JSON = "build.json"
#: Default cache folder inside the output folder.
CACHE_DIR_NAME = ".cache"

_VERSIONED_PACKAGES = (
    "brachyprep",
    "numpy",
    "scipy",
    "h5py",
    "pydicom",
    "gmsh",
    "meshio",
    "trimesh",
    "manifold3d",
    "mmgpy",
    "pyvista",
    "vtk",
    "jsonschema",
    "shapely",
)


class Source(Protocol):
    """What the runner needs of the patient source (see :mod:`brachyprep.pipeline.adapters.dicomio`)."""

    def manifest(self) -> list[dict[str, Any]]: ...
    def load(self) -> Any: ...


@dataclass
class StageRecord:
    name: str
    status: str = "pending"  # ran | cached | failed | not-run
    key: str = ""
    digest: str = ""
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    outputs: list[str] = field(default_factory=list)
    #: another build sharing the cache was making this entry when this one needed it, and was waited for
    waited: bool = False
    #: the process's peak resident memory while the stage ran (MiB; Linux, stages run one at a time),
    #: else None
    peak_rss_mb: float | None = None


@dataclass
class BuildResult:
    outdir: Path
    records: dict[str, StageRecord]
    artifacts: dict[str, Any]
    build_json: Path

    @property
    def ran(self) -> list[str]:
        return [n for n, r in self.records.items() if r.status == "ran"]

    @property
    def cached(self) -> list[str]:
        return [n for n, r in self.records.items() if r.status == "cached"]

    @property
    def warnings(self) -> list[str]:
        return [f"{n}: {w}" for n, r in self.records.items() for w in r.warnings]


@dataclass
class RunnerHooks:
    """Callbacks for progress display (all optional)."""

    on_start: Callable[[str], None] = lambda name: None
    on_finish: Callable[[StageRecord], None] = lambda rec: None


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _VERSIONED_PACKAGES:
        if name == "brachyprep":
            out[name] = package_version()
            continue
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _config_payload(cfg: Any) -> Any:
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {"type": type(cfg).__name__, **dataclasses.asdict(cfg)}
    return cfg


def stage_key(stage: dag.Stage, cfg: Any, input_digests: list[str]) -> str:
    payload = {
        "stage": stage.name,
        "version": stage.version,
        "code": stage.code_hash,
        "config": _config_payload(cfg),
        "inputs": input_digests,
    }
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def manifest_digest(manifest: list[dict[str, Any]]) -> str:
    """The source node's content hash: SHA-256 of the input files' manifest (``extract``'s cache key holds it)."""
    return hashlib.sha256(canonical_json(manifest).encode()).hexdigest()


def _wants_scene(outputs) -> bool:
    """A stage's ``outputs`` may take the scene as a second argument, to identify the files it writes
    (the quality report's scene SHA-256) without making its cached value depend on the whole scene."""
    import inspect

    return len(inspect.signature(outputs).parameters) >= 2


@dataclass(frozen=True)
class BuildContext:
    """What a sink stage gets besides its inputs: where to write and how the build went so far.

    stages : records (status, seconds, key, digest, ...) of the stage's ancestors.
    manifest : the input files' [{path, size, sha256}].
    """

    outdir: Path
    key: str
    scene: Scene
    manifest: list
    stages: dict
    versions: dict


def run_build(
    source: Source,
    scene: Scene,
    outdir: Path,
    *,
    cache_dir: Path | None = None,
    force: bool = False,
    until: str | None = None,
    jobs: int | None = 1,
    hooks: RunnerHooks | None = None,
    stages: dict[str, dag.Stage] | None = None,
    extra_record: dict[str, Any] | None = None,
    redact_paths: dict[str, str] | None = None,
    blas_threads: int | None = None,
) -> BuildResult:
    """Run the registered stages (or those needed for ``until``) and write ``build.json``.

    Parameters
    ----------
    source : the patient source (manifest + lazy loader).
    scene : the validated scene.
    outdir : output folder (created); holds stage outputs, ``build.json`` and by
        default the cache (``.cache/``).
    force : ignore cache hits (entries are still rewritten).
    until : run only this stage and its ancestors.
    jobs : stages allowed to run at once (independent branches such as kinv/tag); None: the cores.
    blas_threads : BLAS/OpenMP threads per stage; None: one (:mod:`~brachyprep.pipeline.engine.threads`,
        which says why).
    redact_paths : strings replaced in ``build.json`` (the patient folder's path -> a token); UIDs in
        it are always hashed (:func:`~brachyprep.pipeline.engine.privacy.redact`).
    """
    outdir = ensure_writable(Path(outdir), "build output")
    with FolderLock(outdir):  # one build per output folder at a time; a second one is refused
        threads = plan(jobs, blas_threads)
        with threads.limits():
            return _run_build(
                source, scene, outdir, cache_dir, force, until, threads, hooks, stages, extra_record, redact_paths
            )


def _run_build(
    source: Source,
    scene: Scene,
    outdir: Path,
    cache_dir: Path | None,
    force: bool,
    until: str | None,
    threads: ThreadPlan,
    hooks: RunnerHooks | None,
    stages: dict[str, dag.Stage] | None,
    extra_record: dict[str, Any] | None,
    redact_paths: dict[str, str] | None,
) -> BuildResult:
    stages = dag.STAGES if stages is None else stages
    hooks = hooks or RunnerHooks()
    jobs = threads.jobs
    if jobs > 1:
        _reset_peak_rss()  # the build's peak is measured from here
    store = ArtifactStore(
        ensure_writable(
            Path(cache_dir) if cache_dir is not None else outdir / CACHE_DIR_NAME, "stage cache", create=False
        )
    )
    remove_stale_temporaries(outdir, ".*.part")  # atomic writes a killed build left (we hold the lock)

    order = dag.stage_order(stages)
    if until is not None:
        if until not in stages:
            raise ConfigError(f"--until {until}: no such stage; stages: {', '.join(order)}")
        wanted = dag.ancestors(until, stages) | {until}
        order = [n for n in order if n in wanted]

    t_build = time.perf_counter()
    manifest = source.manifest()
    source_digest = manifest_digest(manifest)
    records = {n: StageRecord(n) for n in order}
    artifacts: dict[str, Any] = {}
    digests: dict[str, str] = {dag.SOURCE: source_digest}
    lock = threading.Lock()
    loaded_source: list[Any] = []

    def get_source() -> Any:
        with lock:
            if not loaded_source:
                t0 = time.perf_counter()
                loaded_source.append(source.load())
                log.info("read patient files in %.2f s", time.perf_counter() - t0)
            return loaded_source[0]

    def make(name: str, stage: dag.Stage, rec: StageRecord, cfg: Any) -> Any:
        """Run the stage on its inputs and store its result (its lock held)."""
        args = [get_source() if d == dag.SOURCE else artifacts[d] for d in stage.inputs]
        kwargs = {}
        if stage.sink:
            before = dag.ancestors(name, stages)
            with lock:
                done = {n: dataclasses.asdict(r) for n, r in records.items() if n in before}
            kwargs["ctx"] = BuildContext(
                outdir=outdir, key=rec.key, scene=scene, manifest=manifest, stages=done, versions=package_versions()
            )
        try:
            value = stage.func(*args, cfg, **kwargs)
        except BrachyprepError:
            rec.status = "failed"
            raise
        except Exception as exc:  # a bug, not bad input, unless the disk or the folder failed
            rec.status = "failed"
            if isinstance(exc, OSError) and exc.errno in FS_ERRNOS:
                raise output_error(exc, exc.filename or outdir, f"'{name}' stage's output") from None
            raise InternalError(f"stage '{name}' failed: {type(exc).__name__}: {exc}") from exc
        saved = store.save(name, rec.key, value)
        rec.digest, rec.status = saved.digest, "ran"
        return value

    def run_one(name: str) -> None:
        stage = stages[name]
        rec = records[name]
        hooks.on_start(name)
        measure = jobs <= 1 and _reset_peak_rss()
        t0 = time.perf_counter()
        cfg = stage.configure(scene)
        rec.key = stage_key(stage, cfg, [digests[d] for d in stage.inputs])
        hit = None if force else _usable(store.load(name, rec.key), stage, outdir)
        with contextlib.ExitStack() as held:
            if hit is None:
                # another build sharing the cache may be making this very entry: wait for it and reuse it
                rec.waited = held.enter_context(store.claim(name, rec.key))
                if rec.waited and not force:
                    hit = _usable(store.load(name, rec.key), stage, outdir)
            if hit is not None:
                value, rec.digest, rec.status = hit.value, hit.digest, "cached"
            else:
                value = make(name, stage, rec, cfg)
        rec.warnings = list(getattr(value, "warnings", ()) or ())
        summarise = getattr(value, "summary", None)
        rec.summary = summarise() if callable(summarise) else {}
        if stage.outputs is not None:
            files = stage.outputs(value, scene) if _wants_scene(stage.outputs) else stage.outputs(value)
            for fname, data in files.items():
                try:
                    atomic_write_bytes(outdir / fname, data)
                except OSError as exc:
                    raise output_error(exc, outdir, fname) from None
                rec.outputs.append(fname)
        rec.seconds = time.perf_counter() - t0
        if measure:
            rec.peak_rss_mb = _peak_rss_mb()
        with lock:
            artifacts[name] = value
            digests[name] = rec.digest
        if rec.status == "ran":  # said once, when the stage made them; a cached rebuild only counts them
            for w in rec.warnings:
                log.warning("%s: %s", name, w)
        elif rec.warnings:
            log.info("%s: %d warning(s) from the cached result (listed in %s)", name, len(rec.warnings), BUILD_JSON)
        log.info("stage %-8s %-6s %.3f s", name, rec.status, rec.seconds)
        hooks.on_finish(rec)

    error: BaseException | None = None
    try:
        _schedule(order, stages, run_one, max(1, int(jobs)))
    except BaseException as exc:
        error = exc

    for rec in records.values():
        if rec.status == "pending":
            rec.status = "not-run"
    interrupted = isinstance(error, KeyboardInterrupt)
    record = {
        "brachyprep_build": 1,
        "status": "ok" if error is None else "interrupted" if interrupted else "failed",
        "error": None if error is None else (str(error) or "interrupted") if interrupted else str(error),
        "scene": {"source": scene.source, "sha256": scene.digest, "config": scene.data},
        "inputs": {"files": manifest, "sha256": source_digest},
        "versions": package_versions(),
        "machine": {"platform": platform.platform(), "processor": platform.machine()},
        "options": {"force": force, "until": until, "jobs": jobs},
        "threads": threads.record(),
        # the build's peak; with one job also each stage's (stages running together share one process)
        "peak_rss_mb": max((r.peak_rss_mb or 0.0 for r in records.values()), default=None)
        if jobs <= 1
        else _peak_rss_mb(),
        "seconds": round(time.perf_counter() - t_build, 4),
        "stages": {n: dataclasses.asdict(r) for n, r in records.items()},
        "cache_hits": [n for n, r in records.items() if r.status == "cached"],
        "warnings": [f"{n}: {w}" for n, r in records.items() for w in r.warnings],
        **(extra_record or {}),
    }
    text = json.dumps(finite(record), indent=1, sort_keys=False, default=str, allow_nan=False)
    paths = {json.dumps(k)[1:-1]: json.dumps(v)[1:-1] for k, v in (redact_paths or {}).items()}
    try:
        path = atomic_write_text(outdir / BUILD_JSON, redact(text, paths) + "\n")
    except OSError as exc:  # a full disk: at least leave no earlier record claiming success
        with contextlib.suppress(OSError):
            (outdir / BUILD_JSON).unlink()
        log.error("cannot write %s (%s); removed the earlier one", outdir / BUILD_JSON, exc.strerror or exc)
        if error is None:
            raise output_error(exc, outdir, BUILD_JSON) from None
        path = outdir / BUILD_JSON
    if error is not None:
        if isinstance(error, BrachyprepError):
            error.build_json = path  # the failed build's record, for the CLI's --json error object
        raise error
    return BuildResult(outdir=outdir, records=records, artifacts=artifacts, build_json=path)


def _usable(hit: Any, stage: dag.Stage, outdir: Path) -> Any:
    """A cache hit, unless it is a sink's whose file is gone or changed (then it is written again)."""
    if hit is not None and stage.sink and not (stage.intact and stage.intact(hit.value, outdir)):
        return None
    return hit


def _reset_peak_rss() -> bool:
    """Reset the process's peak-RSS mark (Linux /proc/self/clear_refs "5"); False where unsupported."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float | None:
    """Peak resident memory since the last reset (VmHWM), MiB."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return None


def _schedule(order: list[str], stages: dict[str, dag.Stage], run_one: Callable[[str], None], jobs: int) -> None:
    """Run stages respecting dependencies, up to ``jobs`` at once; stop at the first error."""
    if jobs == 1:
        for name in order:
            run_one(name)
        return
    deps = {n: {d for d in stages[n].inputs if d != dag.SOURCE and d in order} for n in order}
    done: set[str] = set()
    running: dict[cf.Future, str] = {}
    with cf.ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="stage") as pool:
        pending = list(order)
        while pending or running:
            ready = [n for n in pending if deps[n] <= done]
            if not running and ready and stages[ready[0]].sink:
                # a sink (the bundle writer) runs alone, in the main thread: a signal then interrupts its
                # write (Python delivers signals to the main thread only) instead of waiting for it
                pending.remove(ready[0])
                run_one(ready[0])
                done.add(ready[0])
                continue
            for name in ready[: max(0, jobs - len(running))]:
                pending.remove(name)
                running[pool.submit(run_one, name)] = name
            if not running:
                continue
            finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in finished:
                name = running.pop(fut)
                exc = fut.exception()
                if exc is not None:
                    for other in running:
                        other.cancel()
                    raise exc
                done.add(name)
