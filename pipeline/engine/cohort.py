"""Cohort builds: many patient folders, each built exactly as ``brachyprep build`` builds one, by the workers
of a Dask cluster (:mod:`distributed`) or a local process pool, into one output folder with one shared stage
cache and one summary (``cohort.json``, ``cohort.html``).

**One task per patient.**  A stage's cache key holds the content hashes of its inputs, which exist only
once the stages before it have run, so a per-stage task graph cannot be keyed before the build; and a
per-stage graph would ship every artifact between workers (the sample's cache entries are 20 MiB, a CT
patient's 230 MiB) where a patient's build keeps them in one process.  What per-stage keys would share,
the stage cache already shares: every worker reads and writes the same cache, and a worker that needs an
entry another worker is making waits for it and reuses it
(:meth:`~brachyprep.pipeline.engine.cache.ArtifactStore.claim`; measured in
``benchmarks/results_cohort.md``).  Within a patient the independent stages still run at once (each
worker gets ``cores // workers`` jobs and one BLAS thread a stage, so workers x threads <= cores).

**Failures stay local.**  A patient whose input is bad (an exit-2 error of ``brachyprep build``) is
recorded with its one-line error and the cohort goes on; an internal error is retried once, then
recorded; a patient whose worker died (killed, out of memory) is rescheduled (Dask: up to
``distributed.scheduler.allowed-failures`` deaths, then recorded as ``lost``; the process pool: once).

**No patient identity in the summary.**  The patient's label is its folder's name (the user's label; with
``anonymise`` a keyed hash of its path, as ``build.json``'s ``patient_dir_hash``, which also names its
output folder); error lines have the patient folder's path replaced by ``<PATIENT_DIR>`` and UIDs hashed.

This module imports nothing heavy at import time: a worker imports the pipeline when it first builds.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import html
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from brachyprep.pipeline.engine.fsutil import FolderLock, atomic_write_text, ensure_writable, finite
from brachyprep.pipeline.engine.privacy import PATIENT_DIR_TOKEN, redact, site_hmac
from brachyprep.pipeline.engine.threads import available_cores
from brachyprep.runtime.errors import BrachyprepError, ConfigError, Interrupted, OutputError
from brachyprep.runtime.version import package_version

__all__ = [
    "COHORT_JSON",
    "COHORT_HTML",
    "PatientJob",
    "CohortResult",
    "Progress",
    "discover",
    "run_patient",
    "run_cohort",
    "up_to_date",
    "STATUSES",
]

log = logging.getLogger(__name__)

COHORT_JSON = "cohort.json"
COHORT_HTML = "cohort.html"
#: the shared cache's folder in OUT unless ``cache_dir`` says otherwise
COHORT_CACHE = ".cache"
#: a patient's status in the summary, failures first (the summary's order)
STATUSES = ("lost", "error", "failed", "not-run", "built", "resumed")
#: the statuses of a patient whose bundle is there and valid
GOOD = ("built", "resumed")
#: times an internal error is retried before it is recorded
INTERNAL_RETRIES = 1
#: times the process pool reschedules a patient whose worker died (Dask: its allowed-failures setting)
POOL_RESCHEDULES = 1
#: hex digits of a label made by ``anonymise``
ANON_DIGITS = 12
#: seconds to wait for a Dask scheduler at an address to answer
SCHEDULER_CONNECT_S = 20
#: seconds to wait for the workers asked for (--workers) to join a scheduler at an address
WORKERS_JOIN_S = 600
#: seconds between progress updates while patients build
PROGRESS_EVERY_S = 1.0

#: one build at a time per worker process: gmsh keeps process-wide state (a worker with several threads
#: builds its patients one after another)
_BUILD_LOCK = threading.Lock()


@dataclass(frozen=True)
class PatientJob:
    """One patient's build, as a worker receives it (plain strings: it travels to other machines).

    patient_dir, outdir, cache_dir : absolute paths, the same on every worker (a shared file system).
    jobs : stages at once in this patient's build; None: the worker's cores over the workers on its host.
    host_workers : host -> workers there (Dask), for ``jobs`` None.
    """

    label: str
    patient_dir: str
    outdir: str
    cache_dir: str
    scene_file: str | None = None
    jobs: int | None = None
    blas_threads: int | None = None
    force: bool = False
    resume: bool = False
    anonymise: bool = False
    host_workers: dict[str, int] = field(default_factory=dict)
    attempt: int = 1
    #: the pipeline's log level on the worker (its warnings are in build.json)
    log_level: int = logging.ERROR


@dataclass
class Progress:
    total: int
    done: int = 0
    failed: int = 0
    running: int = 0
    seconds: float = 0.0

    @property
    def eta_s(self) -> float | None:
        """Seconds to go at the rate so far (None before the first patient is done)."""
        if self.done == 0:
            return None
        return self.seconds / self.done * (self.total - self.done)


@dataclass
class CohortResult:
    out: Path
    rows: list[dict]
    cohort_json: Path
    cohort_html: Path
    record: dict

    def count(self, *statuses: str) -> int:
        return sum(r["status"] in statuses for r in self.rows)

    @property
    def exit_code(self) -> int:
        """0: every patient built (or was up to date); 1: an internal error or a lost worker; else 2."""
        if self.count("error", "lost"):
            return 1
        return 0 if self.count(*GOOD) == len(self.rows) else 2


# ---------------------------------------------------------------------------------------------------- inputs


def discover(source: Path, out: Path | None = None) -> list[Path]:
    """The patient folders: each immediate, non-hidden subfolder of ``source`` (sorted by name), or, if
    ``source`` is a file, one path per line (blank lines and ``#`` comments skipped; relative paths are
    relative to the file).  ``out`` (the cohort's output folder) is left out if it lies in ``source``."""
    source = Path(source)
    if source.is_dir():
        skip = Path(out).resolve() if out is not None else None
        dirs = sorted(p for p in source.iterdir() if p.is_dir() and not p.name.startswith(".") and p.resolve() != skip)
        if not dirs:
            raise ConfigError(
                f"{source}: no patient folders in it",
                hint="give a folder with one subfolder per patient, or a list file",
            )
        return dirs
    if source.is_file():
        dirs = []
        try:
            text = source.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(
                f"{source}: cannot read the patient list ({exc})", hint="one folder per line, UTF-8"
            ) from None
        for line in text.splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                p = Path(line).expanduser()
                dirs.append(p if p.is_absolute() else source.parent / p)
        if not dirs:
            raise ConfigError(f"{source}: the patient list names no folder", hint="one folder per line")
        return dirs
    raise ConfigError(f"{source}: no such folder or list file", hint="give a folder of patient folders, or a list file")


def labels(dirs: list[Path], anonymise: bool) -> list[str]:
    """Each patient's label: its folder's name, or with ``anonymise`` ``p`` + a keyed hash of its path.
    Two folders of one name are refused (their outputs would share a folder)."""
    if anonymise:
        return ["p" + site_hmac(str(d.resolve()).encode())[0][:ANON_DIGITS] for d in dirs]
    seen: dict[str, Path] = {}
    for d in dirs:
        n = d.name
        if n in seen:
            if seen[n].resolve() == d.resolve():
                raise ConfigError(f"the patient list names '{n}' twice", hint="list each folder once")
            raise ConfigError(
                f"two patient folders are named '{n}' ({seen[n]} and {d}): their outputs would share OUT/{n}",
                hint="rename one, or use --anonymise (labels from each folder's path)",
            )
        seen[n] = d
    return list(seen)


# ---------------------------------------------------------------------------------------------- the worker


def run_patient(job: PatientJob) -> dict:
    """Build one patient (on a worker) and return its summary row; a patient's own failure is a row, never
    an exception (a Dask worker's death is the scheduler's to handle)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"label": job.label, "attempts": job.attempt, "host": _host(), "worker": _worker()}
    with _BUILD_LOCK, _worker_logs(job.log_level):
        try:
            if job.resume and not job.force and up_to_date(job):
                row.update(summarise(Path(job.outdir)), status="resumed")
            else:
                _build(job)
                row.update(summarise(Path(job.outdir)), status="built")
        except BrachyprepError as exc:
            row.update(
                _failed_row(job), status="failed" if exc.exit_code == 2 else "error", error=_error_line(exc, job)
            )
        except Exception as exc:  # noqa: BLE001 - a bug in brachyprep: recorded (and retried), not the cohort's end
            row.update(
                _failed_row(job),
                status="error",
                error=_error_line(f"internal error: {type(exc).__name__}: {exc}", job),
            )
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


@contextlib.contextmanager
def _worker_logs(level: int) -> Iterator[None]:
    """A build's warnings are in its build.json (and the cohort's summary counts them): on a worker the
    pipeline logs at ``level`` only, through the worker's own handlers."""
    logger = logging.getLogger("brachyprep")
    old = logger.level
    logger.setLevel(level)
    try:
        yield
    finally:
        logger.setLevel(old)


