"""The brachyprep bundle: layout, checksums, validator and lazy reader (numpy + h5py only).

The layout lives in ``schemas/bundle.schema.json`` (the single source of truth):
groups, datasets with dtypes and symbolic shapes (``["3n", "3c"]``), attributes,
units and frames.  The writer (:mod:`brachyprep.pipeline.stages.bundle`) checks every
dataset it writes against it; :func:`validate` checks a file against it and
against the invariants the runtime relies on; :class:`Bundle` reads a file
lazily (K^-1 is never read whole unless asked for).

Integrity: every dataset has an attribute ``sha256`` (see :func:`sha256_of`);
chunked datasets also carry HDF5's fletcher32 filter, so HDF5 verifies each
chunk it reads, lazy reads included.  :class:`Bundle` verifies the SHA-256 of
every dataset it reads whole.

Versioning: ``format_version`` is semver.  A reader refuses a major version it
does not read (:data:`READABLE_MAJORS`: this one reads 1.x, 2.x and 3.x), accepts any
minor (a new minor only adds) and ignores what it does not know.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from brachyprep.runtime.bundlecheck import (
    ATTRIBUTES_DIGEST,
    Streamed,
    Walk,
    attributes_digest,
    range_problem,
    stream_digest,
    summarize,
    walk,
)
from brachyprep.runtime.errors import BundleFormatError
from brachyprep.runtime.geometry import signed_volumes
from brachyprep.runtime.tolerances import tol

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "READABLE_MAJORS",
    "BUNDLE_FILE_NAME",
    "bundle_path",
    "layout",
    "sha256_of",
    "numeric_hasher",
    "match_entry",
    "Dims",
    "validate",
    "Validation",
    "Bundle",
    "EdgeRecovery",
    "ELEMENTS",
    "open_bundle",
]

log = logging.getLogger(__name__)


def layout() -> dict:
    """The parsed ``schemas/bundle.schema.json``."""
    from brachyprep.schemas import load_schema

    return load_schema("bundle")


FORMAT = "brachyprep-bundle"
FORMAT_VERSION = layout()["format_version"]
#: the major format versions this reader reads: 2.0 dropped the required /tags/weights (derived at load,
#: :meth:`Bundle.tag_weights`) and stores /tags/element in the smallest integer type; a 1.x bundle is
#: a 2.0 one with its weights stored, and is read as such; 3.0 stores K's upper triangle only (a 2.x
#: reader would take it for the whole K, so the major changed)
READABLE_MAJORS = (1, 2, 3)
#: from this major on, /fem/K holds K's upper triangle with the diagonal (3.0: the sample's K 6.7 -> 3.4 MB)
K_UPPER_FROM = 3
BUNDLE_FILE_NAME = layout()["file_name"]


def bundle_path(path: str | Path) -> Path:
    """A bundle file, or a build output folder holding one -> the bundle file's path."""
    path = Path(path)
    return path / BUNDLE_FILE_NAME if path.is_dir() else path


_NUMERIC = {"float64", "float32", "int64", "int32", "uint8", "uint16", "int16", "bool"}


def _is_string_dtype(dt: np.dtype) -> bool:
    import h5py

    return dt.kind in "OSU" or h5py.check_string_dtype(dt) is not None


def numeric_hasher(dtype: np.dtype) -> tuple[Any, np.dtype]:
    """The SHA-256 state that :func:`sha256_of` starts a numeric array of ``dtype`` with (its dtype
    header), and the little-endian dtype its bytes are hashed in; feed it C-order blocks to hash a
    dataset piece by piece (:func:`~brachyprep.runtime.bundlecheck.stream_digest`)."""
    dtype = np.dtype(dtype)
    h = hashlib.sha256(str(dtype.newbyteorder("<") if dtype.byteorder == ">" else dtype.str).encode())
    return h, dtype.newbyteorder("<")


def sha256_of(values: Any) -> str:
    """SHA-256 of a dataset's values: little-endian C-order bytes; strings UTF-8, each + NUL."""
    a = np.asarray(values)
    if a.dtype.kind in "OSU":
        h = hashlib.sha256()
        for s in a.reshape(-1):
            h.update((s.decode() if isinstance(s, bytes) else str(s)).encode() + b"\0")
    else:
        h, le = numeric_hasher(a.dtype)
        h.update(np.ascontiguousarray(a, dtype=le).tobytes())
    return h.hexdigest()


def match_entry(path: str) -> tuple[dict | None, dict[str, str]]:
    """The layout entry describing an HDF5 path (patterns like ``/surfaces/{name}/faces``), and the bindings."""
    entry, bindings = _match_entry(path)
    return entry, dict(bindings)


