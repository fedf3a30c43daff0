"""Feeder manifests: what derbench needs beyond the DSS files.

A manifest (``feeders/<name>.toml``) names the master DSS file, the commands run after it
compiles (fixed regulator taps, control mode), which loads get a PV inverter, on which
phase and with which nearest three-phase bus (its deployed agent's node), the inverters' size
(``pv_size``: peak PV per unit of the load's nominal kW; 1 unless a feeder says otherwise),
which voltages are monitored and sensed (node-to-ground magnitudes, PyCIGAR's reading, on every feeder;
line-to-line is a variant), the bus-coordinate file, the regulators whose tap a scenario may move
and, where the feeder has one, a regulator under time-mode tap control (``[regulator_control]``).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

PHASES = ("a", "b", "c", "abc")


def feeders_dir() -> Path:
    """The folder holding the feeder data: ``$DERBENCH_FEEDERS`` when set, else the installed
    package ``derbench.feeders`` (the repository's top-level ``feeders/``, mapped into the
    package by pyproject.toml), as a real folder: OpenDSS reads the DSS files by path."""
    env = os.environ.get("DERBENCH_FEEDERS")
    if env:
        return Path(env)
    return _package_feeders()


@lru_cache(maxsize=1)
def _package_feeders() -> Path:
    try:
        root = resources.files("derbench.feeders")
    except ModuleNotFoundError:  # a source tree on sys.path without an install: the checkout's
        return Path(__file__).resolve().parents[2] / "feeders"
    if isinstance(root, Path):  # an installed (or editable) package on the filesystem
        return root
    return _extracted(root)  # a zip or other loader: copied once to a temporary folder


def _extracted(root: Traversable) -> Path:
    """Copy a non-filesystem package tree to a temporary folder removed at exit (Python 3.11's
    ``importlib.resources.as_file`` takes files only, and the DSS files redirect to each other)."""
    import atexit
    import shutil
    import tempfile

    out = Path(tempfile.mkdtemp(prefix="derbench-feeders-"))
    atexit.register(shutil.rmtree, out, ignore_errors=True)

    def copy(node: Traversable, dest: Path) -> None:
        for child in node.iterdir():
            if child.is_dir():
                (dest / child.name).mkdir()
                copy(child, dest / child.name)
            else:
                (dest / child.name).write_bytes(child.read_bytes())

    copy(root, out)
    return out


def feeder_name(name: str) -> str:
    """The feeder ``name`` as its manifest is called, matched case-insensitively
    (``"IEEE37"`` -> ``"ieee37"``); a manifest path or an unknown name is returned unchanged
    (:func:`load_manifest` names the choices). The one place feeder names are normalised."""
    text = str(name)
    if text.endswith(".toml") or os.sep in text:
        return text
    known = available_feeders()
    if text in known:
        return text
    folded = {k.casefold(): k for k in known}
    return folded.get(text.casefold(), text)


@dataclass(frozen=True)
class InverterSpec:
    """One PV inverter, placed at the bus of a load and sized from that load."""

    load: str  # OpenDSS load name (lower case)
    phase: str  # "a", "b", "c" (single-phase: receives that phase's offset) or "abc"
    node: str | None = None  # nearest three-phase bus (derbench.grid.topology); None: computed


@dataclass(frozen=True)
class RegulatorSpec:
    """A regulator transformer whose tap is fixed inside an episode."""

    transformer: str
    winding: int = 2
    phase: str = "a"
    tap: int = 0  # default position in steps of 0.625 %


REGULATOR_MODES = ("control", "fixed")


@dataclass(frozen=True)
class RegControlSpec:
    """A ganged regulator whose taps a time-mode RegControl moves inside the episode.

    Settings as OpenDSS's RegControl reads them: ``vreg`` and ``band`` in volts on the PT
    secondary, ``delay_s`` before the first tap of an excursion, ``tap_delay_s`` between
    the following ones. ``bus`` is the regulated bus; a scenario picks which of its nodes
    (``phases``) the control senses. ``commands`` install the regulator in the circuit.
    """

    transformer: str
    bus: str
    vreg: float
    band: float
    ptratio: float
    winding: int = 2
    delay_s: float = 15.0
    tap_delay_s: float = 30.0
    tap: int = 0  # position at reset, steps of 0.625 %
    max_tap_change: int = 16  # OpenDSS MaxTapChange; 0 freezes the tap
    phases: tuple[str, ...] = ("a", "b", "c")
    commands: tuple[str, ...] = ()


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
    regulator_control: RegControlSpec | None = None
    regulator: str = "fixed"  # "control": the [regulator_control] regulator; "fixed": ``regulators``
    pv_size: float = 1.0  # each inverter's peak PV in units of its load's nominal kW

    def with_regulator(self, mode: str | None) -> Manifest:
        """This feeder with its regulator under time-mode control or with fixed taps (None:
        the manifest's own choice)."""
        mode = mode or self.regulator
        if mode not in REGULATOR_MODES:
            raise ValueError(f"regulator must be one of {REGULATOR_MODES}, got {mode!r}")
        if mode == self.regulator:
            return self
        if mode == "fixed":
            return replace(self, regulator="fixed")
        if self.regulator_control is None:
            raise ValueError(f"feeder {self.name} has no [regulator_control]; use regulator='fixed'")
        return replace(self, regulator="control")

    @property
    def circuit_commands(self) -> tuple[str, ...]:
        """Commands run after the master file: the manifest's, then the controlled regulator's."""
        if self.regulator == "control":
            return self.commands + self.regulator_control.commands
        return self.commands

    @property
    def tap_regulators(self) -> tuple[RegulatorSpec, ...]:
        """The regulators whose taps the backends set: the controlled one, or the fixed ones."""
        if self.regulator == "control":
            rc = self.regulator_control
            return (RegulatorSpec(rc.transformer, rc.winding, "abc", rc.tap),)
        return self.regulators

    @property
    def loads(self) -> tuple[str, ...]:
        return tuple(inv.load for inv in self.inverters)


def available_feeders() -> list[str]:
    return sorted(p.stem for p in feeders_dir().glob("*.toml"))


def load_manifest(name_or_path: str | os.PathLike) -> Manifest:
    """Read and check a manifest by feeder name (``"ieee37"``) or path to a ``.toml`` file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = feeders_dir() / f"{feeder_name(name_or_path)}.toml"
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
        node = item.get("node")
        inv = InverterSpec(load=str(item["load"]).lower(), phase=str(item["phase"]),
                           node=None if node is None else str(node).lower())
        if inv.phase not in PHASES:
            raise ValueError(f"manifest {path}: inverter {inv.load!r} has phase {inv.phase!r}")
        inverters.append(inv)
    if len({i.node is None for i in inverters}) > 1:
        raise ValueError(f"manifest {path}: some inverters name their three-phase node and some do not")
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
    pv_size = float(raw.get("pv_size", 1.0))
    if not 0.0 < pv_size <= 10.0:
        raise ValueError(f"manifest {path}: pv_size must be in (0, 10], got {pv_size}")
    control = _regulator_control(raw.get("regulator_control"), path)
    mode = str(raw.get("regulator", "control" if control else "fixed"))
    if mode not in REGULATOR_MODES or (mode == "control" and control is None):
        raise ValueError(f"manifest {path}: regulator must be 'fixed' or, with [regulator_control], 'control'")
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
        regulator_control=control,
        regulator=mode,
        pv_size=pv_size,
    )


def _regulator_control(raw: dict | None, path: Path) -> RegControlSpec | None:
    if raw is None:
        return None
    known = {f.name for f in fields(RegControlSpec)}
    unknown = set(raw) - known
    if unknown:
        raise ValueError(f"manifest {path}: [regulator_control] has unknown keys {sorted(unknown)}")
    try:
        spec = RegControlSpec(
            transformer=str(raw["transformer"]).lower(), bus=str(raw["bus"]).lower(),
            vreg=float(raw["vreg"]), band=float(raw["band"]), ptratio=float(raw["ptratio"]),
            winding=int(raw.get("winding", 2)), delay_s=float(raw.get("delay_s", 15.0)),
            tap_delay_s=float(raw.get("tap_delay_s", 30.0)), tap=int(raw.get("tap", 0)),
            max_tap_change=int(raw.get("max_tap_change", 16)),
            phases=tuple(str(p) for p in raw.get("phases", ("a", "b", "c"))),
            commands=tuple(str(c) for c in raw.get("commands", ())),
        )
    except KeyError as err:
        raise ValueError(f"manifest {path}: [regulator_control] lacks {err.args[0]!r}") from err
    if not spec.phases or any(p not in ("a", "b", "c") for p in spec.phases):
        raise ValueError(f"manifest {path}: [regulator_control] phases must be among a, b, c")
    if min(spec.vreg, spec.band, spec.ptratio) <= 0 or min(spec.delay_s, spec.tap_delay_s) < 0:
        raise ValueError(f"manifest {path}: [regulator_control] needs vreg, band, ptratio > 0 and delays >= 0")
    if not -16 <= spec.tap <= 16 or spec.max_tap_change < 0:
        raise ValueError(f"manifest {path}: [regulator_control] tap must be in [-16, 16], max_tap_change >= 0")
    return spec
