"""Simulation engines: which code simulates a feeder second, chosen by one name.

Three engines, each a power flow plus the device dynamics (inverters, observers, attacks,
tap control, statistics) of :class:`~derbench.envs.simulator.FeederSimulator`:

* ``"opendss"``: OpenDSS's power flow (``opendssdirect.py``) with the torch device dynamics;
  the reference the other engines are held to (docs/performance.md, "Engines").
* ``"torch"``: everything as eager torch tensor code (:class:`~derbench.grid.torch_backend.
  TorchBackend`), the readable definition of the model; on any torch device (the GPU path).
* ``"compiled"``: the same model as compiled C loops on the CPU (the package's kernels,
  ``derbench/native``), the fastest engine on a CPU.

``"auto"`` (the default everywhere) is resolved once, when an env or a run starts, to the
fastest engine present: ``"compiled"`` on the CPU when its kernels load, else ``"torch"``.
What a run stores (its config, its records) is always the resolved name.

Configs and policies written before the engines had names said ``backend="torch"`` with
``env.fuse=true`` for the compiled engine: :func:`from_fuse` maps them, with one line.
"""

from __future__ import annotations

import sys

__all__ = ["CHOICES", "ENGINES", "REFERENCE", "compiled_available", "from_fuse", "resolve"]

ENGINES = ("opendss", "torch", "compiled")
CHOICES = ("auto", *ENGINES)
REFERENCE = "opendss"
"""The engine the leaderboard scores on, so rows stay comparable whatever trained them."""

_said: set[str] = set()


def _say_once(line: str) -> None:
    if line not in _said:
        _said.add(line)
        print(f"derbench: {line}", file=sys.stderr)


def compiled_available() -> tuple[bool, str]:
    """Whether the compiled engine's kernels load here, and if not, why (one line)."""
    try:
        from derbench.der import fused
    except Exception as err:  # a broken build is a reason, not a crash
        return False, f"its kernels do not import ({err})"
    if not fused.available():
        return False, "the package's kernels are not built and no C compiler is on the PATH"
    return True, ""


def resolve(name: str | None, device="cpu") -> str:
    """The concrete engine ``name`` ("auto" or None: the fastest present) means on ``device``."""
    name = "auto" if name is None else str(name).strip().lower()
    if name not in CHOICES:
        raise ValueError(f"unknown engine {name!r}; choose from {', '.join(CHOICES)}")
    import torch  # (here: naming the engines imports nothing heavy, e.g. for --help)

    dev = torch.device(device)
    if name == "compiled":
        if dev.type != "cpu":
            raise ValueError(f"the compiled engine runs on the CPU, not on {dev}: use 'torch' there")
        ok, why = compiled_available()
        if not ok:
            raise ValueError(f"the compiled engine is not available: {why}; use 'torch' or 'opendss'")
        return name
    if name != "auto":
        return name
    if dev.type != "cpu":
        return "torch"
    ok, why = compiled_available()
    if ok:
        return "compiled"
    _say_once(f"the compiled engine is not available ({why}); simulating on the torch engine")
    return "torch"


def from_fuse(backend: str | None, fuse) -> str:
    """The engine an old ``(backend, env.fuse)`` pair meant, said in one line."""
    fuse = fuse if isinstance(fuse, bool) else str(fuse).strip().lower() in ("1", "true", "yes", "on")
    old = "auto" if backend is None else str(backend)
    if fuse:
        if old == "opendss":
            raise ValueError("fuse=True was an option of the torch backend, not of 'opendss'")
        new = "compiled"
    else:
        new = "torch" if old in ("torch", "compiled") else old
    line = f"env.fuse={str(fuse).lower()} with backend '{old}' is the engine '{new}' (fuse is gone: set backend='{new}')"
    _say_once(line)
    return new
