"""Trust checks on a bundle file that need no data read: structure, attribute sizes, declared sizes.

A bundle is an HDF5 file someone else may have made.  HDF5 can make a file read other files
(external links, external raw storage, virtual datasets), declare datasets far larger than the
bytes it holds (unallocated storage, read back as fill values) and nest groups without end.  Before
:func:`~brachyprep.runtime.bundle.validate` or :class:`~brachyprep.runtime.bundle.Bundle` reads a
value, :func:`walk` visits every link once and reports:

- a link that is not a hard link (soft, external or user-defined): the writer makes none;
- a virtual dataset, or a dataset with external raw storage (its bytes live in another file);
- a dataset whose declared size cannot come from the bytes stored for it: more than
  ``tol.bundle_max_compression`` times its stored bytes (deflate cannot exceed ~1032:1), or a
  contiguous dataset storing fewer bytes than it declares;
- an attribute larger than ``tol.bundle_max_attribute_bytes``;
- more than ``tol.bundle_max_objects`` objects or nesting deeper than ``tol.bundle_max_depth``
  (the walk stops there, so a crafted file cannot make it slow).

Also here: :func:`attributes_digest` (the SHA-256 over every attribute, stored in the root attribute
``attributes_sha256``), :func:`stream_digest` (a dataset's ``sha256`` computed in row blocks, so
checking K^-1 or the tag weights never holds more than ``tol.bundle_stream_bytes`` at once), and
:func:`range_problem` (values against the layout's ``minimum`` / ``maximum`` bounds), and
:func:`content_digest` (what two builds of one patient share: every dataset's stored ``sha256`` but the
records that hold times).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from brachyprep.runtime.tolerances import tol

__all__ = [
    "Walk",
    "walk",
    "attributes_digest",
    "content_digest",
    "CONTENT_EXCLUDED",
    "stream_digest",
    "range_problem",
    "summarize",
    "ATTRIBUTES_DIGEST",
]

#: the root attribute holding :func:`attributes_digest` (format 1.4.0 and later)
ATTRIBUTES_DIGEST = "attributes_sha256"


#: datasets left out of :func:`content_digest`: they hold when and where the bundle was written (the
#: build's stage times, the report's time) besides what they describe
CONTENT_EXCLUDED = ("/provenance/record_json", "/quality/report_json")


def content_digest(path: Any) -> str:
    """SHA-256 over (path, stored ``sha256``) of every dataset :func:`walk` finds in the bundle at ``path``
    except :data:`CONTENT_EXCLUDED`, and over the problems it reports: equal for two builds of the same
    inputs, scene and code, wherever and whenever they ran (the file's own hash is not: the provenance
    holds its times).  Reads no data, so it trusts the stored checksums (``validate`` verifies them)."""
    import h5py

    with h5py.File(path, "r") as f:
        w = walk(f)
        parts = [f"{p}\0{ds.attrs.get('sha256', '')}" for p, ds in w.datasets.items() if p not in CONTENT_EXCLUDED]
    return hashlib.sha256("\n".join(sorted(parts) + w.problems).encode()).hexdigest()


@dataclass
class Walk:
    """What :func:`walk` found: objects by path (groups and datasets) and the problems, one line each."""

    groups: dict[str, Any] = field(default_factory=dict)
    datasets: dict[str, Any] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)


def _link_kind(group, name: str) -> str:
    import h5py

    link = group.get(name, getlink=True)
    if isinstance(link, h5py.HardLink):
        return "hard"
    if isinstance(link, h5py.SoftLink):
        return f"a soft link to {link.path}"
    if isinstance(link, h5py.ExternalLink):
        return f"an external link to {link.filename}:{link.path}"
    return "a user-defined link"


def _dataset_problem(ds) -> str | None:
    """Why a dataset's bytes cannot be trusted without reading them, or None."""
    if ds.is_virtual:
        return "is a virtual dataset (its values come from other files)"
    dcpl = ds.id.get_create_plist()
    if dcpl.get_external_count() > 0:
        name = dcpl.get_external(0)[0]
        return f"stores its bytes in an external file ({name.decode(errors='replace')})"
    if ds.dtype.kind not in "biufcSUO" or ds.dtype.fields is not None:
        return f"has dtype {ds.dtype}, which no bundle dataset has"
    declared = int(np.prod(ds.shape, dtype=np.float64)) * ds.dtype.itemsize if ds.shape else ds.dtype.itemsize
    stored = ds.id.get_storage_size()
    if ds.dtype.kind == "O" or declared == 0:
        return None  # variable-length strings live in the global heap; their size is checked when read
    if ds.chunks is None and not ds.compression and stored < declared:
        return f"declares {declared} bytes but stores {stored}"
    if declared > tol.bundle_max_compression * max(stored, 1):
        return f"declares {declared} bytes, more than {tol.bundle_max_compression:g} x the {stored} bytes it stores"
    return None


def _attribute_size_problems(path: str, obj, out: list[str]) -> None:
    for name in obj.attrs:
        size = obj.attrs.get_id(name).get_storage_size()
        if size > tol.bundle_max_attribute_bytes:
            out.append(f"{path}: attribute {name} holds {size} bytes (at most {tol.bundle_max_attribute_bytes})")


