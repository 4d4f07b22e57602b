"""One writer per cache entry: concurrent runs on one cache (a sweep's cells started side by
side, the same command in two shells) each take an exclusive lock (flock) on an entry before
they look for it, so one makes it while the others wait, then load what it made."""
from __future__ import annotations

import contextlib
import fcntl
import os
import sys

from metadt_jax.core.io import storage_error


@contextlib.contextmanager
def exclusive(path: str, what: str, progress: bool = True):
    """Holds the lock of the cache entry `path` (the file `path + ".lock"` beside it) while
    the block runs; says so on stderr when another process holds it first."""
    lock_path = path.rstrip(os.sep) + ".lock"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(lock_path)), exist_ok=True)
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise storage_error(lock_path, err) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if progress:
                print(f"[cache] waiting for another run making {what} ({path})",
                      file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)   # releases the lock
