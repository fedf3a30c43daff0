"""derbench.native: the installed kernels load with no compile, the build at first use is cached
on disk (one compile per key, published whole), and without either a clear one-line error."""

from __future__ import annotations

import ctypes
import importlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from derbench import native
from derbench.native.libraries import LIBRARIES, SRC, V3

ROOT = Path(native.__file__).resolve().parents[2]  # (the directory holding the derbench package)
SMALL = LIBRARIES["attack_record"]  # (the quickest to compile)

# A fresh interpreter that imports derbench.native alone (not derbench/__init__, which imports
# torch and the envs: seconds), then runs the body and prints json of `out`.
_PRELUDE = f"""
import json, sys, types
pkg = types.ModuleType("derbench"); pkg.__path__ = [{str(ROOT / "derbench")!r}]; sys.modules["derbench"] = pkg
from derbench import native
from derbench.native.libraries import LIBRARIES
out = {{}}
"""


def _run(body: str, **env) -> dict:
    done = subprocess.run([sys.executable, "-c", _PRELUDE + body + "\nprint(json.dumps(out))"],
                          env={**os.environ, **env}, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_no_c_source_in_python_modules():
    hits = [str(p) for p in (ROOT / "derbench").rglob("*.py") if "#include" in p.read_text()]
    assert hits == []


def test_defined_constants_equal_the_python_ones():
    text = (SRC / "constants.h").read_text()
    found = re.findall(r"#define (\w+) (\S+)\s*/\* (derbench(?:\.\w+)+)\.(\w+) \*/", text)
    assert {name for name, *_ in found} == {"NREG", "DAMP_AFTER", "HOP_AFTER", "UNDAMP_AFTER"}
    for name, value, module, constant in found:
        assert int(value) == getattr(importlib.import_module(module), constant), name


def test_installed_libraries_load_without_a_compiler(tmp_path):
    installed = {name: [native._installed(spec, s) for s, _ in native._builds(spec)] for name, spec in LIBRARIES.items()}
    if not all(p is not None for paths in installed.values() for p in paths):
        pytest.skip(f"the package's libraries are not (all) built here: {installed}")
    stale = [n for n, spec in LIBRARIES.items() if not all(
        native._fresh(ctypes.CDLL(str(p)), spec, f) for p, (_, f) in zip(installed[n], native._builds(spec)))]
    if stale:
        pytest.skip(f"installed libraries built from other sources: {stale} (rebuild: ./scripts/bootstrap.sh)")
    out = _run("""
out["available"] = native.available()
for name in LIBRARIES:
    lib = native.Library(name, name, lambda lib: None)
    lib.get()
    out[name] = lib.origin
out["counts"] = native.counts
""", CC="/nonexistent", DERBENCH_CACHE=str(tmp_path))
    assert out.pop("available") is True
    assert out.pop("counts")["compiled"] == 0
    assert out == {name: "installed" for name in LIBRARIES}
    assert list(tmp_path.iterdir()) == []


def test_a_build_is_cached_once_per_key(tmp_path, monkeypatch):
    if native.compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("DERBENCH_CACHE", str(tmp_path))
    before = dict(native.counts)
    first = native.jit_build(SMALL)
    mtime = first.stat().st_mtime_ns
    assert native.jit_build(SMALL) == first
    assert native.counts["compiled"] == before["compiled"] + 1
    assert native.counts["cache hits"] == before["cache hits"] + 1
    assert first.stat().st_mtime_ns == mtime
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # (no temporary file left)
    # another process finds it: no compile
    out = _run("""
out["path"] = str(native.jit_build(LIBRARIES["attack_record"]))
out["counts"] = native.counts
""")
    assert out["path"] == str(first) and out["counts"]["compiled"] == 0 and out["counts"]["cache hits"] == 1


def test_the_cache_key_follows_sources_headers_and_flags(tmp_path):
    if native.compiler() is None:
        pytest.skip("no C compiler")
    src, cache = tmp_path / "src", tmp_path / "cache"
    shutil.copytree(SRC, src)
    paths = [native.jit_build(SMALL, src=src, cache=cache)]
    with open(src / SMALL.source, "a") as fh:
        fh.write("/* edited */\n")
    paths.append(native.jit_build(SMALL, src=src, cache=cache))
    with open(src / "template.h", "a") as fh:  # (a header it does not even include)
        fh.write("/* edited */\n")
    paths.append(native.jit_build(SMALL, src=src, cache=cache))
    paths.append(native.jit_build(SMALL, flags=("-O1",), src=src, cache=cache))
    assert len(set(paths)) == 4 and all(p.is_file() for p in paths)


def test_processes_building_at_once_publish_one_whole_file(tmp_path):
    if native.compiler() is None:
        pytest.skip("no C compiler")
    body = """
import ctypes
path = native.jit_build(LIBRARIES["attack_record"])
out["path"], out["ok"] = str(path), hasattr(ctypes.CDLL(str(path)), "attack_record")
"""
    env = {**os.environ, "DERBENCH_CACHE": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", _PRELUDE + body + "\nprint(json.dumps(out))"], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    results = [json.loads(o.strip().splitlines()[-1]) for o, _ in outs]
    assert all(r["ok"] for r in results) and len({r["path"] for r in results}) == 1
    assert [p.name for p in tmp_path.iterdir()] == [Path(results[0]["path"]).name]


def test_no_compiler_and_no_library_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent")
    monkeypatch.setenv("DERBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "HERE", tmp_path)  # (no installed library there)
    assert native.compiler() is None
    assert not native.available() and not native.available("tap_control")
    lib = native.Library("tap_control", "the fused tap control", lambda lib: None)
    assert not lib.available()
    with pytest.raises(RuntimeError) as info:
        lib.get()
    message = str(info.value)
    assert "\n" not in message and message.startswith("the fused tap control needs")
    assert "C compiler" in message and "torch engine works without" in message


def _both_builds(name: str) -> bool:
    spec = LIBRARIES[name]
    return native._cpu_has_v3() and (native.compiler() is not None or all(native._installed(spec, s) for s in ("", V3)))


@pytest.mark.skipif(not _both_builds("fused_step"), reason="needs an x86-64-v3 CPU and both builds of fused_step")
def test_baseline_and_x86_64_v3_builds_agree_bit_for_bit(monkeypatch):
    """The two builds of a kernel give the same bits (the baseline's FMAs are libm's fma). At an
    even branch count: at an odd one GCC 12 fuses ``current``'s float64 scalar tail on
    x86-64-v3 (libraries.py), as the ``-march=native`` builds did."""
    from derbench.grid import fused

    libs = []
    for baseline in (True, False):
        if baseline:
            monkeypatch.setenv("DERBENCH_NATIVE_BASELINE", "1")
        else:
            monkeypatch.delenv("DERBENCH_NATIVE_BASELINE")
        lib, _ = native.load(LIBRARIES["fused_step"], "the fused step")
        fused._declare(lib)
        libs.append(lib)
    g = torch.Generator().manual_seed(0)
    b, nb, nc = 5, 36, 11
    u = torch.randn(b, nb, dtype=torch.complex128, generator=g)
    vm2 = (u * u.conj()).real.contiguous()
    abc = torch.randn(b, 3, 2, nb, dtype=torch.float64, generator=g)
    table = fused.FusedStep.table(torch.randn(3, nb, nc, dtype=torch.complex128, generator=g))
    sel, base = torch.tensor([0, 2, 1, 2, 0]), torch.randn(b, nc, dtype=torch.complex128, generator=g)
    new = u + 0.01 * torch.randn(b, nb, dtype=torch.complex128, generator=g)
    prev, beta = torch.full((b,), 1e-3, dtype=torch.float64), torch.full((b, 1), 0.5, dtype=torch.float64)
    outs = []
    for lib in libs:
        step = fused.FusedStep(torch.float64)
        step._current, step._check, step._gather_mm = lib.current_, lib.check_, lib.gather_mm_
        j = step.current(u, vm2, abc)
        chk = step.check(new, u, vm2, prev, vm2 * 0.5, vm2 * 2.0, 1e-6, beta)
        outs.append([j, step.gather_mm(j, table, sel, base), *chk[:6]])
    assert libs[0]._name != libs[1]._name
    for x, y in zip(*outs):
        assert torch.equal(torch.view_as_real(x) if x.is_complex() else x, torch.view_as_real(y) if y.is_complex() else y)