@functools.cache
def _entry_patterns() -> tuple[tuple[dict, re.Pattern], ...]:
    return tuple(
        (e, re.compile("^" + re.sub(r"\\\{(\w+)\\\}", r"(?P<\1>[^/]+)", re.escape(e["path"])) + "$"))
        for e in layout()["entries"]
        if "{" in e["path"]
    )


@functools.lru_cache(maxsize=4096)
def _match_entry(path: str) -> tuple[dict | None, tuple[tuple[str, str], ...]]:
    for e in layout()["entries"]:
        if e["path"] == path:
            return e, ()
    for e, rx in _entry_patterns():
        m = rx.match(path)
        if m:
            return e, tuple(m.groupdict().items())
    return None, ()


def _parent_group(path: str) -> dict | None:
    """The layout's nearest group entry enclosing ``path`` (None at the top)."""
    groups = [g for g in layout()["entries"] if g["kind"] == "group" and path.startswith(g["path"] + "/")]
    return max(groups, key=lambda g: len(g["path"]), default=None)


@functools.cache
def _implied_groups() -> tuple[re.Pattern, ...]:
    """Groups implied by the layout's dataset paths (intermediate groups of patterns included), as patterns."""
    out = set()
    for e in layout()["entries"]:
        parts = e["path"].strip("/").split("/")
        for i in range(1, len(parts) + (e["kind"] == "group")):
            out.add("/" + "/".join(parts[:i]))
    return tuple(re.compile("^" + re.sub(r"\\\{(\w+)\\\}", r"[^/]+", re.escape(g)) + "$") for g in sorted(out))


def _group_described(path: str) -> bool:
    return any(rx.match(path) for rx in _implied_groups())


_DIM = re.compile(r"^(\d*)([A-Za-z]+)?(?:\+(\d+))?$")


@dataclass
class Dims:
    """Bindings of the layout's dimension symbols (n, k, c, ...) to sizes, checked for consistency."""

    values: dict[str, int] = field(default_factory=dict)

    def check(self, shape_spec: list, shape: tuple[int, ...], local: dict[str, int] | None = None) -> str | None:
        """None if ``shape`` fits ``shape_spec`` (binding unbound symbols), else a message."""
        if len(shape_spec) != len(shape):
            return f"rank {len(shape)}, expected {len(shape_spec)} {shape_spec}"
        for spec, size in zip(shape_spec, shape):
            if isinstance(spec, int):
                if size != spec:
                    return f"shape {tuple(shape)}, expected {shape_spec}"
                continue
            m = _DIM.match(str(spec))
            if not m:
                return f"bad shape expression {spec!r} in the layout"
            a = int(m.group(1) or 1)
            sym = m.group(2)
            b = int(m.group(3) or 0)
            if sym is None:
                if size != a + b:
                    return f"shape {tuple(shape)}, expected {shape_spec}"
                continue
            table = local if (local is not None and sym in layout().get("local_dimensions", [])) else self.values
            if sym in table:
                if size != a * table[sym] + b:
                    return f"shape {tuple(shape)}, expected {shape_spec} with {sym} = {table[sym]}"
            else:
                if (size - b) % a or size < b:
                    return f"shape {tuple(shape)} does not fit {shape_spec}"
                table[sym] = (size - b) // a
        return None


def dtype_ok(spec: str, dt: np.dtype) -> bool:
    allowed = spec.split("|")
    if "string" in allowed or "ascii" in allowed:
        return _is_string_dtype(dt)
    return np.dtype(dt).name in allowed


def _semver(version: str) -> tuple[int, int, int] | None:
    m = re.match(r"^(\d+)\.(\d+)\.(\d+)", str(version))
    return (int(m.group(1)), int(m.group(2)), int(m.group(3))) if m else None


def _major(version: str) -> int | None:
    v = _semver(version)
    return v[0] if v else None


def _attr_str(v: Any) -> str:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray) and v.shape == ():
        return _attr_str(v[()])
    return str(v)


@dataclass
class Validation:
    """What :func:`validate` found: ``violations`` (empty = valid), ``unknown`` paths, and a summary."""

    path: str
    violations: list[str] = field(default_factory=list)
    unknown: list[str] = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.violations


def _value_problem(entry: dict, st: Streamed) -> str | None:
    """NaN/inf or values outside the layout's bounds, from a dataset's streamed summary; or None."""
    if st.nonfinite:
        return f"{st.nonfinite} NaN/inf values"
    if st.minimum <= st.maximum:
        problem = range_problem(entry, st.minimum, st.maximum)
        if problem:
            return problem
    return None


