"""Content-addressed artifact store for stage results.

An entry is one file ``<root>/<stage>/<key>.art``::

    b"BPCACHE1" | sha256(payload) (32 bytes) | len(payload) (8 bytes, little endian) | payload

where ``payload`` is the pickled artifact.  Writes go to a temporary file in the
same folder and are renamed into place, so a reader sees a whole entry or none.
A truncated or corrupted entry (bad magic, wrong length, checksum mismatch,
unpicklable) is reported, deleted and treated as a miss, never served.

The cache holds only artifacts this process (or an earlier build on this
machine) wrote; it is not a format for exchange, so pickle is acceptable here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import pickle
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from brachyprep.runtime.errors import CacheError

__all__ = ["ArtifactStore", "CachedArtifact", "artifact_digest", "freeze"]

log = logging.getLogger(__name__)

_MAGIC = b"BPCACHE1"
_HEADER = struct.Struct("<8s32sQ")


@dataclass(frozen=True)
class CachedArtifact:
    value: Any
    digest: str  # sha256 hex of the pickled payload: the artifact's content hash


def freeze(value: Any) -> Any:
    """Make every numpy array inside an artifact read-only, in place, and return the artifact.

    Artifacts are frozen dataclasses, but their arrays would still be writable: a stage that changed
    its input in place would change the value the cache (and every other consumer) holds.  Walks
    dataclasses, tuples, lists, dicts and scipy sparse matrices.
    """
    seen: set[int] = set()

    def walk(v: Any) -> None:
        if id(v) in seen:
            return
        seen.add(id(v))
        if isinstance(v, np.ndarray):
            v.flags.writeable = False
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            for f in dataclasses.fields(v):
                walk(getattr(v, f.name))
        elif isinstance(v, (tuple, list)):
            for x in v:
                walk(x)
        elif isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif hasattr(v, "tocsr") and hasattr(v, "data"):  # scipy.sparse
            for name in ("data", "indices", "indptr", "row", "col", "offsets"):
                arr = getattr(v, name, None)
                if isinstance(arr, np.ndarray):
                    arr.flags.writeable = False

    walk(value)
    return value


def _dumps(value: Any) -> bytes:
    return pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)


def artifact_digest(value: Any) -> str:
    """Content hash of an artifact (sha256 hex of its pickle)."""
    return hashlib.sha256(_dumps(value)).hexdigest()


class ArtifactStore:
    """A folder of content-addressed stage artifacts."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / f"{key}.art"

    def load(self, stage: str, key: str) -> CachedArtifact | None:
        """The verified entry, or None (missing or corrupt; corrupt ones are removed)."""
        path = self.path(stage, key)
        try:
            blob = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.warning("cache entry %s unreadable (%s); rebuilding", path, exc)
            return None
        problem = None
        if len(blob) < _HEADER.size:
            problem = "truncated header"
        else:
            magic, digest, length = _HEADER.unpack_from(blob)
            payload = blob[_HEADER.size :]
            if magic != _MAGIC:
                problem = "bad magic"
            elif len(payload) != length:
                problem = f"truncated payload ({len(payload)} of {length} bytes)"
            elif hashlib.sha256(payload).digest() != digest:
                problem = "checksum mismatch"
        if problem is None:
            try:
                value = pickle.loads(payload)
            except Exception as exc:  # noqa: BLE001 - any unpickling failure means a stale entry
                problem = f"cannot unpickle ({type(exc).__name__}: {exc})"
        if problem is not None:
            log.warning("cache entry %s is corrupt (%s); deleting and rebuilding", path, problem)
            try:
                path.unlink()
            except OSError:
                pass
            return None
        return CachedArtifact(value=freeze(value), digest=digest.hex())

    def save(self, stage: str, key: str, value: Any) -> CachedArtifact:
        """Store ``value`` atomically and return it (its arrays made read-only) with its content hash."""
        payload = _dumps(freeze(value))
        digest = hashlib.sha256(payload).digest()
        path = self.path(stage, key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{key}.", suffix=".tmp", dir=path.parent)
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(_HEADER.pack(_MAGIC, digest, len(payload)))
                    fh.write(payload)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, path)
            except BaseException:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
                raise
        except OSError as exc:
            raise CacheError(
                f"cannot write cache entry {path}: {exc}", hint="use --cache-dir on a writable disk"
            ) from None
        return CachedArtifact(value=value, digest=digest.hex())
