"""Content-addressed artifact store for stage results.

An entry is one file ``<root>/<stage>/<key>.art``::

    b"BPCACHE3" | sha256(pickle) (32 bytes) | HMAC-SHA256(cache key, stage NUL key NUL sha256) (32 bytes)
                | len(payload) (8 bytes, little endian) | payload

where ``pickle`` is the pickled artifact (its sha256 is the artifact's content hash, which later
stages' keys hold) and ``payload`` that pickle zlib-compressed at ``tol.cache_zlib_level`` (level 1:
the sample's cache 36.2 -> 20.4 MiB with no measurable change in a cold build,
``benchmarks/results_cache.md``).  Until 0.2.0 (``BPCACHE2``) the payload was the pickle itself;
such entries are misses (bad magic) and are rebuilt.  Writes go to a temporary file in the
same folder (``.<key>.<random>.<pid>.tmp``) and are renamed into place, so a reader sees a whole entry
or none; a temporary whose writer is gone (killed mid-write) and that is an hour old is removed by the next
save there.
While a build makes an entry it holds the entry's lock (:meth:`ArtifactStore.claim`: a
:class:`~brachyprep.pipeline.engine.fsutil.FileLock` ``<stage>/.<key>.lock``), so a second build that
needs the same entry (two workers of a cohort sharing the cache, two patients with the same files) waits
for it and reuses it instead of making it again; a killed holder's lock goes with its process.
A truncated or corrupted entry (bad magic, wrong length, checksum mismatch,
unpicklable) is reported, deleted and treated as a miss, never served.

A cache folder may be shared (``--cache-dir``), so an entry is not trusted for being there:

- **authenticated**: the HMAC is keyed by a secret that is not in the cache folder (a per-user
  file, ``~/.config/brachyprep/cache.key``, made on first use with mode 0600; ``BRACHYPREP_CACHE_KEY``
  names another file, e.g. one a team shares).  An entry someone without the key wrote or changed
  (K^-1 x 3 with a recomputed checksum) fails it and is rebuilt.  The HMAC binds the entry to its
  stage and key, so entries cannot be swapped between slots either;
- **not executable**: payloads are unpickled by :class:`_ArtifactUnpickler`, which resolves only
  dataclass and enum types, numpy's array/dtype reconstructors and scipy.sparse matrix types, and
  imports nothing new: a payload naming ``os.system`` (or anything else) is refused and rebuilt.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import hmac
import io
import logging
import os
import pickle
import secrets
import struct
import sys
import tempfile
import time
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from brachyprep.pipeline.engine.fsutil import NO_LOCK_ERRNOS, FileLock, remove_stale_temporaries
from brachyprep.runtime.errors import CacheError
from brachyprep.runtime.tolerances import tol

__all__ = ["ArtifactStore", "CachedArtifact", "artifact_digest", "freeze", "cache_key", "KEY_ENV"]

log = logging.getLogger(__name__)

_MAGIC = b"BPCACHE3"
_HEADER = struct.Struct("<8s32s32sQ")
#: the environment variable naming the cache key file
KEY_ENV = "BRACHYPREP_CACHE_KEY"
_KEY_BYTES = 32
#: seconds after which a cache temporary of a dead process is removed
STALE_TEMPORARY_AGE = 3600.0
_process_key: bytes | None = None
_keys: dict[Path, bytes] = {}  # key file -> its key, read once per process

#: what a cache payload may name besides dataclass/enum types: numpy's and scipy's reconstructors
_ALLOWED = {
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.multiarray", "scalar"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "slice"),
    ("collections", "OrderedDict"),
}


class _ArtifactUnpickler(pickle.Unpickler):
    """Resolves only the names an artifact needs (see the module docstring); never imports a module."""

    def find_class(self, module: str, name: str) -> Any:
        mod = sys.modules.get(module)
        obj = getattr(mod, name, None) if mod is not None and "." not in name else None
        if obj is not None and (module, name) in _ALLOWED:
            return obj
        if isinstance(obj, type):
            if dataclasses.is_dataclass(obj) or issubclass(obj, enum.Enum):
                return obj
            if module.startswith("scipy.sparse"):
                import scipy.sparse as sp

                if issubclass(obj, (sp.spmatrix, sp.sparray)):
                    return obj
        raise pickle.UnpicklingError(f"refused: the payload names {module}.{name}, which no artifact holds")


def _loads(payload: bytes) -> Any:
    return _ArtifactUnpickler(io.BytesIO(payload)).load()


def _key_path() -> Path:
    env = os.environ.get(KEY_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "brachyprep" / "cache.key"


def cache_key() -> bytes:
    """The secret that authenticates cache entries (see the module docstring); made on first use.

    If it can be neither read nor made (a read-only home), a per-process key is used with a warning:
    the cache then serves only entries this process wrote.
    """
    global _process_key
    path = _key_path()
    if path in _keys:
        return _keys[path]
    try:
        _keys[path] = _read_or_make_key(path)
        return _keys[path]
    except OSError as exc:
        if _process_key is None:
            log.warning(
                "cache key %s cannot be read or made (%s): cached stages from earlier builds will be rebuilt; "
                "set %s to a writable file",
                path,
                exc,
                KEY_ENV,
            )
            _process_key = secrets.token_bytes(_KEY_BYTES)
        return _process_key


def _read_or_make_key(path: Path) -> bytes:
    try:
        key = path.read_bytes()
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:  # another build made it just now
            return _read_or_make_key(path)
        with os.fdopen(fd, "wb") as fh:
            fh.write(secrets.token_bytes(_KEY_BYTES))
        key = path.read_bytes()
    if len(key) < 16:
        raise OSError(f"{path} holds {len(key)} bytes, too short for a key")
    return key


def _mac(key: bytes, stage: str, slot: str, digest: bytes) -> bytes:
    return hmac.new(key, stage.encode() + b"\0" + slot.encode() + b"\0" + digest, hashlib.sha256).digest()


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
            magic, digest, mac, length = _HEADER.unpack_from(blob)
            payload = blob[_HEADER.size :]
            if magic != _MAGIC:
                problem = "bad magic (another format version)"
            elif len(payload) != length:
                problem = f"truncated payload ({len(payload)} of {length} bytes)"
            elif not hmac.compare_digest(mac, _mac(cache_key(), stage, key, digest)):
                problem = "not authenticated (written without this cache's key, or altered)"
            else:
                try:
                    payload = zlib.decompress(payload)
                except zlib.error as exc:
                    problem = f"cannot decompress ({exc})"
                else:
                    if hashlib.sha256(payload).digest() != digest:
                        problem = "checksum mismatch"
        if problem is None:
            try:
                value = _loads(payload)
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

    @contextmanager
    def claim(self, stage: str, key: str) -> Iterator[bool]:
        """Hold the lock of entry (stage, key) while the caller makes it; yields whether another process
        held it first (it was making the same entry: load again before making it).  Waits, polling every
        ``tol.cache_lock_poll_s``, as long as the holder lives.  Where the file system has no locks the
        caller goes ahead unlocked (entries stay atomic: two makers only do the work twice)."""
        folder = self.root / stage
        lock = FileLock(folder / f".{key}.lock")
        waited = False
        made_root = not self.root.exists()
        while True:
            try:
                folder.mkdir(parents=True, exist_ok=True)
                holder = lock.try_acquire()
            except FileNotFoundError:  # another build's clean-up removed the empty folder just now
                continue
            except OSError as exc:
                if exc.errno in NO_LOCK_ERRNOS:
                    log.debug("cache %s: no file locks (%s); making %s unlocked", self.root, exc, stage)
                    yield waited
                    return
                raise CacheError(
                    f"cannot lock cache entry {folder / key}: {exc}", hint="use --cache-dir on a writable disk"
                ) from None
            if holder is None:
                break
            if not waited:
                log.info("stage %s: waiting for %s, which is making the same result", stage, holder)
            waited = True
            time.sleep(tol.cache_lock_poll_s)
        try:
            yield waited
        finally:
            lock.release()
            # a stage that failed leaves no empty folders behind (a refused build writes only build.json)
            for empty in (folder, self.root) if made_root else (folder,):
                try:
                    empty.rmdir()
                except OSError:
                    break

    def save(self, stage: str, key: str, value: Any) -> CachedArtifact:
        """Store ``value`` atomically and return it (its arrays made read-only) with its content hash."""
        pickled = _dumps(freeze(value))
        digest = hashlib.sha256(pickled).digest()
        payload = zlib.compress(pickled, tol.cache_zlib_level)
        del pickled
        path = self.path(stage, key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # a writer killed mid-entry leaves its temporary (an hour old at least: the folder may be shared
            # with other machines, whose PIDs look dead here)
            remove_stale_temporaries(path.parent, ".*.tmp", min_age=STALE_TEMPORARY_AGE)
            fd, tmp = tempfile.mkstemp(prefix=f".{key}.", suffix=f".{os.getpid()}.tmp", dir=path.parent)
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(_HEADER.pack(_MAGIC, digest, _mac(cache_key(), stage, key, digest), len(payload)))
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