def _build(job: PatientJob) -> None:
    from brachyprep.pipeline.engine.build import build

    build(
        Path(job.patient_dir),
        scene_file=Path(job.scene_file) if job.scene_file else None,
        outdir=Path(job.outdir),
        cache_dir=Path(job.cache_dir),
        force=job.force,
        jobs=_jobs(job),
        blas_threads=job.blas_threads,
    )


def _dask_address() -> str | None:
    """The address of the Dask worker running this task ("tcp://host:port"), or None outside Dask."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return None


def _host() -> str:
    """The worker's host as the Dask scheduler names it (its address's host), else this machine's name."""
    address = _dask_address()
    if address is None:
        import platform

        return platform.node()
    return address.split("://", 1)[-1].rsplit(":", 1)[0]


def _worker() -> str:
    """The Dask worker's address, else this process's id (the benchmark's peak memory per worker)."""
    return _dask_address() or f"pid {os.getpid()}"


def _jobs(job: PatientJob) -> int:
    if job.jobs is not None:
        return job.jobs
    return max(1, available_cores() // max(1, job.host_workers.get(_host(), 1)))


def _error_line(exc: BaseException | str, job: PatientJob) -> str:
    """The error as one line, with the patient folder's path (and, anonymised, its name) replaced."""
    text = " ".join(str(exc).split())
    root = Path(job.patient_dir)
    paths = {str(root): PATIENT_DIR_TOKEN, str(root.resolve()): PATIENT_DIR_TOKEN}
    text = redact(text, paths)
    if job.anonymise and root.name:
        text = text.replace(root.name, job.label)
    return text


def _failed_row(job: PatientJob) -> dict:
    """What a failed build's record says (its stage times and peak), when it got as far as writing one."""
    try:
        return {k: v for k, v in summarise(Path(job.outdir)).items() if k in ("stages", "peak_rss_mb", "build_seconds")}
    except (OSError, ValueError, KeyError):
        return {}


def up_to_date(job: PatientJob) -> bool:
    """Whether OUT/<patient> holds a complete build of this patient for the current scene and brachyprep:
    ``build.json`` says ok for the whole DAG; the input files' hashes, the scene's and every stage's cache
    key (recomputed from the recorded digests, this code and these package versions) are what a build now
    would use; every output file is there; and the bundle is valid, checksums included, and is the one the
    record's bundle stage wrote.  A build would then be all cache hits; without a cache it would redo
    everything, which ``--resume`` spares."""
    from brachyprep.pipeline.adapters.dicomio import PatientDir
    from brachyprep.pipeline.engine import dag
    from brachyprep.pipeline.engine.build import load_stages, resolve_scene
    from brachyprep.pipeline.engine.runner import BUILD_JSON, manifest_digest, stage_key
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, validate

    out = Path(job.outdir)
    try:
        rec = json.loads((out / BUILD_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if rec.get("status") != "ok" or rec.get("options", {}).get("until") is not None:
        return False
    if rec.get("versions", {}).get("brachyprep") != package_version():
        return False
    try:
        source = PatientDir(Path(job.patient_dir))
        scene = resolve_scene(source.root, Path(job.scene_file) if job.scene_file else None)
        manifest = source.manifest()
    except BrachyprepError:
        return False
    if rec.get("scene", {}).get("sha256") != scene.digest:
        return False
    source_digest = manifest_digest(manifest)
    if rec.get("inputs", {}).get("sha256") != source_digest:
        return False
    stages = load_stages()
    digests = {dag.SOURCE: source_digest}
    recorded = rec.get("stages", {})
    for name in dag.stage_order(stages):
        r = recorded.get(name)
        if not r or r.get("status") not in ("ran", "cached"):
            return False
        stage = stages[name]
        if stage_key(stage, stage.configure(scene), [digests[d] for d in stage.inputs]) != r.get("key"):
            return False
        digests[name] = r.get("digest", "")
        if not all((out / f).is_file() for f in r.get("outputs", ())):
            return False
    bundle = out / BUNDLE_FILE_NAME
    if not bundle.is_file() or not validate(bundle, checksums=True).ok:
        return False
    import h5py

    with h5py.File(bundle, "r") as f:
        return str(f.attrs.get("build_key", "")) == recorded["bundle"].get("key")


# --------------------------------------------------------------------------------------------- the summary


def summarise(outdir: Path) -> dict:
    """One patient's row from its build output (``build.json``, ``quality.json``, the bundle): nodes,
    quality, Hausdorff to the contours, K^-1 residual, bundle size and content hash, stage times, peak
    memory.  Values a failed build did not get to are absent."""
    from brachyprep.pipeline.engine.runner import BUILD_JSON

    rec = json.loads((outdir / BUILD_JSON).read_text(encoding="utf-8"))
    st = rec.get("stages", {})
    row: dict[str, Any] = {
        "build_seconds": rec.get("seconds"),
        "peak_rss_mb": _round(rec.get("peak_rss_mb"), 1),
        "stages": {n: round(r.get("seconds", 0.0), 3) for n, r in st.items() if r.get("status") in ("ran", "cached")},
        "cached": sorted(n for n, r in st.items() if r.get("status") == "cached"),
        "warnings": len(rec.get("warnings", ())),
    }
    mesh = st.get("mesh", {}).get("summary", {})
    if mesh:
        row["nodes"], row["tets"] = mesh.get("nodes"), mesh.get("tets")
    report = st.get("report", {}).get("summary", {})
    for k in ("dihedral_min_deg", "dihedral_max_deg", "aspect_ratio_max"):
        if k in report:
            row[k] = _round(report[k], 3)
    try:
        checks = json.loads((outdir / "quality.json").read_text(encoding="utf-8")).get("checks", {})
        row["quality_ok"] = bool(checks) and all(checks.values())
    except (OSError, ValueError):
        pass
    h = _hausdorff(st)
    if h is not None:
        row["hausdorff_mm"], row["hausdorff_structure"] = _round(h[0], 3), h[1]
        if h[2]:
            row["surface_misses_planes"] = h[2]
    kinv = st.get("kinv", {}).get("summary", {})
    if "residual" in kinv:
        row["kinv_residual"] = kinv["residual"]
        row["kinv_columns"] = kinv.get("columns")
    bundle = st.get("bundle", {}).get("summary", {})
    if bundle.get("file") and (outdir / bundle["file"]).is_file():
        path = outdir / bundle["file"]
        row["bundle_mb"] = round(path.stat().st_size / 2**20, 3)
        from brachyprep.runtime.bundlecheck import content_digest

        row["content_sha256"] = content_digest(path)
    return row


def _hausdorff(st: dict) -> tuple[float | None, str, list[str]] | None:
    """The largest distance between a structure's contours and its meshed surface, bounded by the triangle
    inequality: contours <-> tiled surface (tile stage, re-sliced at every contoured plane) + tiled <->
    meshed surface (mesh stage: 0 where the mesh keeps the tiled triangles, else the remeshed surface's
    distance to them).  (worst finite mm or None, its structure, the structures whose surface misses a
    contoured plane: the tile stage reports those as an infinite distance)."""
    import math

    tiled = st.get("tile", {}).get("summary", {}).get("structures", {})
    msum = st.get("mesh", {}).get("summary", {})
    # the mesh report's sections sit beside the structures in its "surfaces" (MMG's: "adapt")
    adapt = msum.get("surfaces", {}).get("adapt", msum.get("adapt"))
    adapted = adapt.get("surfaces", {}) if isinstance(adapt, dict) else {}
    worst: tuple[float | None, str] | None = None
    gaps = []
    for name, s in tiled.items():
        if "hausdorff_original_mm" not in s:
            continue
        to_tiled = max(
            float(msum.get("surfaces", {}).get(name, {}).get("hausdorff_mm", 0.0) or 0.0),
            float(adapted.get(name, {}).get("hausdorff_to_tiled_mm", 0.0) or 0.0),
        )
        # build.json writes the tile stage's infinite distance (a plane the surface misses) as null
        h0 = s["hausdorff_original_mm"]
        h = (float(h0) if h0 is not None else math.inf) + to_tiled
        if not math.isfinite(h):
            gaps.append(name)
        elif worst is None or worst[0] is None or h > worst[0]:
            worst = (h, name)
    if worst is None and not gaps:
        return None
    if worst is None:
        worst = (None, gaps[0])
    return worst[0], worst[1], gaps


def _round(v: Any, digits: int) -> Any:
    return round(v, digits) if isinstance(v, (int, float)) else v


def _order(rows: list[dict]) -> list[dict]:
    rank = {s: i for i, s in enumerate(STATUSES)}
    return sorted(rows, key=lambda r: (rank.get(r["status"], 0), r["label"]))


def write_summary(out: Path, rows: list[dict], meta: dict) -> tuple[Path, Path]:
    """``cohort.json`` and ``cohort.html`` (failures first), both written atomically."""
    rows = [finite(r) for r in _order(rows)]
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    record = {"brachyprep_cohort": 1, **meta, "counts": counts, "patients": rows}
    j = atomic_write_text(out / COHORT_JSON, json.dumps(record, indent=1, default=str, allow_nan=False) + "\n")
    h = atomic_write_text(out / COHORT_HTML, _html(out, record))
    return j, h


_COLUMNS = (  # (key, heading, format)
    ("status", "status", "{}"),
    ("label", "patient", "{}"),
    ("error", "error", "{}"),
    ("nodes", "nodes", "{:d}"),
    ("tets", "tets", "{:d}"),
    ("dihedral_min_deg", "min dihedral (deg)", "{:.2f}"),
    ("dihedral_max_deg", "max dihedral (deg)", "{:.2f}"),
    ("aspect_ratio_max", "max aspect", "{:.2f}"),
    ("quality_ok", "targets met", "{}"),
    ("hausdorff_mm", "Hausdorff to contours (mm)", "{:.2f}"),
    ("kinv_residual", "K^-1 residual", "{:.1e}"),
    ("bundle_mb", "bundle (MiB)", "{:.1f}"),
    ("build_seconds", "build (s)", "{:.1f}"),
    ("peak_rss_mb", "peak memory (MiB)", "{:.0f}"),
    ("attempts", "attempts", "{:d}"),
    ("host", "worker", "{}"),
)


def _cell(row: dict, key: str, fmt: str) -> tuple[str, str]:
    """(text, sort value) of one cell."""
    v = row.get(key)
    if v is None and key == "hausdorff_mm" and row.get("surface_misses_planes"):
        text = "surface misses a contoured plane: " + ", ".join(row["surface_misses_planes"])
        return html.escape(text), "1e99"
    if v is None:
        return "", ""
    if key == "label" and row["status"] in GOOD:
        return f'<a href="{html.escape(str(v))}/quality.html">{html.escape(str(v))}</a>', html.escape(str(v))
    try:
        text = fmt.format(v)
    except (ValueError, TypeError):
        text = str(v)
    sort = str(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else text
    return html.escape(text), html.escape(sort)


def _html(out: Path, record: dict) -> str:
    heads = "".join(f'<th onclick="sortBy({i})">{html.escape(h)}</th>' for i, (_, h, _) in enumerate(_COLUMNS))
    body = []
    for r in record["patients"]:
        cells = []
        for key, _, fmt in _COLUMNS:
            text, sort = _cell(r, key, fmt)
            cells.append(f'<td data-v="{sort}">{text}</td>')
        stages = ", ".join(f"{n} {s:.1f} s" for n, s in r.get("stages", {}).items())
        body.append(f'<tr class="{r["status"]}" title="{html.escape(stages)}">{"".join(cells)}</tr>')
    counts = ", ".join(f"{n} {s}" for s, n in record["counts"].items() if n)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>brachyprep cohort</title>
<style>
body {{ font: 14px system-ui, sans-serif; margin: 1.5em; }}
table {{ border-collapse: collapse; }}
th, td {{ border: 1px solid #ccc; padding: 3px 6px; text-align: right; }}
td:nth-child(2), td:nth-child(3), td:nth-child(1) {{ text-align: left; }}
th {{ cursor: pointer; background: #eee; position: sticky; top: 0; }}
tr.failed td:first-child, tr.error td:first-child, tr.lost td:first-child {{ background: #f6c6c6; font-weight: bold; }}
tr.not-run td:first-child {{ background: #f3e3b3; }}
tr.built td:first-child, tr.resumed td:first-child {{ background: #cdeccd; }}
td:nth-child(3) {{ max-width: 40em; text-align: left; font-size: 12px; }}
</style></head><body>
<h1>brachyprep cohort</h1>
<p>{html.escape(str(len(record["patients"])))} patients: {html.escape(counts)}; status {html.escape(record["status"])};
{html.escape(f"{record['seconds']:.0f}")} s with {html.escape(str(record["scheduler"]["workers"]))} worker(s)
({html.escape(record["scheduler"]["kind"])}), brachyprep {html.escape(record["brachyprep"])},
{html.escape(record["finished_utc"] or "")}.
Click a heading to sort; a row's tooltip lists its stage times; a patient's name links to its quality report.
Patients are labelled by their folder names{" (anonymised: keyed hashes)" if record["anonymised"] else ""};
nothing else identifies them here.</p>
<table id="t"><thead><tr>{heads}</tr></thead><tbody>
{chr(10).join(body)}
</tbody></table>
<script>
let last = -1, dir = 1;
function sortBy(i) {{
  const tb = document.querySelector('#t tbody');
  dir = (i === last) ? -dir : 1; last = i;
  const rows = Array.from(tb.rows);
  rows.sort((a, b) => {{
    const x = a.cells[i].dataset.v, y = b.cells[i].dataset.v;
    const nx = parseFloat(x), ny = parseFloat(y);
    if (x === '' && y !== '') return 1;
    if (y === '' && x !== '') return -1;
    if (!isNaN(nx) && !isNaN(ny)) return dir * (nx - ny);
    return dir * x.localeCompare(y);
  }});
  rows.forEach(r => tb.appendChild(r));
}}
</script></body></html>
"""


# ------------------------------------------------------------------------------------------- the schedulers


class _Pool:
    """What the cohort loop needs of a scheduler: submit a job, wait for results, say what runs."""

    kind = ""
    workers = 0
    dashboard: str | None = None
    address: str | None = None

    def submit(self, job: PatientJob) -> Any:
        raise NotImplementedError

    def wait(self, futures: set, timeout: float) -> set:
        """The futures of ``futures`` done within ``timeout`` seconds (at least one, unless it timed out)."""
        raise NotImplementedError

    def result(self, fut: Any) -> dict:
        return fut.result()

    def running(self, futures: set) -> int:
        """How many of ``futures`` are building now."""
        return 0

    def host_workers(self) -> dict[str, int]:
        """host -> worker processes there (where the scheduler tells)."""
        return {}

    def cancel(self, futures: set) -> None:
        """Stop ``futures`` (an interrupt): queued ones never start; running ones are stopped where the
        scheduler can (a local pool's processes), else left to finish."""


class _DaskPool(_Pool):
    def __init__(self, scheduler: str, workers: int | None, stack: contextlib.ExitStack):
        try:
            import distributed
        except ImportError:
            raise ConfigError(
                f"--scheduler {scheduler} needs dask.distributed, which is not installed",
                hint="pip install 'brachyprep[cohort]', or use --scheduler processes",
            ) from None
        self._d = distributed
        import dask

        # the mesh stage runs gmsh in a child process (a crash there is a MeshingError, not a dead build):
        # a daemonic worker may not have children
        stack.enter_context(dask.config.set({"distributed.worker.daemon": False}))
        # Dask starts its workers with MALLOC_TRIM_THRESHOLD_=65536, which fixes glibc's mmap threshold: every
        # large temporary array is then a fresh mmap.  Measured: builds 12 % slower in such a worker (median
        # 13.8 s against 12.3 s in one process; 12.1 s without it, benchmarks/results_cohort.md); the workers
        # keep the one BLAS thread Dask gives them.
        environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
        environ.pop("MALLOC_TRIM_THRESHOLD_", None)
        stack.enter_context(dask.config.set({"distributed.nanny.pre-spawn-environ": environ}))
        if scheduler == "local":
            self.kind = "local"
            n = workers or available_cores()
            cluster = stack.enter_context(
                distributed.LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,  # one build per process: gmsh's state is per process
                    processes=True,
                    memory_limit=0,  # a CT patient needs ~5 GB at its peak: no nanny kills it for less
                    dashboard_address=":0" if _has_bokeh() else None,
                    silence_logs=logging.ERROR,
                )
            )
            self.client = stack.enter_context(distributed.Client(cluster))
            from brachyprep.pipeline.engine.daskplugins import ExitWithParent

            self.client.register_plugin(ExitWithParent())
        else:
            self.kind = "address"
            self.address = scheduler
            try:
                self.client = stack.enter_context(distributed.Client(scheduler, timeout=f"{SCHEDULER_CONNECT_S}s"))
            except (OSError, TimeoutError) as exc:
                raise ConfigError(
                    f"--scheduler {scheduler}: cannot reach a Dask scheduler there ({exc})",
                    hint="start one (dask scheduler; dask worker ADDRESS --nthreads 1) or check the address",
                ) from None
            if workers:
                self.client.wait_for_workers(workers, timeout=WORKERS_JOIN_S)
        info = self.client.scheduler_info().get("workers", {})
        if not info:
            self.client.wait_for_workers(1, timeout=WORKERS_JOIN_S)
            info = self.client.scheduler_info().get("workers", {})
        self.workers = len(info)
        threads = sorted({w.get("nthreads", 1) for w in info.values()})
        if threads and threads[-1] > 1:
            log.warning(
                "the cluster's workers run %s threads each: a worker builds one patient at a time (gmsh's state is "
                "per process); start them with --nthreads 1 and more workers",
                threads[-1],
            )
        daemonic = [a for a, d in self.client.run(_daemonic).items() if d]
        if daemonic:
            raise ConfigError(
                f"the Dask worker {daemonic[0]} is a daemonic process, which cannot run the mesher's child process",
                hint="start the workers with DASK_DISTRIBUTED__WORKER__DAEMON=False in their environment",
            )
        versions = self.client.run(package_version)
        other = {a: v for a, v in versions.items() if v != package_version()}
        if other:
            a, v = next(iter(other.items()))
            raise ConfigError(
                f"worker {a} runs brachyprep {v}, this is {package_version()}: bundles would differ by worker",
                hint="install the same brachyprep on every worker",
            )
        link = getattr(self.client, "dashboard_link", None)
        self.dashboard = link if (link and (self.kind == "address" or _has_bokeh())) else None
        self._hosts = info

    def host_workers(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for w in self._hosts.values():
            out[w["host"]] = out.get(w["host"], 0) + 1
        return out

    def submit(self, job: PatientJob) -> Any:
        return self.client.submit(run_patient, job, key=f"brachyprep-{job.label}-{job.attempt}", pure=False)

    def cancel(self, futures: set) -> None:
        # a LocalCluster's workers are then closed with it; a cluster's running builds finish on their own
        self.client.cancel(list(futures), force=True)

    def wait(self, futures: set, timeout: float) -> set:
        try:
            done, _ = self._d.wait(list(futures), timeout=timeout, return_when="FIRST_COMPLETED")
        except self._d.TimeoutError:
            return set()
        return set(done)

    def running(self, futures: set) -> int:
        keys = {f.key for f in futures}
        return sum(k in keys for ks in self.client.processing().values() for k in ks)


class _ProcessPool(_Pool):
    """A local pool of worker processes (no Dask needed): ``spawn``ed, each with one BLAS thread a stage."""

    kind = "processes"

    def __init__(self, workers: int | None, stack: contextlib.ExitStack):
        import multiprocessing

        self.workers = workers or available_cores()
        self._ctx = multiprocessing.get_context("spawn")
        self._pool = self._new()
        stack.callback(lambda: self._pool.shutdown(wait=True, cancel_futures=True))

    def cancel(self, futures: set) -> None:
        for fut in futures:
            fut.cancel()
        # the builds running in the pool's processes: stopped (concurrent.futures has no API for it)
        for proc in list(getattr(self._pool, "_processes", {}).values()):
            proc.terminate()

    def _new(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=self._ctx, initializer=_one_blas_thread)

    def submit(self, job: PatientJob) -> Any:
        try:
            return self._pool.submit(run_patient, job)
        except cf.process.BrokenProcessPool:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new()
            return self._pool.submit(run_patient, job)

    def wait(self, futures: set, timeout: float) -> set:
        done, _ = cf.wait(futures, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return set(done)

    def running(self, futures: set) -> int:
        return sum(f.running() for f in futures)


class _InlinePool(_Pool):
    """This process, one patient after another (debugging: a debugger or --debug reaches the build)."""

    kind = "inline"
    workers = 1

    def submit(self, job: PatientJob) -> Any:
        fut: cf.Future = cf.Future()
        fut.set_result(run_patient(job))
        return fut

    def wait(self, futures: set, timeout: float) -> set:
        return set(futures)


def _daemonic() -> bool:
    import multiprocessing

    return bool(multiprocessing.current_process().daemon)


def _one_blas_thread() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _has_bokeh() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


@contextlib.contextmanager
def _pool(scheduler: str, workers: int | None) -> Iterator[_Pool]:
    with contextlib.ExitStack() as stack:
        if scheduler == "processes":
            yield _ProcessPool(workers, stack)
        elif scheduler == "inline":
            yield _InlinePool()
        elif scheduler == "local" or "://" in scheduler:
            yield _DaskPool(scheduler, workers, stack)
        else:
            raise ConfigError(
                f"--scheduler {scheduler}: not a scheduler",
                hint="local, processes, inline, or an address such as tcp://host:8786",
            )


# ----------------------------------------------------------------------------------------------- the loop


def run_cohort(
    source: Path,
    out: Path,
    *,
    scene_file: Path | None = None,
    scheduler: str = "local",
    workers: int | None = None,
    cache_dir: Path | None = None,
    force: bool = False,
    resume: bool = False,
    anonymise: bool = False,
    jobs: int | None = None,
    blas_threads: int | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    on_row: Callable[[dict], None] | None = None,
    on_pool: Callable[[_Pool], None] | None = None,
) -> CohortResult:
    """Build every patient folder of ``source`` (see :func:`discover`) into ``out/<label>/`` and write the
    summary; see the module docstring for the scheduling, failure and privacy rules.

    scheduler : "local" (a Dask LocalCluster of ``workers`` processes, default the cores), "processes" (a
        local process pool, no Dask), "inline" (this process, one patient after another: for debugging),
        or a Dask scheduler's address ("tcp://host:8786").
    jobs : stages at once in each build (None: each worker's cores over the workers on its host).
    on_progress / on_row / on_pool : called as the cohort goes (the CLI's display).
    """
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1 (got {workers})", hint="leave it out for the cores")
    out = ensure_writable(Path(out), "cohort output").resolve()
    dirs = discover(Path(source), out)
    names = labels(dirs, anonymise)
    cache = Path(cache_dir).resolve() if cache_dir is not None else out / COHORT_CACHE
    scene = str(Path(scene_file).resolve()) if scene_file is not None else None
    if scene is not None and not Path(scene).is_file():
        raise ConfigError(f"--scene {scene_file}: no such file", hint="give a scene TOML file")
    t0 = time.perf_counter()
    meta: dict[str, Any] = {
        "status": "running",
        "brachyprep": package_version(),
        "started_utc": _utc(),
        "finished_utc": None,
        "seconds": 0.0,
        "scene": scene_file and Path(scene_file).name or "each patient's scene.toml, else the defaults",
        "anonymised": anonymise,
        "options": {"force": force, "resume": resume, "jobs": jobs, "blas_threads": blas_threads},
    }
    rows: dict[str, dict] = {n: {"label": n, "status": "not-run", "attempts": 0} for n in names}
    with FolderLock(out), _Signals() as signals, _pool(scheduler, workers) as pool:
        meta["scheduler"] = {"kind": pool.kind, "workers": pool.workers, "address": pool.address}
        if on_pool is not None:
            on_pool(pool)
        hosts = pool.host_workers()
        jobs_ = [
            PatientJob(
                label=n,
                patient_dir=str(d.resolve()),
                outdir=str(out / n),
                cache_dir=str(cache),
                scene_file=scene,
                jobs=jobs,
                blas_threads=blas_threads,
                force=force,
                resume=resume,
                anonymise=anonymise,
                host_workers=hosts,
            )
            for n, d in zip(names, dirs)
        ]
        progress = Progress(total=len(jobs_))
        queue = list(jobs_)
        limit = pool.workers if isinstance(pool, _ProcessPool) else len(queue)  # the pool: every job in flight runs
        inflight: dict[Any, PatientJob] = {}
        lost: dict[str, int] = {}
        status = "interrupted"
        try:
            while queue or inflight:
                if signals.signum is not None:  # stop: what runs is cancelled, the summary says so
                    pool.cancel(set(inflight))
                    break
                while queue and len(inflight) < limit:
                    job = queue.pop(0)
                    inflight[pool.submit(job)] = job
                finished = pool.wait(set(inflight), PROGRESS_EVERY_S)
                for fut in finished:
                    job = inflight.pop(fut)
                    row = _collect(pool, fut, job, lost)
                    if row is None:  # its worker died: run it again
                        queue.insert(0, dataclasses.replace(job, attempt=job.attempt + 1))
                        continue
                    if row["status"] == "error" and job.attempt <= INTERNAL_RETRIES:
                        log.warning("%s: %s; trying once more", job.label, row.get("error"))
                        queue.insert(0, dataclasses.replace(job, attempt=job.attempt + 1))
                        continue
                    rows[job.label] = row
                    progress.done += 1
                    progress.failed += row["status"] not in GOOD
                    if on_row is not None:
                        on_row(row)
                    meta["seconds"] = round(time.perf_counter() - t0, 3)
                    write_summary(out, list(rows.values()), meta)
                progress.seconds = time.perf_counter() - t0
                progress.running = pool.running(set(inflight))
                if on_progress is not None:
                    on_progress(progress)
            if signals.signum is None:
                status = "ok" if all(r["status"] in GOOD for r in rows.values()) else "failed"
        finally:
            meta.update(status=status, finished_utc=_utc(), seconds=round(time.perf_counter() - t0, 3))
            try:
                j, h = write_summary(out, list(rows.values()), meta)
            except OSError as exc:
                raise OutputError(f"cannot write {out / COHORT_JSON}: {exc}", hint="check the disk") from None
    if signals.signum is not None:
        raise Interrupted(signals.signum)
    record = json.loads(j.read_text(encoding="utf-8"))
    return CohortResult(out=out, rows=record["patients"], cohort_json=j, cohort_html=h, record=record)


class _Signals:
    """While the cohort runs, SIGINT and SIGTERM (main thread only) set :attr:`signum` instead of raising
    where they land: an exception raised inside Dask's client machinery or a finaliser can be swallowed
    (a SIGTERM left the cohort running, then dead with its summary unwritten and its workers orphaned).
    The loop sees the flag within ``PROGRESS_EVERY_S``, cancels what runs, writes the summary, closes
    the workers and raises :class:`~brachyprep.runtime.errors.Interrupted`.  A second signal raises at
    once."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict = {}

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.signum is not None:
            raise Interrupted(signum)
        self.signum = signum
        log.warning("stopping: the patients being built are cancelled and the summary written (again to stop now)")

    def __enter__(self) -> _Signals:
        import signal

        if threading.current_thread() is threading.main_thread():
            self._old = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc: Any) -> None:
        import signal

        for sig, h in self._old.items():
            signal.signal(sig, h)


def _collect(pool: _Pool, fut: Any, job: PatientJob, lost: dict[str, int]) -> dict | None:
    """The row of a finished task; None when its worker died and it should run again."""
    try:
        return pool.result(fut)
    except cf.process.BrokenProcessPool:
        lost[job.label] = lost.get(job.label, 0) + 1
        if lost[job.label] <= POOL_RESCHEDULES:
            log.warning("%s: its worker process died; rescheduling it", job.label)
            return None
        why = f"its worker process died {lost[job.label]} times building it (out of memory?)"
    except Exception as exc:  # noqa: BLE001 - Dask's KilledWorker, a lost connection: the patient is recorded
        name = type(exc).__name__
        why = (
            "its worker died each time it was built (out of memory?); see the Dask worker logs"
            if name == "KilledWorker"
            else f"the scheduler lost it: {name}: {exc}"
        )
    return {"label": job.label, "status": "lost", "attempts": job.attempt, "error": _error_line(why, job)}


def _utc() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
