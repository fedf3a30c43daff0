"""Builds derbench's compiled kernels (derbench/native/src/*.c) at install; the metadata is in
pyproject.toml.

One optional extension per library and build (derbench/native/libraries.py: sources, flags, the
x86-64-v3 build), plain C shared libraries that derbench.native loads with ctypes (no Python
API). Optional: without a C compiler the package installs, and the kernels are built at first
use (or the torch engine runs without them). Compiled with the libraries' own flags only, not
Python's CFLAGS (-fwrapv, -g, ... change the generated code), so an installed library is the
code that derbench.native's build at first use makes.
"""

import importlib.util
import os
import platform
import shlex
import sys
import sysconfig
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("_derbench_libraries", ROOT / "derbench" / "native" / "libraries.py")
libraries = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = libraries  # (dataclasses looks the module up)
_spec.loader.exec_module(libraries)


def extensions() -> list[Extension]:
    src = Path("derbench") / "native" / "src"  # (setuptools wants paths relative to setup.py)
    out = []
    for spec in libraries.LIBRARIES.values():
        for suffix, flags in libraries.variants(spec, platform.machine()):
            out.append(Extension(
                f"derbench.native._{spec.name}{suffix}",
                sources=[str(src / spec.source)],
                depends=[str(p.relative_to(ROOT)) for p in libraries.source_files(spec)],
                define_macros=[("DERBENCH_SOURCE_KEY", f'"{libraries.source_key(spec, flags)}"')],
                extra_compile_args=list(flags),
                optional=True,
            ))
    return out


class BuildKernels(build_ext):
    """build_ext with the C compiler's command and ``-fPIC`` only (the flags come per library)."""

    def build_extensions(self):
        if self.compiler.compiler_type == "unix":
            cc = shlex.split(os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc")
            self.compiler.set_executables(compiler_so=[*cc, "-fPIC"])
        self.parallel = None  # (serial: a library's two builds compile its source to one object file)
        super().build_extensions()


setup(ext_modules=extensions(), cmdclass={"build_ext": BuildKernels})
