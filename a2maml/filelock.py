"""One exclusive advisory lock on a file (POSIX flock), for the dataset cache and run directories."""
from __future__ import annotations

import contextlib
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no locks, the callers run unlocked
    fcntl = None
LOCKS = fcntl is not None  # whether this platform can lock at all


class LockBusy(RuntimeError):
    """Another process holds the lock (``blocking=False`` only)."""


@contextlib.contextmanager
def exclusive_lock(path: Path, blocking: bool = True):
    """Hold an exclusive lock on ``path`` (created) for the ``with`` block; yields whether it is held.

    Yields False, unlocked, where flock does not exist or the file system refuses it (some cluster
    file systems, Lustre or NFS); with ``blocking=False`` a lock held elsewhere raises LockBusy."""
    if fcntl is None:
        yield False
        return
    with open(path, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            raise LockBusy(str(path)) from None
        except OSError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
