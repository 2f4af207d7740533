"""One writer at a time: an exclusive lock on a run directory or a dataset, refused at once.

    with exclusive_lock(run_dir / RUN_LOCK, f"run directory {run_dir}"):
        ...  # nobody else writes into run_dir meanwhile

The lock is ``filelock.FileLock``, an OS lock (``flock`` on POSIX) that the kernel drops when
its holder exits, so a killed job leaves no stale lock behind; the lock file itself stays (it
is empty). A second writer does not wait: it gets :class:`LockedError` naming the resource.
A run directory keeps its lock file inside (``RUN_DIR/.lock``); a zarr store beside it
(``data.zarr.lock``), because zarr would list a foreign file inside the store.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from filelock import FileLock, Timeout

__all__ = ["RUN_LOCK", "LockedError", "exclusive_lock", "is_locked", "store_lock_file"]

#: the lock file inside a run directory
RUN_LOCK = ".lock"


class LockedError(RuntimeError):
    """Another process holds the lock of the resource (it is being written)."""


def store_lock_file(store: str | Path) -> Path:
    """The lock file of a zarr store (or any file): ``<store>.lock`` beside it."""
    store = Path(store)
    return store.with_name(store.name + ".lock")


@contextmanager
def exclusive_lock(lock_file: str | Path, what: str) -> Iterator[None]:
    """Hold the lock ``lock_file`` for the block; :class:`LockedError` at once if another process has it."""
    lock_file = Path(lock_file)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(lock_file, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise LockedError(f"{what} is in use by another process (it holds {lock_file}); wait for it to finish") from None
    try:
        yield
    finally:
        lock.release()


def is_locked(lock_file: str | Path) -> bool:
    """Whether another process holds ``lock_file`` now (one immediate try, let go at once; a lock
    file that does not exist is not held, and it is not created)."""
    lock_file = Path(lock_file)
    if not lock_file.is_file():
        return False
    lock = FileLock(lock_file, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        return True
    lock.release()
    return False
