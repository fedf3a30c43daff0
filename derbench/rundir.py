"""Run folders: one owner at a time, and results that are never overwritten by accident.

A *run folder* (``derbench train --out DIR``, a leaderboard folder and its ``runs/*``) is owned
by one process at a time through ``DIR/derbench.lock``: the owner holds an exclusive
``fcntl.flock`` on it (the kernel drops it when the process dies, however it dies) and writes
its pid, host, start time and command line into it. The file is removed on a normal exit or
an exception.

* a second process gets one line naming the owner (``RunFolderLock`` raises DerbenchError);
* a lock file nobody holds was left by a process that was killed: it is *stale*, reported
  as such, and taken over only with ``--force`` (``force=True``), or after deleting it;
* a lock written on another host cannot be checked from here: it is treated as held, and
  ``--force`` takes it over.

:func:`left_by_dead_process` tells a stale lock of this host apart (the leaderboard's Ray
tasks take such locks over: a re-run task finds the lock of the worker that died).

:func:`guard_results` refuses to start a fresh run in a folder that holds derbench results
(``config.toml``, ``metrics.csv``, ``checkpoint.pt``, ``policy.pt``, ``logs/``, ``manifest.json``) unless
``force``, which removes them first.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import sys
from datetime import UTC, datetime
from pathlib import Path

from derbench.errors import DerbenchError
from derbench.files import clean_stale_temps, file_in_the_way, pid_alive, writing

__all__ = [
    "LOCK_NAME",
    "RESULT_NAMES",
    "RunFolderLock",
    "clear_results",
    "guard_results",
    "left_by_dead_process",
    "prepare_folder",
    "results_in",
]

LOCK_NAME = "derbench.lock"
#: What a run leaves in its folder; a fresh run refuses a folder holding any of them.
RESULT_NAMES = ("config.toml", "metrics.csv", "checkpoint.pt", "policy.pt", "logs", "manifest.json")

# Locks this process holds, by real path: re-entrant, so `derbench train` can take the lock
# before building its logger and `train()` can take it again.
_HELD: dict[str, list] = {}


def prepare_folder(folder: str | os.PathLike, *, option: str = "--out") -> Path:
    """``folder`` as a Path, created if needed; a file or an unwritable parent is one error line."""
    folder = Path(folder)
    blocker = file_in_the_way(folder)
    if blocker == folder:
        raise DerbenchError(f"{option} {folder} is a file, not a folder")
    if blocker is not None:
        raise DerbenchError(f"{option} {folder}: cannot create the folder: {blocker} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DerbenchError(f"{option} {folder}: cannot create the folder ({err.strerror or err})") from None
    return folder


class RunFolderLock:
    """Exclusive ownership of a run folder (see the module docstring); a context manager.

    Args:
        folder: the run folder (created if missing).
        force: take over a stale lock, or one written on another host.
    """

    def __init__(self, *, folder: str | os.PathLike, force: bool = False) -> None:
        self.folder = prepare_folder(folder)
        self.path = self.folder / LOCK_NAME
        self.force = bool(force)
        self._key = os.path.realpath(self.folder)
        self._fd: int | None = None

    def __enter__(self) -> RunFolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> RunFolderLock:
        held = _HELD.get(self._key)
        if held is not None:  # this process owns it already
            held[1] += 1
            return self
        for _ in range(5):  # retry when the file was replaced between open and flock
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise DerbenchError(_in_use(self.folder, _read_owner(self.path))) from None
            if not _same_file(fd, self.path):
                os.close(fd)
                continue
            owner = _read_owner_fd(fd)
            if owner:  # nobody holds it, yet it names an owner: left by a killed process
                if not self.force:
                    os.close(fd)
                    raise DerbenchError(_stale(self.folder, owner))
            try:
                with writing(self.path):  # (a full disk names the lock file)
                    _write_owner(fd)
            except BaseException:
                os.close(fd)
                raise
            _HELD[self._key] = [fd, 1]
            clean_stale_temps(self.folder, owned=True)
            return self
        raise DerbenchError(f"{self.folder}: could not take {self.path} (it keeps changing)")

    def release(self) -> None:
        held = _HELD.get(self._key)
        if held is None:
            return
        held[1] -= 1
        if held[1] > 0:
            return
        del _HELD[self._key]
        fd = held[0]
        try:
            if _same_file(fd, self.path):  # unlink while holding it, then let go
                self.path.unlink(missing_ok=True)
        finally:
            os.close(fd)

    def _open(self) -> int:
        try:
            return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            raise DerbenchError(f"cannot lock {self.folder}: {err.strerror or err}") from None


def left_by_dead_process(folder: str | os.PathLike) -> bool:
    """Whether ``folder``'s lock file names a process of this host that no longer runs (its
    pid is gone, or reused by another process). A lock of another host is never such."""
    owner = _read_owner(Path(folder) / LOCK_NAME)
    pid = owner.get("pid") if owner else None
    if not isinstance(pid, int) or owner.get("host") != socket.gethostname():
        return False
    return not pid_alive(pid) or owner.get("proc_start") not in (None, _proc_start(pid))


def results_in(folder: str | os.PathLike) -> list[str]:
    """The derbench results present in ``folder`` (names from :data:`RESULT_NAMES`)."""
    folder = Path(folder)
    return [name for name in RESULT_NAMES if (folder / name).exists()]


def clear_results(folder: str | os.PathLike, names: tuple[str, ...] = RESULT_NAMES) -> None:
    """Delete a run's results (the files of :data:`RESULT_NAMES`, the ``logs/`` tree)."""
    folder = Path(folder)
    for name in names:
        path = folder / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


