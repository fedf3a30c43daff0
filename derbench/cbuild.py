"""Build a C source string into a shared library at first use and load it with ``ctypes``.

Shared by the compiled kernels (:mod:`derbench.grid.fused`, :mod:`derbench.grid.sparse_solve`, and the simulator's):
the system C compiler (``$CC``, else ``gcc``, else ``cc``) writes the library into a temporary
directory that is removed at once (the mapping stays); ~0.4 s per library and process.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable


def compiler() -> str | None:
    """The C compiler to use (``$CC``, ``gcc`` or ``cc`` on the PATH), or None."""
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def build(source: str, flags: list[str], what: str) -> ctypes.CDLL:
    """Compile ``source`` with ``flags`` (``-shared -fPIC`` included by the caller) and load it;
    ``what`` names the kernel in the errors."""
    cc = compiler()
    if cc is None:
        raise RuntimeError(f"{what} needs a C compiler (gcc or $CC)")
    with tempfile.TemporaryDirectory(prefix="derbench-cc-") as tmp:
        src, so = os.path.join(tmp, "kernel.c"), os.path.join(tmp, "kernel.so")
        with open(src, "w") as fh:
            fh.write(source)
        run = subprocess.run([cc, *flags, src, "-o", so], capture_output=True, text=True)
        if run.returncode != 0:
            raise RuntimeError(f"building {what} failed ({cc}):\n{run.stderr}")
        return ctypes.CDLL(so)  # (stays mapped after the file is removed)


def available() -> bool:
    """Whether the kernels can be built here (a C compiler on the PATH or in ``$CC``)."""
    return compiler() is not None


class LazyLibrary:
    """A kernel library built at its first :meth:`get`, once per process; ``declare(lib)``
    sets its functions' ``argtypes`` / ``restype``."""

    def __init__(self, source: str, flags: list[str], what: str, declare: Callable[[ctypes.CDLL], None]):
        self.source, self.flags, self.what, self.declare = source, flags, what, declare
        self._lib: ctypes.CDLL | None = None

    def get(self) -> ctypes.CDLL:
        if self._lib is None:
            lib = build(self.source, self.flags, self.what)
            self.declare(lib)
            self._lib = lib
        return self._lib
