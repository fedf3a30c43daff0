"""derbench's compiled kernels: plain C shared libraries (``src/*.c``) loaded with ``ctypes``.

``setup.py`` builds each library of :data:`~derbench.native.libraries.LIBRARIES` when the
package is installed (``pip install``, ``pip install -e``, a wheel), as
``derbench/native/_<name>[_v3]<extension suffix>``; an installed library loads with no compile.
On x86-64 the vectorised ones come in two builds, the baseline and x86-64-v3 (picked on a CPU
with AVX2 and FMA; ``$DERBENCH_NATIVE_BASELINE=1`` forces the baseline).

Where a library is missing (a source checkout never installed, or its optional build failed at
install) or was built from other sources than those beside it (an edited kernel, not rebuilt),
it is built at first use with the system C compiler (``$CC``, else ``gcc``, else ``cc``) and
cached on disk (``$DERBENCH_CACHE``, else ``$XDG_CACHE_HOME/derbench``, else
``~/.cache/derbench``), keyed by a hash of its source files (headers included), flags, the
compiler's ``--version`` and ``platform.machine()``: written under a temporary name and
published by :func:`derbench.files.atomic_write`, so processes that build it at once each load a whole file, and a
later process loads it with no compile. Without either, :meth:`Library.get` raises one
``RuntimeError`` saying so (the torch engine works without the kernels).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.machinery
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

from derbench.files import atomic_write, temp_path
from derbench.native.libraries import LIBRARIES, SRC, V3, Spec, is_x86_64, source_key, variants

__all__ = ["Library", "available", "cache_dir", "compiler", "counts", "jit_build"]

HERE = Path(__file__).resolve().parent  # where the installed libraries are
counts = {"compiled": 0, "cache hits": 0, "installed": 0}  # this process's loads, by kind
# /proc/cpuinfo's names of x86-64-v3's features (abm: LZCNT)
_V3_FEATURES = {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"}


def compiler() -> list[str] | None:
    """The C compiler's command (``$CC``, else ``gcc`` or ``cc`` on the PATH), or None when
    there is none (a ``$CC`` that is not found counts as none)."""
    cc = os.environ.get("CC")
    argv = shlex.split(cc) if cc else [shutil.which("gcc") or shutil.which("cc") or ""]
    return argv if argv and argv[0] and shutil.which(argv[0]) else None


def cache_dir() -> Path:
    """Where built libraries are cached: ``$DERBENCH_CACHE``, else ``$XDG_CACHE_HOME/derbench``,
    else ``~/.cache/derbench``."""
    if os.environ.get("DERBENCH_CACHE"):
        return Path(os.environ["DERBENCH_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "derbench"


@functools.cache
def _cpu_has_v3() -> bool:
    if not is_x86_64(platform.machine()):
        return False
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return _V3_FEATURES <= set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return False  # (not Linux: the baseline build)


def _builds(spec: Spec) -> list[tuple[str, tuple[str, ...]]]:
    """The builds of ``spec`` this CPU runs, best first: ``(name suffix, flags)``."""
    v3 = _cpu_has_v3() and not os.environ.get("DERBENCH_NATIVE_BASELINE")
    return [(s, f) for s, f in variants(spec, platform.machine()) if v3 or s != V3]


def _installed(spec: Spec, suffix: str) -> Path | None:
    for ext in importlib.machinery.EXTENSION_SUFFIXES:
        path = HERE / f"_{spec.name}{suffix}{ext}"
        if path.is_file():
            return path
    return None


def _fresh(lib: ctypes.CDLL, spec: Spec, flags: tuple[str, ...]) -> bool:
    """Whether an installed library was built from the sources beside it (True when it carries
    no key or the sources are not there)."""
    try:
        key = (ctypes.c_char * 65).in_dll(lib, "derbench_source_key").value  # (a 64-digit string)
        return key.decode() == source_key(spec, flags)
    except (AttributeError, ValueError, OSError):
        return True


@functools.cache
def _compiler_version(cc: tuple[str, ...]) -> str:
    try:
        return subprocess.run([*cc, "--version"], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def _missing(what: str) -> str:
    return (f"{what} needs derbench's compiled kernels: install the built package (pip builds them "
            "when a C compiler is present) or put a C compiler on the PATH ($CC, gcc or cc) to build "
            "them at first use; the torch engine works without them (backend='torch')")


def _compile(cc: list[str], spec: Spec, flags: tuple[str, ...], src: Path, out: Path, what: str) -> None:
    run = subprocess.run([*cc, *flags, "-shared", "-fPIC", str(src / spec.source), "-o", str(out)],
                         capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"building {what} failed ({' '.join(cc)}):\n{run.stderr}")
    counts["compiled"] += 1


def jit_build(spec: Spec, suffix: str = "", flags: tuple[str, ...] | None = None, *, src: Path = SRC,
              cache: Path | None = None, what: str | None = None) -> Path:
    """The cached build of ``spec`` (``suffix`` / ``flags``: one of its builds, default the
    baseline) from the sources in ``src``, compiled first when it is not in the cache yet.
    Raises RuntimeError without a compiler or when the compile fails, OSError when the cache
    cannot be written."""
    what = what or f"the {spec.name} kernels"
    flags = spec.flags if flags is None else tuple(flags)
    cc = compiler()
    if cc is None:
        raise RuntimeError(_missing(what))
    key = hashlib.sha256("\0".join(
        [source_key(spec, flags, src), *cc, _compiler_version(tuple(cc)), platform.machine()]).encode()).hexdigest()
    directory = cache_dir() if cache is None else Path(cache)
    path = directory / f"{spec.name}{suffix}-{key[:32]}.so"
    if path.is_file():
        counts["cache hits"] += 1
        return path
    directory.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)  # the compiler's output, then published by derbench's one atomic writer
    try:
        _compile(cc, spec, flags, src, tmp, what)
        data = tmp.read_bytes()
        atomic_write(path, lambda f: f.write(data), binary=True)  # (a process loading it sees a whole file)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _jit_load(spec: Spec, suffix: str, flags: tuple[str, ...], what: str) -> ctypes.CDLL:
    try:
        return ctypes.CDLL(str(jit_build(spec, suffix, flags, what=what)))
    except OSError:  # the cache cannot be written (or read): build in a temporary directory
        cc = compiler()
        with tempfile.TemporaryDirectory(prefix="derbench-cc-") as tmp:
            out = Path(tmp) / f"{spec.name}{suffix}.so"
            _compile(cc, spec, flags, SRC, out, what)
            return ctypes.CDLL(str(out))  # (stays mapped after the file is removed)


def load(spec: Spec, what: str) -> tuple[ctypes.CDLL, str]:
    """``spec``'s library for this CPU, installed or else built (see the module docstring), and
    where it came from (``"installed"`` or ``"built"``)."""
    builds, stale = _builds(spec), None
    for suffix, flags in builds:
        path = _installed(spec, suffix)
        if path is not None:
            lib = ctypes.CDLL(str(path))
            if _fresh(lib, spec, flags):
                counts["installed"] += 1
                return lib, "installed"
            stale = stale or lib
    if compiler() is None:
        if stale is None:
            raise RuntimeError(_missing(what))
        warnings.warn(f"{what}: the installed library was built from other sources than "
                      f"{SRC} and there is no C compiler to rebuild it; loading it as it is", stacklevel=3)
        return stale, "installed"
    error = None
    for suffix, flags in builds:  # (x86-64-v3 first: a compiler too old for it fails there)
        try:
            return _jit_load(spec, suffix, flags, what), "built"
        except RuntimeError as exc:
            error = exc
    raise error


class Library:
    """The library ``name`` of :data:`~derbench.native.libraries.LIBRARIES`, loaded at the
    first :meth:`get`, once per process; ``declare(lib)`` sets its functions' ``argtypes`` /
    ``restype``; ``what`` names the kernels in the errors."""

    def __init__(self, name: str, what: str, declare: Callable[[ctypes.CDLL], None]):
        self.spec, self.what, self.declare = LIBRARIES[name], what, declare
        self.origin: str | None = None  # after get(): "installed" or "built"
        self._lib: ctypes.CDLL | None = None
        self._lock = threading.Lock()

    def available(self) -> bool:
        """Whether :meth:`get` can load the library here: installed, or a C compiler to build it."""
        return self._lib is not None or available(self.spec.name)

    def get(self) -> ctypes.CDLL:
        if self._lib is None:
            with self._lock:
                if self._lib is None:
                    lib, self.origin = load(self.spec, self.what)
                    self.declare(lib)
                    self._lib = lib
        return self._lib


def available(name: str | None = None) -> bool:
    """Whether the library ``name`` (None: every library) is installed for this CPU, or there
    is a C compiler to build it."""
    if compiler() is not None:
        return True
    names = LIBRARIES if name is None else (name,)
    return all(any(_installed(LIBRARIES[n], s) for s, _ in _builds(LIBRARIES[n])) for n in names)
