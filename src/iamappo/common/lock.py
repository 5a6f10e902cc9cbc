"""One writer per run directory: an exclusive lock that a crash can never leave behind.

Every writer takes the lock of the directory it writes before it writes anything there:
:class:`~iamappo.common.run.Run` (every training stage), the evaluation and report writers, and
``pipeline.reproduce.Pipeline`` (the run root, and each stage while it runs). A second process
that wants to write the same directory is refused at once with a
:class:`~iamappo.common.errors.LockError` naming the holder's PID. Readers (loading an artifact,
evaluating, rendering, plotting) never take it.

The lock is ``fcntl.flock`` on ``DIR/.lock`` (:data:`LOCK`), which holds the PID of the process
that took it last. The OS drops a flock when its holder exits, however it exits, so a process
killed with SIGKILL leaves a lock file but never a held lock, and nothing stale to clean up.

Within one process the lock is re-entrant: taking a lock that the process holds again does
nothing. A lock is per directory, so a process that holds a run root can take the lock of each
stage directory under it. :func:`hold` keeps a lock until the process exits (or
:func:`release`); :func:`holding` gives back on leaving its block only what it took. Locks are
held per process, not per thread: one process writes a directory from one thread at a time.
POSIX only (``fcntl``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

from iamappo.common.errors import LockError

LOCK = ".lock"
"""The lock file's name inside the directory it locks."""

_held: dict[str, int] = {}
"""The locks this process holds: the directory's real path -> the lock file's descriptor."""


def _key(directory: str | Path) -> str:
    """The name a directory's lock is held under: its real path (every spelling, one lock)."""
    return os.path.realpath(directory)


def is_held(directory: str | Path) -> bool:
    """Whether this process holds the lock of ``directory`` (and its lock file is still there:
    a lock whose directory was deleted or replaced locks nothing any more)."""
    key = _key(directory)
    fd = _held.get(key)
    if fd is None:
        return False
    try:
        now, mine = os.stat(os.path.join(key, LOCK)), os.fstat(fd)
    except OSError:
        return False
    return (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino)


def hold(directory: str | Path) -> None:
    """Take the exclusive lock of ``directory`` (created if missing) for the rest of this
    process; do nothing if this process holds it already.

    Raises LockError at once, without waiting, if another process holds it: the message names
    the directory and the holder's PID.
    """
    key = _key(directory)
    if is_held(key):
        return
    release(key)  # a lock whose lock file is gone: take the new file's
    Path(key).mkdir(parents=True, exist_ok=True)
    path = os.path.join(key, LOCK)
    for _ in range(10):  # the lock file may be replaced between open and flock: lock it again
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise LockError(
                    f"{directory} is in use by process {_holder(path)}, which is writing it "
                    f"(lock file {path}): wait for it to finish or stop it, or choose another "
                    "directory"
                ) from None
            raise LockError(
                f"cannot lock {path} ({os.strerror(err.errno or 0)}): use a directory on a file "
                "system with locks (flock)"
            ) from err
        _held[key] = fd
        if is_held(key):
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return
        del _held[key]
        os.close(fd)
    raise LockError(f"cannot lock {path}: the lock file keeps being replaced")


def release(directory: str | Path) -> None:
    """Give back the lock of ``directory`` if this process holds it (closing the lock file's
    descriptor: the OS drops the lock with it)."""
    fd = _held.pop(_key(directory), None)
    if fd is not None:
        os.close(fd)


@contextlib.contextmanager
def holding(directory: str | Path) -> Iterator[None]:
    """Hold the lock of ``directory`` for the block; give it back after the block only if this
    process did not hold it before."""
    already = is_held(directory)
    hold(directory)
    try:
        yield
    finally:
        if not already:
            release(directory)


def clear(directory: str | Path) -> None:
    """Delete everything in ``directory`` but its lock file: how a writer that holds it starts
    the directory again without giving the lock up. Raises RuntimeError unless this process
    holds its lock."""
    if not is_held(directory):
        raise RuntimeError(f"this process does not hold the lock of {directory}: cannot clear it")
    for entry in Path(directory).iterdir():
        if entry.name == LOCK:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _holder(path: str) -> str:
    """The PID in a held lock file (the holder writes it just after locking: wait a moment for
    it), or 'unknown' if none can be read."""
    for _ in range(20):
        try:
            text = Path(path).read_text(encoding="ascii", errors="replace").strip()
        except OSError:
            text = ""
        if text.isdigit():
            return text
        time.sleep(0.01)
    return "unknown"
