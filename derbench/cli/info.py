"""``derbench info``: the versions and the machine that decide a result, one per line.

    derbench info
    derbench info --json

derbench, torch, torchrl, tensordict, OpenDSS (the DSS C-API under opendssdirect.py and
dss_python), gymnasium, numpy, Python, the CPU model, the instruction set torch's kernels use
(torch.backends.cpu.get_cpu_capability()) and the simulation engines present here. Paste it
into a bug report, or keep it beside a result.
"""

from __future__ import annotations

import json
import platform
import sys
from importlib import metadata

from derbench.machine import cpu_model

DISTRIBUTIONS = (
    ("derbench", "derbench"), ("torch", "torch"), ("torchrl", "torchrl"),
    ("tensordict", "tensordict"), ("opendssdirect.py", "opendssdirect.py"),
    ("dss_python", "dss-python"), ("dss_python_backend", "dss_python_backend"),
    ("gymnasium", "gymnasium"), ("numpy", "numpy"),
)


def register(sub) -> None:
    p = sub.add_parser("info", help="print the versions and the machine that decide a result",
                       description=__doc__)
    p.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    p.set_defaults(func=run)


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _dss_c_api() -> str:
    """The DSS C-API (OpenDSS's engine) version line, e.g. '0.14.5 (OpenDSS SVN 3723)'."""
    try:
        import opendssdirect

        text = opendssdirect.Basic.Version()
    except Exception as err:  # a broken install is a line of the report, not a crash
        return f"unavailable ({type(err).__name__}: {err})"
    first = text.splitlines()[0] if text else ""
    words = first.split()
    try:
        version = words[words.index("version") + 1]
    except (ValueError, IndexError):
        return first or "unknown"
    svn = first.split("based on ", 1)[1].split(" [", 1)[0] if "based on " in first else ""
    return f"{version} ({svn})" if svn else version


def collect() -> dict[str, str]:
    """Every line of the report as ``{name: value}``, in order."""
    out = {name: _version(dist) for name, dist in DISTRIBUTIONS}
    out["dss_c_api"] = _dss_c_api()
    out["python"] = f"{platform.python_version()} ({platform.python_implementation()}, {sys.platform})"
    out["cpu"] = f"{cpu_model()} ({platform.machine()})"
    try:
        import torch

        out["cpu_capability"] = str(torch.backends.cpu.get_cpu_capability())
        out["torch_threads"] = str(torch.get_num_threads())
    except Exception as err:
        out["cpu_capability"] = f"unavailable ({type(err).__name__})"
    from derbench.envs.engine import ENGINES, compiled_available

    ok, why = compiled_available()
    present = [e for e in ENGINES if e != "compiled" or ok]
    out["engines"] = ", ".join(present) + ("" if ok else f" (compiled: {why})")
    return out


def run(args) -> int:
    report = collect()
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        width = max(map(len, report))
        for key, value in report.items():
            print(f"{key:<{width}}  {value}")
    return 0
