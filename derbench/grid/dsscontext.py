"""OpenDSS contexts that are freed: :func:`owned_context` ties one to the object using it.

DSS-Python, AltDSS and OpenDSSDirect.py each keep a class-level map from a context's pointer
to its wrapper (``WeakKeyDictionary``). Each wrapper holds that pointer, so the weak key never
dies and no context is ever disposed: every env built leaked its contexts (IEEE 13: ~2 MiB
each, an OpenDSS env ~9 MiB). Popping the maps' entries lets the pointer's ``ffi.gc``
destructor (``ctx_Dispose``) run once the user's last reference goes.
"""

from __future__ import annotations

import weakref

import opendssdirect

from derbench.grid import dssenv

__all__ = ["forget", "owned_context"]


def _registries() -> list:
    """The maps, the event-callback manager's first (its callbacks must go off first)."""
    from altdss.AltDSS import AltDSS
    from dss._cffi_api_util import CffiApiUtil
    from dss.IDSS import IDSS
    from dss_python_backend.events import EventCallbackManager
    from opendssdirect.OpenDSSDirect import OpenDSSDirect

    return [EventCallbackManager._ctx_to_manager, CffiApiUtil._ctx_to_util, IDSS._ctx_to_dss,
            OpenDSSDirect._ctx_to_dss, AltDSS._ctx_to_dss]


def forget(ptr) -> None:
    """Drop the context ``ptr`` from the wrappers' maps (C callbacks off first: they look the
    context up there); it is disposed when its last wrapper is collected."""
    maps = _registries()
    manager = maps[0].get(ptr)
    if manager is not None:
        manager.unregister_all()
    util = maps[1].get(ptr)
    if util is not None:
        # Its __del__ would unregister again through a new manager, which would keep ptr.
        util.unregister_callbacks = _nothing
    for registry in maps:
        registry.pop(ptr, None)


def _nothing() -> None:
    pass


def owned_context(owner) -> tuple[opendssdirect.OpenDSSDirect, weakref.finalize]:
    """A fresh OpenDSSDirect context, forgotten when ``owner`` is collected, and the finalizer
    (call it to forget the context now, e.g. in a ``close``; it runs once)."""
    dssenv.refresh()  # ctx_New reads the environment through a copy that may dangle
    ctx = opendssdirect.NewContext()
    return ctx, weakref.finalize(owner, forget, ctx._api_util.ctx)