def _attribute_problems(path: str, obj, entry: dict) -> list[str]:
    """An object's layout attributes against their dtype kind and bounds (values are small: sizes are walked)."""
    out = []
    for aname, aspec in entry.get("attributes", {}).items():
        if aname not in obj.attrs or aspec["dtype"] in ("string", "ascii"):
            continue
        val = np.asarray(obj.attrs[aname])
        if val.dtype.kind not in "biuf":
            out.append(f"{path}: attribute {aname} is not a number")
            continue
        if val.dtype.kind == "f" and not np.all(np.isfinite(val)):
            out.append(f"{path}: attribute {aname} is NaN/inf")
            continue
        if val.size:
            problem = range_problem(aspec, float(val.min()), float(val.max()))
            if problem:
                out.append(f"{path}: attribute {aname}: {problem}")
    return out


def _digest_problem(f, w: Walk, version: str) -> str | None:
    """The root attribute ``attributes_sha256`` against the file's attributes (required from 1.4.0 on)."""
    stored = _attr_str(f.attrs.get(ATTRIBUTES_DIGEST, ""))
    if not stored:
        if (_semver(version) or (0, 0, 0)) >= (1, 4, 0):
            return f"root attribute {ATTRIBUTES_DIGEST} is missing (bundles of format 1.4.0 and later carry it)"
        return None
    if attributes_digest(f, w) != stored:
        return f"attribute checksum mismatch: an attribute was changed after writing ({ATTRIBUTES_DIGEST} differs)"
    return None


#: at most this many paths the layout does not describe are listed by :func:`validate`
_UNKNOWN_LISTED = 50


