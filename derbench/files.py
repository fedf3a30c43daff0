"""Writing files so that a crash never leaves half of one, and failing early when we cannot.

``atomic_write`` is derbench's one atomic writer: it writes to a temporary file in the target's
folder, fsyncs it, ``os.replace``-s it over the target and fsyncs the folder, so readers see
the old file or the new one, never a torn one (a symlink there is followed, never replaced).
The file gets the mode a plain ``open`` would give it (``0o666`` less the umask). Temporary
files are named ``.<name>.<pid>.<random>.tmp``: a process killed mid-write leaves one that
:func:`clean_stale_temps` recognises (its pid is gone) and removes. ``check_writable`` probes
an output path before long work starts. :func:`writing` wraps any write: signals wait for it,
and a full disk names the file.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from derbench.interrupts import held

__all__ = [
    "atomic_write",
    "check_writable",
    "clean_stale_temps",
    "file_in_the_way",
    "pid_alive",
    "temp_path",
    "write_json_atomic",
    "write_text_atomic",
    "writing",
]

# .<target name>.<pid>.<token>.tmp; older derbench versions wrote .<name>.<token>.tmp
_TEMP = re.compile(r"^\.(?P<name>.+?)\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp$")
_LEGACY_TEMP = re.compile(r"^(\..+\.[A-Za-z0-9_]{8}\.tmp|.+\.csv\.tmp)$")


def temp_path(path: Path) -> Path:
    """A fresh temporary name beside ``path`` that names the writing process."""
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


def atomic_write(path: str | os.PathLike, write: Callable[[IO], Any], *, binary: bool = False) -> Path:
    """Call ``write(file)`` on a temporary file, then move it over ``path`` atomically, inside
    :func:`writing` (signals wait for it; a full disk names ``path``). A symlink at ``path``
    is followed: its target is replaced, the link stays."""
    path = Path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))  # (os.replace would put a file where the link was)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(path)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies
        try:
            with os.fdopen(fd, "wb" if binary else "w", newline=None if binary else "") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(path.parent)  # make the rename itself durable
    return path


@contextmanager
def writing(path: str | os.PathLike):
    """A block that writes ``path``: SIGINT and SIGTERM wait for its end
    (:func:`derbench.interrupts.held`), and an OSError without a file name (a full disk:
    ``write`` or ``fsync`` failing) is raised again naming ``path``."""
    with held():
        try:
            yield
        except OSError as err:
            if err.filename is None and err.errno is not None:
                raise OSError(err.errno, err.strerror, str(path)) from err
            raise


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """``text`` at ``path``, atomically."""
    return atomic_write(path, lambda f: f.write(text))


def _strict(data):
    """``data`` with every non-finite float as ``None``, so the JSON is the standard's."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: _strict(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [_strict(v) for v in data]
    return data


def write_json_atomic(path: str | os.PathLike, data) -> Path:
    """``data`` as indented, strict JSON at ``path``, atomically: a NaN or infinity (a value
    that does not exist, e.g. the mean of no seconds) is written as ``null``, never as the
    non-standard ``NaN`` that strict parsers refuse."""
    clean = _strict(data)
    return atomic_write(path, lambda f: json.dump(clean, f, indent=2, allow_nan=False))


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def clean_stale_temps(folder: str | os.PathLike, *, owned: bool = False) -> list[Path]:
    """Remove the temporary files of writers that died in ``folder``; return them.

    A temp file whose pid is not running on this machine is stale. With ``owned`` (the caller
    holds the folder's run lock) the pid-less names of older derbench versions go too.
    """
    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP.match(entry.name)
        stale = (m is not None and not pid_alive(int(m["pid"]))) or (
            m is None and owned and _LEGACY_TEMP.match(entry.name) is not None
        )
        if stale and entry.is_file():
            entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed


def file_in_the_way(folder: str | os.PathLike) -> Path | None:
    """The nearest existing ancestor of ``folder`` (itself included) when it is not a folder:
    the file that stops ``folder`` from being created (``mkdir`` says only "File exists" or
    "Not a directory"); None when there is none."""
    path = Path(folder)
    for candidate in (path, *path.parents):
        if candidate.exists() or candidate.is_symlink():
            return None if candidate.is_dir() else candidate
    return None


def check_writable(path: str | os.PathLike) -> Path:
    """Create the parent folder and probe it; a PermissionError names the path (and the file
    that is in the way, when a parent is a regular file)."""
    path = Path(path)
    if path.is_dir():
        raise PermissionError(f"cannot write {path}: it is a directory")
    blocker = file_in_the_way(path.parent)
    if blocker is not None:
        raise PermissionError(f"cannot write {path}: {blocker} is a file, not a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = temp_path(path)
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise PermissionError(f"cannot write {path}: {err.strerror or err}") from None
    return path.absolute()


def _fsync_dir(folder: Path) -> None:
    try:
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
