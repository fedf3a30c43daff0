"""Writing files so that a crash never leaves half of one, and failing early when we cannot.

``atomic_write`` writes to a temporary file in the target's folder, fsyncs it, ``os.replace``-s
it over the target and fsyncs the folder: readers see the old file or the new one, never a
torn one. ``check_writable`` probes an output path before long work starts.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def atomic_write(path: str | os.PathLike, write: Callable[[IO], Any], *, binary: bool = False) -> Path:
    """Call ``write(file)`` on a temporary file, then move it over ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return path
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def write_json_atomic(path: str | os.PathLike, data) -> Path:
    """``data`` as indented JSON at ``path``, atomically."""
    return atomic_write(path, lambda f: json.dump(data, f, indent=2))


def check_writable(path: str | os.PathLike) -> Path:
    """Create the parent folder and probe it; a PermissionError names the path."""
    path = Path(path)
    if path.is_dir():
        raise PermissionError(f"cannot write {path}: it is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = path.parent / f".{path.name}.probe"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise PermissionError(f"cannot write {path}: {err.strerror or err}") from None
    return path.absolute()
