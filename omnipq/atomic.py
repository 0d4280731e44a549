"""Local files that appear whole or not at all.

The bytes go to a temporary file in the target's folder, are fsynced, and the file is
renamed over the target; the folder is fsynced so that the rename itself survives a power
loss. A crash mid-write leaves the previous file (or none), never half of one: a resume
reads a checkpoint, a rerun reads a finished cell's result, a reader a scan.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def write_atomically(path: str | Path, write: Callable[[BinaryIO], object]) -> None:
    """Create or replace ``path`` with what ``write(file)`` writes, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A unique name per writer (threads and processes may write one folder), opened with
    # the default permissions (mkstemp's 0600 would make shared scans unreadable).
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def write_text_atomically(path: str | Path, text: str) -> None:
    """:func:`write_atomically` for UTF-8 text (JSON results, logs)."""
    write_atomically(path, lambda f: f.write(text.encode()))


def _fsync_folder(folder: Path) -> None:
    # Makes the rename itself durable; not possible on every platform.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
