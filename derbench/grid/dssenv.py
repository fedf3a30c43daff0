"""Keep the OpenDSS library's copy of the process environment current.

DSS C-API is FreePascal. Its runtime reads the environment through its own ``envp``, a pointer
copied from libc's ``environ`` when the library loaded, not through ``getenv``. When Python
later sets a variable (``os.environ[...] = ...``, which Ray and pytest's monkeypatch do), glibc
may move the array and free the old one, so ``envp`` dangles. The next environment read in DSS
(``ctx_New`` reads its options; a thread's first DSS call reads the locale) then walks freed
memory and crashes the process (SIGSEGV in ``fpgetenv``, seen on a leaderboard thread after
``ray.init``). :func:`refresh` points ``envp`` at the current ``environ``; the contexts module
calls it before each new context.

The variable is a local symbol (``U_$SYSTEM_$$_ENVP``), found in the library's ELF symbol table;
where it is absent (a stripped build, another platform) :func:`refresh` does nothing.
"""

from __future__ import annotations

import ctypes
import functools
import struct
import sys

__all__ = ["envp_address", "refresh"]

_SYMBOL = b"U_$SYSTEM_$$_ENVP"
_LIBRARY = "libdss_capi"


def _mapped_library() -> tuple[str, int] | None:
    """The path and load address of the DSS library in this process (Linux), or None."""
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                parts = line.split()
                if len(parts) >= 6 and _LIBRARY in parts[5] and int(parts[2], 16) == 0:
                    return parts[5], int(parts[0].split("-")[0], 16)
    except OSError:
        return None
    return None


def _symbol_offset(path: str, name: bytes) -> int | None:
    """``st_value`` of a symbol in an ELF64 little-endian file's ``.symtab``, or None."""
    with open(path, "rb") as fh:
        data = fh.read()
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        return None
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    for _, kind, _, _, offset, size, link, _, _, entsize in sections:
        if kind != 2 or not entsize:  # SHT_SYMTAB
            continue
        strings = sections[link][4]
        for pos in range(offset, offset + size, entsize):
            st_name, _, _, _, value, _ = struct.unpack_from("<IBBHQQ", data, pos)
            start = strings + st_name
            if data[start:start + len(name) + 1] == name + b"\0":
                return value
    return None


@functools.cache
def envp_address() -> int | None:
    """The address of the library's ``envp`` in this process, or None where it is not found."""
    if not sys.platform.startswith("linux"):
        return None
    import opendssdirect  # noqa: F401  (loads the library)

    mapped = _mapped_library()
    if mapped is None:
        return None
    try:
        offset = _symbol_offset(mapped[0], _SYMBOL)
    except (OSError, struct.error, IndexError):  # unreadable or not the ELF expected: leave it
        return None
    return None if offset is None else mapped[1] + offset


def refresh() -> None:
    """Point the library's ``envp`` at libc's current ``environ`` (no-op where not found)."""
    address = envp_address()
    if address is not None:
        ctypes.c_void_p.from_address(address).value = _environ().value


@functools.cache
def _environ() -> ctypes.c_void_p:
    """libc's ``environ`` (read at each use: glibc moves the array it points to)."""
    return ctypes.c_void_p.in_dll(ctypes.CDLL(None), "environ")