def validate(path: str | Path, *, checksums: bool = True, invariants: bool = True) -> Validation:
    """Check a bundle against the layout, its checksums and the runtime's invariants.

    Violations found: unreadable file, wrong format or unknown major version,
    links, storage or datasets that reach outside the file, declared sizes the stored
    bytes cannot hold, oversized attributes, too many or too deeply nested objects
    (:mod:`brachyprep.runtime.bundlecheck`; found before any value is read), missing
    required group/dataset/attribute, wrong dtype or shape (dimension symbols must
    agree), checksum mismatch (datasets, and all attributes at once), a chunk HDF5
    cannot read, NaN or inf in float data, values outside the layout's bounds,
    non-right-handed or degenerate tets, indices out of range.  Paths the layout does
    not describe are listed in ``unknown`` (not violations: a newer minor version may
    add them; the first 50 are listed).  Memory stays bounded: datasets are hashed in
    row blocks.
    """
    import h5py

    path = Path(path)
    res = Validation(str(path))
    v = res.violations
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        v.append(f"{path}: not a readable HDF5 file ({exc})")
        return res
    with f:
        fmt = _attr_str(f.attrs.get("format", ""))
        ver = _attr_str(f.attrs.get("format_version", ""))
        if fmt != FORMAT:
            v.append(f"root attribute format = {fmt!r}, expected {FORMAT!r}")
        major = _major(ver)
        if major is None:
            v.append(f"root attribute format_version = {ver!r} is not a semver string")
        elif major not in READABLE_MAJORS:
            v.append(
                f"format_version {ver} has major version {major}; this reader understands "
                f"{' and '.join(f'{m}.x' for m in READABLE_MAJORS)} only"
            )
            return res  # a different major may mean anything: do not interpret further
        for name, spec in layout()["root_attributes"].items():
            if spec.get("required", True) and name not in f.attrs:
                v.append(f"root attribute {name} is missing")
        w = walk(f)
        v.extend(w.problems)
        trusted = not w.problems
        if trusted:
            problem = _digest_problem(f, w, ver)
            if problem:
                v.append(problem)
        dims = Dims()
        datasets: dict[str, Any] = {}
        unknown = 0
        for p in sorted(w.groups):
            entry, _ = match_entry(p)
            if entry is None and not _group_described(p):
                unknown += 1
                if unknown <= _UNKNOWN_LISTED:
                    res.unknown.append(p)
        for p, obj in sorted(w.datasets.items()):
            entry, _ = match_entry(p)
            if entry is None or entry["kind"] != "dataset":
                unknown += 1
                if unknown <= _UNKNOWN_LISTED:
                    res.unknown.append(p)
                continue
            datasets[p] = (obj, entry)
        if unknown > _UNKNOWN_LISTED:
            res.unknown.append(f"... and {unknown - _UNKNOWN_LISTED} more")
        objects = {"/": f, **w.groups, **w.datasets}
        # required entries
        for e in layout()["entries"]:
            if "{" in e["path"]:
                continue
            parent = _parent_group(e["path"])
            if e["path"] not in objects:
                if not e.get("required", True):
                    pass
                elif parent is None or parent.get("required", True):
                    v.append(f"{e['path']}: required {e['kind']} is missing")
                elif parent["path"] in objects:
                    v.append(f"{e['path']}: missing although {parent['path']} is present")
                continue
            obj = objects[e["path"]]
            for aname, aspec in e.get("attributes", {}).items():
                if aname not in obj.attrs:
                    if aspec.get("required", True):
                        v.append(f"{e['path']}: attribute {aname} is missing")
                    continue
                val = obj.attrs[aname]
                if aspec["dtype"] == "ascii":
                    if not isinstance(val, (bytes, np.bytes_)):
                        v.append(
                            f"{e['path']}: attribute {aname} must be a fixed-length ASCII string (VTK rejects others)"
                        )
                if "enum" in aspec and _attr_str(val) not in aspec["enum"]:
                    v.append(f"{e['path']}: attribute {aname} = {_attr_str(val)!r}, expected one of {aspec['enum']}")
                if (
                    "value" in aspec
                    and (np.asarray(val).tolist() if not isinstance(val, (bytes, str, np.bytes_)) else _attr_str(val))
                    != aspec["value"]
                ):
                    v.append(f"{e['path']}: attribute {aname} = {_attr_str(val)!r}, expected {aspec['value']!r}")
            v.extend(_attribute_problems(e["path"], obj, e))
        # datasets: dtype, shape, checksum, finiteness, bounds
        for p, (obj, e) in sorted(datasets.items(), key=lambda kv: layout()["entries"].index(kv[1][1])):
            if not dtype_ok(e["dtype"], obj.dtype):
                v.append(f"{p}: dtype {obj.dtype}, expected {e['dtype']}")
                continue
            msg = dims.check(e["shape"], obj.shape, local={} if "{" in e["path"] else None)
            if msg:
                v.append(f"{p}: {msg}")
            if checksums:
                want = _attr_str(obj.attrs.get("sha256", ""))
                try:
                    st = stream_digest(obj)
                except OSError as exc:
                    v.append(f"{p}: cannot be read (corrupt chunk: {exc})")
                    continue
                if not want:
                    v.append(f"{p}: no sha256 attribute")
                elif st.sha256 != want:
                    v.append(f"{p}: checksum mismatch (sha256 differs from the stored one)")
                problem = _value_problem(e, st)
                if problem:
                    v.append(f"{p}: {problem}")
        res.summary = {
            "format_version": ver,
            **{k: int(val) for k, val in dims.values.items()},
            "kinv_mode": _attr_str(w.groups["/fem/kinv"].attrs.get("mode", "")) if "/fem/kinv" in w.groups else None,
            "size_mb": path.stat().st_size / 2**20,
        }
        if invariants and trusted and not any("missing" in m or "dtype" in m for m in v):
            _invariants(f, dims, v)
    return res


