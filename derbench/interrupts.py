"""Ctrl-C and SIGTERM end a command cleanly: the file being written is finished first, and the
command says in one line how to go on (``derbench.cli``), exiting 128 + the signal.

:func:`install` makes both signals raise :class:`Interrupted` (a KeyboardInterrupt, so that
``except Exception`` blocks let it through and the run folder's lock and temp files are
released on the way out). Inside :func:`held` (every :func:`derbench.files.atomic_write` is)
a signal is only noted; it is raised when the outermost ``held`` block ends, so a checkpoint
is never abandoned half-written, and the files written together in one block stay together.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

__all__ = ["Interrupted", "held", "install", "restore"]


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; ``signum`` says which, ``exit_code`` is 128 + it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


_state = threading.local()


def _depth() -> int:
    return getattr(_state, "depth", 0)


def _handler(signum, frame) -> None:
    if _depth() > 0 and threading.current_thread() is threading.main_thread():
        _state.pending = signum  # raised when the write ends
        return
    raise Interrupted(signum)


_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def install() -> dict | None:
    """SIGINT and SIGTERM raise :class:`Interrupted` from now on; the handlers they had (for
    :func:`restore`), or None off the main thread (Python installs handlers there only)."""
    try:
        return {sig: signal.signal(sig, _handler) for sig in _SIGNALS}
    except ValueError:  # not the main thread
        return None


def restore(previous: dict | None) -> None:
    """The handlers :func:`install` replaced, back."""
    for sig, handler in (previous or {}).items():
        signal.signal(sig, handler)


@contextmanager
def held():
    """Defer SIGINT / SIGTERM (when :func:`install`-ed) to the end of the block; an exception
    from the block itself wins over the deferred signal, which is then raised next time."""
    _state.depth = _depth() + 1
    try:
        yield
    finally:
        _state.depth -= 1
    pending = getattr(_state, "pending", None)
    if _state.depth == 0 and pending is not None:
        _state.pending = None
        raise Interrupted(pending)
