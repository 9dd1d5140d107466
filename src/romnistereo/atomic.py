"""Files that appear whole or not at all under their final name: every file the package writes goes through
:func:`atomic_write`."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def publish_mode(fd: int) -> None:
    """Give a ``mkstemp`` file (created 0600) the permissions a plain ``open`` would have under the umask."""
    mask = os.umask(0)
    os.umask(mask)
    os.fchmod(fd, 0o666 & ~mask)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (its folder created, the file empty, with a plain ``open``'s
    permissions) for the block to write; rename it over ``path`` when the block ends (atomic on POSIX file systems),
    or remove it and leave ``path`` as it was when the block raises."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        publish_mode(fd)
    finally:
        os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """``text`` as the whole of ``path`` (UTF-8), written through :func:`atomic_write`."""
    with atomic_write(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


__all__ = ["atomic_write", "publish_mode", "write_text"]