def guard_results(folder: str | os.PathLike, *, force: bool = False) -> None:
    """Before a fresh run: refuse a folder holding results, or (``force``) clear them."""
    found = results_in(folder)
    if not found:
        return
    if force:
        clear_results(folder)
        return
    hint = f"pass --resume {folder} to continue it, " if "checkpoint.pt" in found else ""
    raise DerbenchError(
        f"{folder} already holds a run ({', '.join(found)}); {hint}pass --force to overwrite it, "
        "or choose another folder"
    )


# ------------------------------------------------------------------------------ owners
def _proc_start(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (Linux), to see through pid reuse."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


def _write_owner(fd: int) -> None:
    owner = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "proc_start": _proc_start(os.getpid()),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:200] if sys.argv else "",
    }
    data = (json.dumps(owner) + "\n").encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)
    os.fsync(fd)


def _read_owner_fd(fd: int) -> dict | None:
    try:
        raw = os.pread(fd, 4096, 0)
        if not raw.strip():
            return None  # a fresh lock file
        owner = json.loads(raw.decode())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        owner = None
    return owner if isinstance(owner, dict) else {"pid": None}  # unreadable: reported as stale


def _read_owner(path: Path) -> dict | None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        return _read_owner_fd(fd)
    finally:
        os.close(fd)


def _describe(owner: dict | None) -> str:
    if not owner or owner.get("pid") is None:
        return "another process (not recorded yet)"
    text = f"pid {owner.get('pid')} on {owner.get('host', '?')} since {owner.get('started', '?')}"
    if owner.get("command"):
        text += f" ({owner['command']})"
    return text


def _in_use(folder: Path, owner: dict | None) -> str:
    return f"{folder} is in use by {_describe(owner)}; wait for it to finish or choose another folder"


def _stale(folder: Path, owner: dict) -> str:
    """Why a lock file that names an owner but that nobody holds is not taken silently."""
    lock = folder / LOCK_NAME
    pid = owner.get("pid")
    if not isinstance(pid, int):
        return f"{lock} is unreadable (a stale lock); delete it or pass --force to take the folder over"
    if owner.get("host") != socket.gethostname():
        return (
            f"{folder} is locked by {_describe(owner)}, another host, which derbench cannot check; "
            f"if that run is over, delete {lock} or pass --force to take the folder over"
        )
    if pid_alive(pid) and owner.get("proc_start") in (None, _proc_start(pid)):
        why = f"pid {pid} is running but does not hold it"
    else:
        why = f"pid {pid} is no longer running"
    return (
        f"{folder} has a stale lock from {_describe(owner)}: {why}; delete {lock} or pass "
        "--force to take the folder over"
    )


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)
