"""Where a rerun recording goes: an .rrd file, a spawned viewer, or a viewer at an address.

:func:`open_recording` checks every destination before any simulation runs:

* a file path must be writable (else :class:`PermissionError`);
* ``connect``: something must listen at the address (a TCP probe); when nothing does, the
  recording goes to a file instead (``save`` or :data:`FALLBACK_FILE`) and
  :attr:`Recording.notes` says so;
* ``spawn``: a viewer that cannot start (no display, no binary) falls back the same way;
* a viewer lost while streaming: without a file the recording is also spooled to a hidden
  file next to the fallback, which :meth:`Recording.close` keeps (as the fallback file) if
  the viewer did not get everything and deletes otherwise.

A file can be combined with a live viewer (both receive everything). :meth:`Recording.close`
flushes and writes the file's footer; use the object as a context manager.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import rerun as rr

from derbench.files import check_writable

APPLICATION_ID = "derbench"
DEFAULT_PORT = 9876
FALLBACK_FILE = "episode.rrd"
FLUSH_TIMEOUT_S = 15.0
SPAWN_SETTLE_S = 1.0


def grpc_url(address: str) -> tuple[str, str, int]:
    """``host:port``, ``:port``, ``host`` or a ``rerun+http://host:port/proxy`` URL -> (url, host, port)."""
    addr = address.strip()
    if not addr:
        raise ValueError("empty --connect address")
    if "://" not in addr:
        addr = f"rerun+http://{addr}"
    parts = urlsplit(addr)
    try:
        port = parts.port or DEFAULT_PORT
    except ValueError as err:
        raise ValueError(f"bad viewer address {address!r}: {err}") from None
    host = parts.hostname or "127.0.0.1"
    scheme = parts.scheme if parts.scheme.startswith("rerun") else "rerun+http"
    path = parts.path if parts.path not in ("", "/") else "/proxy"
    return f"{scheme}://{host}:{port}{path}", host, port


def listening(host: str, port: int, timeout: float = 1.0) -> bool:
    """Whether a TCP connection to ``host:port`` succeeds."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


@dataclass
class Recording:
    """An open :class:`rerun.RecordingStream` and where it goes."""

    stream: rr.RecordingStream
    file: Path | None = None
    live: str | None = None
    notes: list[str] = field(default_factory=list)
    fallback: Path | None = None  # where a spooled copy goes if the viewer is lost
    spool: Path | None = None  # hidden copy written while streaming live without a file
    verbose: bool = True
    _closed: bool = False

    def close(self) -> None:
        """Flush, write the file's footer; if the viewer was lost, keep the data on disk."""
        if self._closed:
            return
        self._closed = True
        error = None
        try:
            self.stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as err:  # noqa: BLE001 - rerun raises RuntimeError for a lost viewer
            error = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        self.stream.disconnect()  # closes the sinks; the file sink gets everything regardless
        if self.spool is not None:
            if error is None:
                self.spool.unlink(missing_ok=True)
            else:
                self.spool.replace(self.fallback)
                self.file = self.fallback
        if error is not None and self.live is not None:
            self._note(f"the viewer at {self.live} did not receive everything ({error}); "
                       + (f"the recording is in {self.file}" if self.file else "nothing was saved"))

    def _note(self, note: str) -> None:
        self.notes.append(note)
        if self.verbose:
            print(f"warning: {note}", file=sys.stderr)

    def describe(self) -> str:
        where = [f"file {self.file}"] if self.file else []
        where += [f"viewer {self.live}"] if self.live else []
        return " and ".join(where) or "nowhere"

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_recording(
    *,
    save: str | os.PathLike | None = None,
    spawn: bool = False,
    connect: str | None = None,
    blueprint=None,
    application_id: str = APPLICATION_ID,
    recording_id: str | None = None,
    fallback: str | os.PathLike = FALLBACK_FILE,
    verbose: bool = True,
) -> Recording:
    """Open a recording for ``save`` / ``spawn`` / ``connect`` (see the module docstring).

    Without any destination the recording is saved to ``fallback``.
    """
    if spawn and connect:
        raise ValueError("choose one of spawn and connect")
    notes: list[str] = []
    live_url: str | None = None
    if connect is not None:
        url, host, port = grpc_url(connect)
        if listening(host, port):
            live_url = url
        else:
            save = check_writable(save or fallback)
            notes.append(f"nothing is listening at {url}; writing the recording to {save} instead")
    file = check_writable(save) if save is not None else None
    if file is None and live_url is None and not spawn:
        file = check_writable(fallback)

    stream = rr.RecordingStream(application_id, recording_id=recording_id)
    if spawn:
        try:
            stream.spawn(connect=False)  # returns once the viewer listens ...
            time.sleep(SPAWN_SETTLE_S)  # ... but a viewer without a display exits right after
            if not listening("127.0.0.1", DEFAULT_PORT):
                raise RuntimeError("the viewer exited (no display?)")
            live_url = f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
        except Exception as err:  # noqa: BLE001 - any failure to start a viewer
            live_url = None
            if file is None:
                file = check_writable(fallback)
            notes.append(f"could not spawn a rerun viewer ({err}); writing the recording to {file} instead")
    spool = None
    fallback_path = Path(fallback).absolute()
    if live_url is not None and file is None:  # keep a copy until the viewer has everything
        try:
            check_writable(fallback_path)
            spool = fallback_path.with_name(f".{fallback_path.name}.{os.getpid()}.partial")
        except PermissionError:
            spool = None
    sinks = []
    if live_url is not None:
        sinks.append(rr.GrpcSink(live_url))
    for path in (file, spool):
        if path is not None:
            sinks.append(rr.FileSink(str(path)))
    stream.set_sinks(*sinks, default_blueprint=blueprint)
    if verbose:
        for note in notes:
            print(f"warning: {note}", file=sys.stderr)
    return Recording(stream=stream, file=file, live=live_url, notes=notes, fallback=fallback_path, spool=spool,
                     verbose=verbose)