def _invariants(f, dims: Dims, v: list[str]) -> None:
    """Index ranges, cell layout and right-handedness (what the runtime relies on)."""
    n, k = dims.values.get("n", 0), dims.values.get("k", 0)
    g = f["/VTKHDF"]

    def rng(p: str, arr: np.ndarray, lo: int, hi: int) -> None:
        if arr.size and (arr.min() < lo or arr.max() >= hi):
            v.append(f"{p}: index out of range [{lo}, {hi}) (min {arr.min()}, max {arr.max()})")

    try:
        conn, off, types = g["Connectivity"][()], g["Offsets"][()], g["Types"][()]
        pts = g["Points"][()]
    except OSError as exc:
        v.append(f"/VTKHDF: cannot be read ({exc})")
        return
    for name, want in (("NumberOfPoints", n), ("NumberOfCells", k), ("NumberOfConnectivityIds", 4 * k)):
        got = g[name][()].tolist() if name in g else None
        if got != [want]:
            v.append(f"/VTKHDF/{name} = {got}, expected [{want}]")
    if not np.array_equal(off, 4 * np.arange(k + 1)):
        v.append("/VTKHDF/Offsets: not 0, 4, 8, ... (every cell must be a tet)")
    if np.any(types != 10):
        v.append(f"/VTKHDF/Types: {int(np.sum(types != 10))} cells are not VTK_TETRA (10)")
    rng("/VTKHDF/Connectivity", conn, 0, n)
    if conn.size and conn.min() >= 0 and conn.max() < n and np.all(np.isfinite(pts)):
        t = conn.reshape(-1, 4)
        vol = signed_volumes(pts, t)
        if np.any(vol <= 0):
            v.append(f"/VTKHDF/Connectivity: {int(np.sum(vol <= 0))} tets are not right-handed (signed volume <= 0)")
    r = dims.values.get("r", 0)
    N = dims.values.get("N", n)  # finite-element nodes: n, or n + edges with tet10
    element = _attr_str(f["/fem"].attrs.get("element", "tet4")) if "/fem" in f else "tet4"
    if element == "tet10":
        if "/fem/tets10" not in f:
            v.append("/fem: element 'tet10' but no /fem/tets10")
        else:
            t10 = f["/fem/tets10"][()]
            if conn.size == 4 * len(t10) and not np.array_equal(t10[:, :4], conn.reshape(-1, 4)):
                v.append("/fem/tets10: the first 4 nodes of each tet are not /VTKHDF/Connectivity's")
            rng("/fem/tets10", t10, 0, N)
            if t10.size and (t10[:, 4:].min() < n or t10[:, 4:].max() + 1 != N):
                v.append(f"/fem/tets10: edge nodes must be numbered n .. N - 1 = {n} .. {N - 1}")
    elif N != n:
        v.append(f"/fem/K is over {N} nodes, /VTKHDF has {n} (element {element!r} has no edge nodes)")
    for p, lo, hi in (
        ("/VTKHDF/CellData/region", 0, r),
        ("/fem/fixed_nodes", 0, N),
        ("/fem/kinv/nodes", 0, n),
        ("/mesh/node_elements/indices", 0, k),
        ("/tags/element", -1, k),
        ("/fem/K/indices", 0, 3 * N),
    ):
        if p in f:
            rng(p, f[p][()], lo, hi)
    if "/mesh/interfaces" in f:
        for name, ds in f["/mesh/interfaces"].items():
            rng(f"/mesh/interfaces/{name}", ds[()], 0, n)
    if "/fem/K/indptr" in f:
        ip = f["/fem/K/indptr"][()]
        if ip.size and (ip[0] != 0 or ip[-1] != dims.values.get("nnz", -1) or np.any(np.diff(ip) < 0)):
            v.append("/fem/K/indptr: not a CSR row pointer over /fem/K/data")
        elif (_major(_attr_str(f.attrs.get("format_version", ""))) or 0) >= K_UPPER_FROM and "/fem/K/indices" in f:
            rows = np.repeat(np.arange(len(ip) - 1), np.diff(ip))
            below = int(np.sum(f["/fem/K/indices"][()] < rows))
            if below:
                v.append(f"/fem/K: {below} entries below the diagonal; format 3.x stores the upper triangle only")
    if "/fem/K" in f:
        shp = np.asarray(f["/fem/K"].attrs.get("shape", [])).tolist()
        if shp != [3 * N, 3 * N]:
            v.append(f"/fem/K: attribute shape = {shp}, expected [{3 * N}, {3 * N}]")
    if "/fem/kinv" in f:
        mode = _attr_str(f["/fem/kinv"].attrs.get("mode", ""))
        if mode not in ("full", "needle"):
            v.append(f"/fem/kinv: mode = {mode!r}, expected 'full' or 'needle'")
        elif mode == "full" and dims.values.get("c") != n:
            v.append(f"/fem/kinv: mode 'full' but {dims.values.get('c')} of {n} nodes stored")


def _refuse(path: Path, f) -> None:
    fmt = _attr_str(f.attrs.get("format", ""))
    ver = _attr_str(f.attrs.get("format_version", ""))
    if fmt != FORMAT:
        raise BundleFormatError(
            f"{path} is not a brachyprep bundle (format = {fmt!r})",
            hint="pass a bundle.vtkhdf written by brachyprep build",
        )
    if _major(ver) not in READABLE_MAJORS:
        raise BundleFormatError(
            f"{path}: bundle format {ver} is not readable by this brachyprep (reads "
            f"{' and '.join(f'{m}.x' for m in READABLE_MAJORS)})",
            hint="rebuild the bundle or use a matching brachyprep version",
        )