def walk(f) -> Walk:
    """Visit every link of an open h5py File once, without reading any dataset (see the module docstring)."""
    import h5py

    w = Walk()
    _attribute_size_problems("/", f, w.problems)
    stack: list[tuple[str, Any, int]] = [("/", f, 0)]
    count = 0
    while stack:
        gpath, group, depth = stack.pop()
        for name in group:
            path = gpath.rstrip("/") + "/" + name
            count += 1
            if count > tol.bundle_max_objects:
                w.problems.append(
                    f"more than {tol.bundle_max_objects} objects (no bundle has so many); not read further"
                )
                return w
            kind = _link_kind(group, name)
            if kind != "hard":
                w.problems.append(f"{path}: is {kind} (a bundle holds only its own objects)")
                continue
            obj = group[name]
            _attribute_size_problems(path, obj, w.problems)
            if isinstance(obj, h5py.Group):
                if depth + 1 >= tol.bundle_max_depth:
                    w.problems.append(
                        f"{path}: groups nested deeper than {tol.bundle_max_depth} levels; not read further"
                    )
                    continue
                w.groups[path] = obj
                stack.append((path, obj, depth + 1))
            elif isinstance(obj, h5py.Dataset):
                problem = _dataset_problem(obj)
                if problem:
                    w.problems.append(f"{path}: {problem}")
                else:
                    w.datasets[path] = obj
            else:
                w.problems.append(f"{path}: is a committed datatype (no bundle has one)")
    return w


def _attr_digest_value(value: Any) -> bytes:
    from brachyprep.runtime.bundle import sha256_of

    return sha256_of(value).encode()


def attributes_digest(f, w: Walk | None = None) -> str:
    """SHA-256 over every attribute of the file (paths sorted, names sorted), the root's
    ``attributes_sha256`` itself left out.  Each attribute adds ``path NUL name NUL sha256_of(value) NUL``."""
    w = walk(f) if w is None else w
    h = hashlib.sha256()
    objects = {"/": f, **w.groups, **w.datasets}
    for path in sorted(objects):
        obj = objects[path]
        for name in sorted(obj.attrs):
            if path == "/" and name == ATTRIBUTES_DIGEST:
                continue
            h.update(path.encode() + b"\0" + name.encode() + b"\0" + _attr_digest_value(obj.attrs[name]) + b"\0")
    return h.hexdigest()


@dataclass
class Streamed:
    """A dataset's ``sha256`` (as :func:`~brachyprep.runtime.bundle.sha256_of`) and value summary, from row blocks."""

    sha256: str
    nonfinite: int = 0
    minimum: float = np.inf
    maximum: float = -np.inf


def stream_digest(ds) -> Streamed:
    """Hash a numeric dataset in row blocks of at most ``tol.bundle_stream_bytes`` (strings: whole).

    Raises OSError when HDF5 cannot read a chunk (fletcher32 mismatch, bad compression).
    """

    from brachyprep.runtime.bundle import numeric_hasher

    if ds.dtype.kind in "OSU" or ds.ndim == 0:
        return summarize(ds[()])
    h, dt = numeric_hasher(ds.dtype)
    out = Streamed("")
    row_bytes = max(1, int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize)
    step = max(1, tol.bundle_stream_bytes // row_bytes)
    for start in range(0, ds.shape[0], step):
        block = ds[start : start + step]
        h.update(np.ascontiguousarray(block, dtype=dt).tobytes())
        if block.size and block.dtype.kind in "fiub":
            _summarize(out, block)
    out.sha256 = h.hexdigest()
    return out


def summarize(data: Any) -> Streamed:
    """:func:`stream_digest`'s result for values already read whole."""
    from brachyprep.runtime.bundle import sha256_of

    out = Streamed(sha256_of(data))
    arr = np.asarray(data)
    if arr.dtype.kind in "fiub" and arr.size:
        _summarize(out, arr)
    return out


def _summarize(out: Streamed, block: np.ndarray) -> None:
    if block.dtype.kind == "f":
        finite = np.isfinite(block)
        out.nonfinite += int(block.size - np.count_nonzero(finite))
        block = block[finite]
        if not block.size:
            return
    out.minimum = min(out.minimum, float(block.min()))
    out.maximum = max(out.maximum, float(block.max()))


def range_problem(spec: dict, lo: float, hi: float) -> str | None:
    """Whether values spanning [lo, hi] meet a layout entry's ``minimum`` / ``maximum`` /
    ``exclusiveMinimum`` / ``exclusiveMaximum`` (JSON Schema's words); a message, or None."""
    if "minimum" in spec and lo < spec["minimum"]:
        return f"value {lo:g} below the minimum {spec['minimum']:g}"
    if "exclusiveMinimum" in spec and lo <= spec["exclusiveMinimum"]:
        return f"value {lo:g} not above {spec['exclusiveMinimum']:g}"
    if "maximum" in spec and hi > spec["maximum"]:
        return f"value {hi:g} above the maximum {spec['maximum']:g}"
    if "exclusiveMaximum" in spec and hi >= spec["exclusiveMaximum"]:
        return f"value {hi:g} not below {spec['exclusiveMaximum']:g}"
    return None
