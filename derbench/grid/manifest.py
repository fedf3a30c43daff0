"""Feeder manifests: what derbench needs beyond the DSS files.

A manifest (``feeders/<name>.toml``) names the master DSS file, the commands run after it
compiles (fixed regulator taps, control mode), which loads get a PV inverter and on which
phase, which voltages are monitored and sensed (node-to-ground magnitudes, PyCIGAR's reading,
on every feeder; line-to-line is a variant), the bus-coordinate file and the regulators whose tap a scenario may move.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

PHASES = ("a", "b", "c", "abc")


def feeders_dir() -> Path:
    """The folder holding the feeder data (``$DERBENCH_FEEDERS`` or the checkout's ``feeders/``)."""
    env = os.environ.get("DERBENCH_FEEDERS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "feeders"


@dataclass(frozen=True)
class InverterSpec:
    """One PV inverter, placed at the bus of a load and sized from that load."""

    load: str  # OpenDSS load name (lower case)
    phase: str  # "a", "b", "c" (single-phase: receives that phase's offset) or "abc"


@dataclass(frozen=True)
class RegulatorSpec:
    """A regulator transformer whose tap is fixed inside an episode."""

    transformer: str
    winding: int = 2
    phase: str = "a"
    tap: int = 0  # default position in steps of 0.625 %


@dataclass(frozen=True)
class Manifest:
    name: str
    title: str
    master: Path
    voltage: str  # "ll" or "ln": how monitored voltages are measured
    sensing: str  # what an inverter senses: "mean", "first" or "ll" (derbench.grid.feeder.SENSING)
    source_pu: float | None  # slack voltage in pu; None keeps the DSS file's value
    bus_coords: Path | None
    exclude_buses: tuple[str, ...]
    commands: tuple[str, ...]
    inverters: tuple[InverterSpec, ...]
    regulators: tuple[RegulatorSpec, ...] = field(default=())

    @property
    def loads(self) -> tuple[str, ...]:
        return tuple(inv.load for inv in self.inverters)


def available_feeders() -> list[str]:
    return sorted(p.stem for p in feeders_dir().glob("*.toml"))


def load_manifest(name_or_path: str | os.PathLike) -> Manifest:
    """Read and check a manifest by feeder name (``"ieee37"``) or path to a ``.toml`` file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = feeders_dir() / f"{name_or_path}.toml"
        if not path.exists():
            raise ValueError(
                f"unknown feeder {str(name_or_path)!r}; available: {', '.join(available_feeders())}"
            )
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"manifest {path} is not valid TOML: {err}") from err
    root = path.parent

    def need(key: str):
        if key not in raw:
            raise ValueError(f"manifest {path} lacks the field {key!r}")
        return raw[key]

    voltage = need("voltage")
    if voltage not in ("ll", "ln"):
        raise ValueError(f"manifest {path}: voltage must be 'll' or 'ln', got {voltage!r}")
    sensing = str(raw.get("sensing", "mean"))
    if sensing not in ("mean", "first", "ll"):
        raise ValueError(f"manifest {path}: sensing must be 'mean', 'first' or 'll', got {sensing!r}")
    master = root / need("master")
    if not master.exists():
        raise ValueError(f"manifest {path}: master DSS file {master} does not exist")
    coords = raw.get("bus_coords")
    inverters = []
    for item in need("inverters"):
        inv = InverterSpec(load=str(item["load"]).lower(), phase=str(item["phase"]))
        if inv.phase not in PHASES:
            raise ValueError(f"manifest {path}: inverter {inv.load!r} has phase {inv.phase!r}")
        inverters.append(inv)
    if len({i.load for i in inverters}) != len(inverters):
        raise ValueError(f"manifest {path}: a load is listed twice among the inverters")
    regulators = tuple(
        RegulatorSpec(
            transformer=str(r["transformer"]).lower(),
            winding=int(r.get("winding", 2)),
            phase=str(r.get("phase", "a")),
            tap=int(r.get("tap", 0)),
        )
        for r in raw.get("regulators", [])
    )
    for reg in regulators:
        if reg.phase not in PHASES:
            raise ValueError(f"manifest {path}: regulator {reg.transformer!r} has phase {reg.phase!r}")
    return Manifest(
        name=str(raw.get("name", path.stem)),
        title=str(raw.get("title", path.stem)),
        master=master,
        voltage=voltage,
        sensing=sensing,
        source_pu=float(raw["source_pu"]) if "source_pu" in raw else None,
        bus_coords=(root / coords) if coords else None,
        exclude_buses=tuple(b.lower() for b in raw.get("exclude_buses", [])),
        commands=tuple(raw.get("commands", [])),
        inverters=tuple(inverters),
        regulators=regulators,
    )