class Bundle:
    """A bundle opened for reading, trusted only as far as it has been checked.

    At open (``verify=True``, the default; a few milliseconds): the format, the structure
    (:func:`~brachyprep.runtime.bundlecheck.walk`: no link, storage or virtual dataset that
    reaches outside the file, no declared size the stored bytes cannot hold, bounded attribute
    sizes and object count), the checksum over all attributes and every layout attribute's
    bounds (``/needle``'s sections, length, modulus ...): 0.07 s on the sample.  Datasets are checked
    on first use:
    ``read(path)`` returns a whole dataset after its SHA-256, finiteness and bounds are checked;
    ``dataset(path)`` returns the lazy h5py dataset for partial reads (the simulator's rows of
    ``/fem/kinv/block``, TRUS's tag slices) after the same checks over the whole dataset, streamed
    in row blocks (K^-1 of the sample, 12 MB: 0.03 s; the tag weights, 113 MB gzip: 0.9 s;
    benchmarks/results_bundle.md).
    Every failure is a :class:`BundleFormatError`.  Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path: str | Path, *, verify: bool = True):
        import h5py

        self.path = Path(path)
        self.verify = verify
        try:
            self._f = h5py.File(self.path, "r")
        except (OSError, ValueError) as exc:
            raise BundleFormatError(
                f"{self.path}: cannot open the bundle ({exc})", hint="check the path; rebuild it with brachyprep build"
            ) from None
        try:
            _refuse(self.path, self._f)
            self.format_version = _attr_str(self._f.attrs["format_version"])
            self._walk = walk(self._f)
            if verify:
                self._trust()
        except BaseException:
            self._f.close()
            raise
        self._cache: dict[str, np.ndarray] = {}
        self._checked: set[str] = set()
        self._edge_recovery: EdgeRecovery | None = None
        self._fe_points: np.ndarray | None = None
        self._grads: np.ndarray | None = None  # the mesh tets' shape-function gradients (tag weights)

    def _fail(self, problems: list[str]) -> BundleFormatError:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        return BundleFormatError(
            f"{self.path}: {problems[0]}{more}",
            hint="the file is damaged or was altered; run brachyprep validate on it, rebuild it",
        )

    def _trust(self) -> None:
        problems = list(self._walk.problems)
        if not problems:
            problem = _digest_problem(self._f, self._walk, self.format_version)
            if problem:
                problems.append(problem)
        objects = {"/": self._f, **self._walk.groups, **self._walk.datasets}
        for p, obj in objects.items():
            entry, _ = match_entry(p)
            if entry is not None:
                problems.extend(_attribute_problems(p, obj, entry))
        if problems:
            raise self._fail(problems)

    def _check(self, path: str, ds, data: Any = None) -> None:
        """A whole dataset's SHA-256, finiteness and bounds (streamed once, or from ``data`` when it
        was read whole; later calls are free)."""
        if not self.verify or path in self._checked:
            return
        try:
            st = stream_digest(ds) if data is None else summarize(data)
        except OSError as exc:
            raise BundleFormatError(f"{self.path}: {path} is corrupt ({exc})", hint="rebuild the bundle") from None
        if st.sha256 != _attr_str(ds.attrs.get("sha256", "")):
            raise BundleFormatError(f"{self.path}: {path} fails its checksum", hint="the file is damaged; rebuild it")
        entry, _ = match_entry(path)
        problem = _value_problem(entry or {}, st)
        if problem:
            raise BundleFormatError(f"{self.path}: {path}: {problem}", hint="the file is damaged; rebuild it")
        self._checked.add(path)

    def __enter__(self) -> Bundle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def __contains__(self, path: str) -> bool:
        return path in self._walk.datasets or path in self._walk.groups

    def attrs(self, path: str = "/") -> dict:
        obj = self._f if path == "/" else (self._walk.groups.get(path) or self._walk.datasets.get(path))
        if obj is None:
            raise BundleFormatError(f"{self.path}: {path} is missing", hint="rebuild the bundle")
        return {k: (_attr_str(a) if isinstance(a, (bytes, str, np.bytes_)) else a) for k, a in obj.attrs.items()}

    def dataset(self, path: str):
        """The lazy h5py dataset at ``path``, its whole content checked first (see the class docstring)."""
        ds = self._walk.datasets.get(path)
        if ds is None:
            raise BundleFormatError(f"{self.path}: dataset {path} is missing", hint="rebuild the bundle")
        self._check(path, ds)
        return ds

    def read(self, path: str) -> np.ndarray:
        if path not in self._cache:
            ds = self._walk.datasets.get(path)
            if ds is None:
                raise BundleFormatError(f"{self.path}: dataset {path} is missing", hint="rebuild the bundle")
            try:
                data = ds[()]
            except OSError as exc:
                raise BundleFormatError(f"{self.path}: {path} is corrupt ({exc})", hint="rebuild the bundle") from None
            self._check(path, ds, data)
            if isinstance(data, bytes):
                data = data.decode()
            elif isinstance(data, np.ndarray) and data.dtype.kind == "O":
                data = np.array(
                    [d.decode() if isinstance(d, bytes) else d for d in data.reshape(-1)], dtype=object
                ).reshape(data.shape)
            self._cache[path] = data
        return self._cache[path]

    def json(self, path: str) -> dict:
        raw = self.read(path)
        return json.loads(raw.item() if isinstance(raw, np.ndarray) else raw)

    # convenience views (all in the scene frame, mm)
    @property
    def points(self) -> np.ndarray:
        return self.read("/VTKHDF/Points")

    @property
    def tets(self) -> np.ndarray:
        return self.read("/VTKHDF/Connectivity").reshape(-1, 4)

    @property
    def region(self) -> np.ndarray:
        return self.read("/VTKHDF/CellData/region")

    @property
    def region_names(self) -> list[str]:
        return [str(s) for s in self.read("/regions/names")]

    @property
    def element(self) -> str:
        """K's element: "tet4", "tet4-anp" or "tet10" (bundles before 1.2.0: "tet4")."""
        element = _attr_str(self.attrs("/fem").get("element", "tet4"))
        if element not in ELEMENTS:
            raise BundleFormatError(
                f"{self.path}: /fem element {element!r} is not one this reader knows ({', '.join(ELEMENTS)})",
                hint="use the brachyprep version that wrote the bundle, or rebuild it",
            )
        return element

    @property
    def tets10(self) -> np.ndarray | None:
        """(k, 10) the 10-node tets (element "tet10"; corners, then edge nodes n + j), else None."""
        return self.read("/fem/tets10") if self.element == "tet10" else None

    @property
    def fe_points(self) -> np.ndarray:
        """(N, 3) mm, the finite-element nodes: the mesh points, then (tet10) the edge midpoints (made once,
        read-only: the simulator asks for them at every TRUS frame)."""
        if self._fe_points is None:
            t10 = self.tets10
            P = self.points if t10 is None else _edge_node_points(self.points, t10)
            P = np.array(P, dtype=np.float64)
            P.flags.writeable = False
            self._fe_points = P
        return self._fe_points

    def edge_recovery(self) -> EdgeRecovery | None:
        """The map from corner to edge-node displacements (element "tet10"), else None (cached)."""
        if self.element != "tet10":
            return None
        if self._edge_recovery is None:
            self._edge_recovery = EdgeRecovery(self.K(), len(self.points))
        return self._edge_recovery

    def kinv_nodes(self) -> np.ndarray:
        """(c,) the nodes whose K^-1 columns are stored, in block order."""
        return self.read("/fem/kinv/nodes")

    def compliance(self, rows, cols) -> np.ndarray:
        """K^-1[dofs(rows), dofs(cols)] (mm/N), reading only those rows of the stored block.

        rows : any nodes (by symmetry a stored column's entries are also its row's).
        cols : nodes whose columns are stored (``kinv_nodes``); BundleFormatError otherwise.
        This is (K^-1)_01 / (K^-1)_11 of thesis 2.2: u_rows = compliance(rows, W) @ f_W.
        """
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        cols = np.asarray(cols, dtype=np.int64).reshape(-1)
        stored = self.kinv_nodes()
        where = {int(v): j for j, v in enumerate(stored)}
        missing = [int(c) for c in cols if int(c) not in where]
        if missing:
            raise BundleFormatError(
                f"{self.path}: K^-1 columns of nodes {missing[:5]} are not stored (mode "
                f"{self.attrs('/fem/kinv').get('mode')})",
                hint="rebuild with kinv.mode = 'full' or a larger kinv.reach",
            )
        rdofs = (3 * rows[:, None] + np.arange(3)).reshape(-1)
        cdofs = (3 * np.array([where[int(c)] for c in cols])[:, None] + np.arange(3)).reshape(-1)
        uniq, inv = np.unique(rdofs, return_inverse=True)
        try:
            block = self.dataset("/fem/kinv/block")[uniq, :]  # h5py wants increasing indices
        except OSError as exc:
            raise BundleFormatError(
                f"{self.path}: /fem/kinv/block is corrupt ({exc})", hint="rebuild the bundle"
            ) from None
        return np.asarray(block[inv][:, cdofs], dtype=np.float64)

    def tag_weights(self, s: int) -> np.ndarray:
        """(tr, tc, 4) float64 barycentric weights of slice s's tagged pixels in their tets (0 outside).

        Read from ``/tags/weights`` where the bundle stores them (format 1.x, or ``bundle.tag_weights =
        "stored"``), else derived from the tags, the mesh and the slice geometry: they are affine per tet
        and slice, and :func:`~brachyprep.runtime.geometry.slice_weights` is what the tag stage measured
        them with, so the two are bit for bit the same (``tests/test_tag.py``).  About 10 ms a slice on the
        sample (640 x 480).
        """
        if "/tags/weights" in self:
            return np.asarray(self.dataset("/tags/weights")[s], np.float64)
        from brachyprep.runtime.fem import shape_gradients
        from brachyprep.runtime.geometry import slice_weights

        if self._grads is None:
            self._grads = shape_gradients(self.points, self.tets)[0]
        stride = int(self.attrs("/tags")["stride"])
        spacing = np.asarray(self.read("/images/pixel_spacing"), float) * stride
        element = np.asarray(self.dataset("/tags/element")[s])
        z = float(self.read("/images/slice_z")[s])
        return slice_weights(
            self.points, self.tets, self._grads, element, z, self.read("/images/slice_offset")[s], tuple(spacing)
        )

    def K(self):
        """(3N, 3N) CSR the constrained stiffness (N/mm).  From format 3.0 the bundle stores its upper
        triangle (K is symmetric), and the lower is mirrored from it (:func:`~brachyprep.runtime.fem.mirror_upper`:
        bit for bit the matrix the kinv stage solved with); 1.x and 2.x store the whole matrix."""
        import scipy.sparse as sp

        shape = tuple(int(s) for s in self.attrs("/fem/K")["shape"])
        K = sp.csr_matrix(
            (self.read("/fem/K/data"), self.read("/fem/K/indices"), self.read("/fem/K/indptr")), shape=shape
        )
        if (_major(self.format_version) or 0) >= K_UPPER_FROM:
            from brachyprep.runtime.fem import mirror_upper

            K = mirror_upper(K)
        return K


