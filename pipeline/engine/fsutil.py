"""File output that fails cleanly: atomic writes (a temporary file beside the target, then a rename),
writability and free-space checks, a lock per output folder, and clean-up of temporaries that a killed
process left.  Every failure is an :class:`~brachyprep.runtime.errors.OutputError` (exit 2) naming the
path and the fix."""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import platform
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from brachyprep.runtime.errors import OutputError

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_path",
    "sha256_file",
    "ensure_writable",
    "check_free_space",
    "output_error",
    "FolderLock",
    "FileLock",
    "NO_LOCK_ERRNOS",
    "pid_alive",
    "exit_with_parent",
    "finite",
    "FS_ERRNOS",
    "remove_stale_temporaries",
]

log = logging.getLogger(__name__)

#: OSError numbers that are the environment's fault, not brachyprep's: reported as OutputError
FS_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.ENOTDIR, errno.EISDIR}
#: the lock file a build holds in its output folder
LOCK_NAME = ".brachyprep.lock"
#: free space kept beyond an output's estimated size (bytes)
FREE_SPACE_MARGIN = 16 << 20


def output_error(exc: OSError, path: Path | str, what: str) -> OutputError:
    """An OutputError for an OSError met writing ``what`` at ``path`` (the fix depends on the errno)."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = "free disk space there, or write elsewhere with -o"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        hint = "choose a writable folder with -o (or --cache-dir)"
    else:
        hint = "check the path"
    return OutputError(f"cannot write the {what} in {path}: {exc.strerror or exc}", hint=hint)


def ensure_writable(folder: Path, what: str, *, create: bool = True) -> Path:
    """Make ``folder`` (and its parents) and prove a file can be made in it (root ignores permission
    bits, so this writes one); OutputError otherwise.  ``create=False`` probes the nearest existing
    folder on its path instead, making nothing."""
    folder = Path(folder)
    try:
        if create:
            folder.mkdir(parents=True, exist_ok=True)
        where = folder
        while not where.exists() and where != where.parent:
            where = where.parent
        fd, probe = tempfile.mkstemp(prefix=".brachyprep-probe.", dir=where)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise output_error(exc, folder, what) from None
    return folder


def check_free_space(folder: Path, need: int, what: str) -> None:
    """OutputError unless ``folder``'s file system has ``need`` bytes free plus a margin.  (HDF5 does not
    survive a full disk: after ENOSPC it can crash the process, so the bundle is refused up front.)"""
    free = shutil.disk_usage(folder).free
    if free < need + FREE_SPACE_MARGIN:
        raise OutputError(
            f"not enough free space for the {what} in {folder}: about {(need + FREE_SPACE_MARGIN) / 2**20:.0f} MB "
            f"needed, {free / 2**20:.0f} MB free",
            hint="free disk space there, or write elsewhere with -o",
        )


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists, owned by someone else
    return True


#: flock errors that mean the file system has no locks (an NFS mount without lockd, some FUSE mounts)
NO_LOCK_ERRNOS = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


def exit_with_parent(poll_s: float = 1.0) -> None:
    """End this process (``os._exit(1)``) once its parent is gone: a daemon thread looks every ``poll_s``
    seconds.  For children nothing else ends when their parent is killed: the mesher's fork child (an idle
    pool child waits for its next task on a pipe it holds itself) and a cohort's non-daemonic Dask
    workers, which would otherwise build on and keep the parent's stdout and stderr open."""
    import threading
    import time

    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="brachyprep-parent-watch").start()


