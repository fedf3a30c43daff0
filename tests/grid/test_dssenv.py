"""The OpenDSS library's environment pointer follows Python's changes to the environment."""

import ctypes
import threading

import pytest

from derbench.grid import dssenv
from derbench.grid.dsscontext import owned_context

pytestmark = pytest.mark.skipif(dssenv.envp_address() is None, reason="DSS envp not found")


def _dss_environment() -> list[bytes]:
    """The entries the library sees, read through its own envp."""
    array = ctypes.c_void_p.from_address(dssenv.envp_address()).value
    entries = ctypes.cast(array, ctypes.POINTER(ctypes.c_char_p))
    out, i = [], 0
    while entries[i] is not None:
        out.append(entries[i])
        i += 1
    return out


def test_envp_is_the_current_environ_after_python_grows_it(monkeypatch):
    for i in range(300):  # enough growth for glibc to move the array
        monkeypatch.setenv(f"DERBENCH_ENV_PROBE_{i}", "x")
    dssenv.refresh()
    seen = _dss_environment()
    assert b"DERBENCH_ENV_PROBE_299=x" in seen
    environ = ctypes.c_void_p.in_dll(ctypes.CDLL(None), "environ").value
    assert ctypes.c_void_p.from_address(dssenv.envp_address()).value == environ


def test_a_context_made_on_a_thread_after_environment_changes(monkeypatch):
    class Owner:
        pass

    done = []

    def make():
        owner = Owner()
        ctx, free = owned_context(owner)
        done.append(ctx.Basic.Version().startswith("DSS C-API"))
        free()

    for i in range(300):
        monkeypatch.setenv(f"DERBENCH_ENV_PROBE_{i}", "y" * 40)
    thread = threading.Thread(target=make)
    thread.start()
    thread.join()
    assert done == [True]
