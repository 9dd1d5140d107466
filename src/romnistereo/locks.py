"""Locks that say a process is at work: an exclusive ``flock`` held for as long as the work lasts.

The kernel drops a ``flock`` when its process ends in any way (an exception, SIGKILL, a node failure on a shared
file system that supports locks), so "the lock is held" means "a process is at it now", with no stale state to
clean up. The file records who holds it (pid, host, start time, and what the holder adds).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


class LockHeldError(RuntimeError):
    """Another process holds the lock."""


@contextmanager
def hold_lock(path: Path, info: dict[str, Any], busy: str,
              error: type[LockHeldError] = LockHeldError) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` for the duration of the block; the file records ``info`` and the
    holder's pid, host and start time.

    Raises:
        LockHeldError: (``error``) another process holds the lock; ``busy`` is its message, saying what to do.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    handle: IO[str] = path.open("a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise error(busy) from None
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), **info}))
        handle.flush()
        yield
    finally:
        handle.close()  # releases the lock


def lock_record(path: Path) -> dict[str, Any] | None:
    """What the last holder of ``path``'s lock wrote into it, held or not; None without a readable file."""
    try:
        text = path.read_text()
    except OSError:
        return None
    try:
        info = json.loads(text) if text.strip() else {}
    except ValueError:
        info = {}
    return info if isinstance(info, dict) else {}


def lock_holder(path: Path) -> dict[str, Any] | None:
    """What the process holding ``path``'s lock wrote into it, or None when no process holds it (or no file)."""
    try:
        with path.open("r") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                pass
            else:
                return None
    except OSError:
        return None
    record = lock_record(path)
    return {} if record is None else record
