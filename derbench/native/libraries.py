"""The compiled kernels' libraries: each one's C source under ``src/`` and its compiler flags.

Read by ``setup.py`` (which builds every library at install) and by :mod:`derbench.native`
(which loads the installed one, or builds a missing one at first use), so both compile the
same code with the same flags. Standard library only: ``setup.py`` loads this file by its path,
without torch and without importing derbench.

No ``-march=native``: a library must run on any CPU of its platform. The vectorised ones
(``v3``) are built twice on x86-64, for the baseline and for x86-64-v3 (AVX2, FMA, ...), and
the loader picks the latter on a CPU that has it.

Every library is built with the same flags: ``-O3 -ffp-contract=off -fno-math-errno``. The
kernels are held to the torch engine and to OpenDSS by a tolerance (tests/envs/test_engines.py),
not bit for bit; no contraction keeps each expression rounding as written, so a row's bits do
not depend on whether a loop's vector body or its scalar tail computed it (batch size), and
the two builds agree (with one exception: GCC 12 fuses the scalar tail of ``fused_step``'s
``current``, an odd branch count in float64, into one ``vfmaddsub`` despite the flag, so there
the last bit differs between the baseline and the x86-64-v3 build; one machine loads one of
them).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

SRC = Path(__file__).resolve().parent / "src"

V3 = "_v3"  # the x86-64-v3 build's name suffix
V3_FLAGS = ("-march=x86-64-v3",)
FLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno")


@dataclass(frozen=True)
class Spec:
    """A library ``derbench/native/_<name>[_v3]<extension suffix>`` built from ``src/<source>``
    (and the headers it includes) with ``flags``; ``v3``: also built for x86-64-v3;
    ``includes``: the other libraries' sources it compiles in (included by its source)."""

    name: str
    source: str
    flags: tuple[str, ...]
    v3: bool
    includes: tuple[str, ...] = ()


LIBRARIES = {spec.name: spec for spec in (
    Spec("fused_second", "fused_second.c", FLAGS, True),  # derbench.der.fused
    Spec("fused_step", "fused_step.c", FLAGS, True),  # derbench.grid.fused
    Spec("fused_solve", "fused_solve.c", FLAGS, True),  # derbench.grid.fused_solve
    Spec("sparse_lu", "sparse_lu.c", FLAGS, True),  # derbench.grid.sparse_solve
    Spec("tap_control", "tap_control.c", FLAGS, False),  # derbench.grid.regulator
    Spec("attack_record", "attack_record.c", FLAGS, False),  # derbench.der.attacks
    # derbench.envs.run_loop: the kernels above, compiled in (v3: fused_solve's and fused_second's build)
    Spec("run_loop", "run_loop.c", FLAGS, True,
         ("fused_second.c", "tap_control.c", "attack_record.c", "fused_solve.c")),
)}


def is_x86_64(machine: str) -> bool:
    return machine.lower() in ("x86_64", "amd64")


def variants(spec: Spec, machine: str) -> list[tuple[str, tuple[str, ...]]]:
    """The builds of ``spec`` on ``machine`` (``platform.machine()``): ``(name suffix, flags)``,
    the x86-64-v3 one first where there is one."""
    builds = [("", spec.flags)]
    if spec.v3 and is_x86_64(machine):
        builds.insert(0, (V3, spec.flags + V3_FLAGS))
    return builds


def source_files(spec: Spec, src: Path = SRC) -> list[Path]:
    """The files a build of ``spec`` reads: its source, the sources it includes and every header
    beside it."""
    return [src / spec.source, *(src / name for name in spec.includes), *sorted(src.glob("*.h"))]


def source_key(spec: Spec, flags: tuple[str, ...], src: Path = SRC) -> str:
    """A hash of the library's name, ``flags`` and source files (names and contents)."""
    h = hashlib.sha256(f"{spec.name}\0{' '.join(flags)}\0".encode())
    for path in source_files(spec, src):
        h.update(f"{path.name}\0".encode())
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()