#: the elements this reader knows
ELEMENTS = ("tet4", "tet4-anp", "tet10")


def _edge_node_points(points: np.ndarray, tets10: np.ndarray) -> np.ndarray:
    """(N, 3) the corners, then each edge node at its edge's midpoint (VTK tet10 edge order)."""
    from brachyprep.runtime.fem import TET10_EDGES

    n = len(points)
    out = np.empty((int(tets10.max()) + 1, 3))
    out[:n] = points
    for j, (a, b) in enumerate(TET10_EDGES):
        out[tets10[:, 4 + j]] = 0.5 * (points[tets10[:, a]] + points[tets10[:, b]])
    return out


class EdgeRecovery:
    """Edge-node displacements of a 10-node model from its corner displacements.

    The edge nodes carry no load (forces act on corners), so K's edge rows give
    K_ee u_e + K_ec u_c = 0, u_e = -K_ee^-1 K_ec u_c: exact, not an interpolation.  K_ee (the
    edge-node block, fixed edge nodes' rows identity) is factorised once (sparse LU), then each
    call is one sparse solve (milliseconds on the sample).
    """

    def __init__(self, K, n_corners: int):
        import scipy.sparse.linalg as spla

        self.n = int(n_corners)
        Kc = K.tocsr()
        e = slice(3 * self.n, K.shape[0])
        self._K_ec = Kc[e, : 3 * self.n].tocsr()
        self._lu = spla.splu(
            Kc[e, e].tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )

    def edges(self, u_corners: np.ndarray) -> np.ndarray:
        """(3(N - n), m) the edge nodes' displacements from (3n, m) corner displacement columns (m fields
        at once, ``tol.edge_recovery_slab`` columns a solve, so the temporaries stay small)."""
        U = np.asarray(u_corners, float)
        out = np.empty((self._K_ec.shape[0], U.shape[1]), order="F")  # columns are what callers gather
        step = max(1, tol.edge_recovery_slab)
        for j in range(0, U.shape[1], step):
            out[:, j : j + step] = -self._lu.solve(np.asarray(self._K_ec @ U[:, j : j + step]))
        return out

    def __call__(self, u_corners: np.ndarray) -> np.ndarray:
        """(N, 3) all nodes' displacements (mm) from the (n, 3) corners' (or (n, 3, m) for m fields)."""
        u = np.asarray(u_corners, float)
        flat = u.reshape(3 * self.n, -1)
        ue = self.edges(flat)
        out = np.concatenate([flat, ue.reshape(-1, flat.shape[1])])
        return out.reshape((-1,) + u.shape[1:])


def open_bundle(path: str | Path, *, verify: bool = True) -> Bundle:
    """Open a bundle for reading (see :class:`Bundle`); BundleFormatError if it is not one this reader accepts."""
    return Bundle(path, verify=verify)