class FileLock:
    """An exclusive ``fcntl.flock`` on the file at ``path``, which holds ``host pid`` while locked and is
    removed on release.

    The kernel releases a flock when its process dies, so a killed holder never leaves a stale lock: the
    file it leaves is locked by no one.  (On NFS, Linux maps flock onto the server's byte-range locks, so
    holders on other machines see it too; the server drops a dead client's locks when its lease ends.)
    After locking, the file must still be the one at the path (a holder that just finished may have
    removed it in between), else the lock is taken again.  Without ``fcntl`` (not POSIX) nothing is
    locked (documented).
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fd: int | None = None

    def try_acquire(self) -> str | None:
        """Lock without waiting: None when locked, else what the holder wrote ("host pid", or "unknown").
        OSError when the file cannot be opened or the file system has no locks (``NO_LOCK_ERRNOS``)."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return None
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                try:
                    holder = os.pread(fd, 256, 0).decode(errors="replace").strip() or "unknown"
                finally:
                    os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                    return holder
                raise
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # locked a file its last holder just removed: lock the current one
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{platform.node()} {os.getpid()}\n".encode(), 0)
        self._fd = fd
        return None

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                self.path.unlink()  # while still locked, so no one can have locked this file meanwhile
            os.close(self._fd)
            self._fd = None


class FolderLock:
    """An exclusive lock on an output folder for one build: ``OUT/.brachyprep.lock`` (a :class:`FileLock`)
    holds the host and PID while the build runs and is removed after it; a second build into the same
    folder is refused with the holder's host and PID."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._lock = FileLock(self.path)

    def __enter__(self) -> FolderLock:
        try:
            holder = self._lock.try_acquire()
        except OSError as exc:
            if exc.errno in NO_LOCK_ERRNOS:
                log.warning(
                    "%s: the file system has no locks (%s); two builds into it would not be stopped", self.folder, exc
                )
                return self
            raise output_error(exc, self.folder, "build lock") from None
        if holder is not None:
            raise OutputError(
                f"{self.folder} is being written by another brachyprep process ({_holder_words(holder)})",
                hint="wait for it to finish, or build into another folder with -o",
            )
        return self

    def __exit__(self, *exc) -> None:
        self._lock.release()


def _holder_words(holder: str) -> str:
    """ "host pid" (or a bare pid, as locks before 0.3 held) -> "pid N on host H"."""
    parts = holder.split()
    if len(parts) == 2:
        return f"pid {parts[1]} on {parts[0]}"
    return f"pid {holder}"


def remove_stale_temporaries(folder: Path, pattern: str, *, min_age: float = 0.0) -> int:
    """Remove files matching ``pattern`` in ``folder`` whose writer (the PID in the name's second-to-last
    dot-separated field) is gone and that were last written ``min_age`` seconds ago or more; returns how
    many.  Names without a PID are left alone.  (A folder shared between machines, such as a cache on
    NFS, sees other hosts' PIDs as dead: its callers pass a ``min_age`` no write lasts.)"""
    import time

    removed = 0
    now = time.time()
    for p in Path(folder).glob(pattern):
        try:
            pid = int(p.name.split(".")[-2])
            age = now - p.stat().st_mtime
        except (ValueError, IndexError, OSError):
            continue
        if pid != os.getpid() and age >= min_age and not pid_alive(pid):
            with contextlib.suppress(OSError):
                p.unlink()
                removed += 1
                log.info("removed %s, left by an interrupted process (pid %d)", p, pid)
    return removed


def _file_mode() -> int:
    """rw for everyone the umask allows (mkstemp's files are owner-only)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(target: Path) -> Iterator[Path]:
    """Yield a temporary path in ``target``'s folder; on success rename it onto ``target``.

    On any exception the temporary file is removed and ``target`` is untouched,
    so readers only ever see the previous complete file or the new one.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".{os.getpid()}.part", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, _file_mode())
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def atomic_write_bytes(target: Path, data: bytes) -> Path:
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(target)


def atomic_write_text(target: Path, text: str) -> Path:
    return atomic_write_bytes(target, text.encode("utf-8"))


def finite(v):
    """``v`` with every non-finite float made None, through dicts, lists and tuples: JSON has no Infinity
    or NaN (Python writes them, and strict readers such as a browser's ``JSON.parse`` or ``jq`` refuse the
    file).  A stage's summary says "not measured" with it (the tile stage's distance at a contoured plane
    its surface misses was ``Infinity`` in ``build.json``)."""
    import math

    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    return v


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file's bytes."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            block = fh.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()
