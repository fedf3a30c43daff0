"""A compiled feeder: OpenDSS circuit plus the static arrays the simulator needs.

``compile_circuit`` builds the circuit in one OpenDSS context (the upstream DSS files, the
manifest's post-compile commands, the slack voltage, and one PV "dummy load" per inverter).
``Feeder`` reads, once, everything that does not change during an episode: node order, the
voltage channels (bus, nodes, base) that derbench monitors, the inverters' terminals and
phases, nominal loads, topology and bus coordinates.

Voltage channels are rows of a complex matrix ``M`` so that ``|M @ V_node| `` gives every
channel's magnitude in pu at once: a line-to-neutral channel has one entry ``1/V_base``, a
line-to-line channel has ``+1/V_base_ll`` and ``-1/V_base_ll``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import opendssdirect

from derbench.grid.dsscontext import owned_context
from derbench.grid.manifest import Manifest, feeder_name, load_manifest
from derbench.grid.topology import nearest_nodes

PHASE_INDEX = {"a": 0, "b": 1, "c": 2, "abc": 3}
_LL_PAIRS = ((1, 2), (2, 3), (3, 1))  # ab, bc, ca
PV_PREFIX = "pv_"


class FeederError(ValueError):
    """A feeder that does not compile or contradicts its manifest."""


@dataclass(frozen=True)
class Channel:
    bus: str
    nodes: tuple[int, ...]  # (i,) line-to-neutral, (i, j) line-to-line
    base_v: float  # volts

    @property
    def label(self) -> str:
        return f"{self.bus}." + ".".join(map(str, self.nodes))


MONITOR = ("ln", "ll")
SENSING = ("mean", "first", "ll")
"""What an inverter senses: "mean" of its terminals' node-to-ground magnitudes (PyCIGAR,
``pseudo_api.get_node_voltage``), the "first" terminal node's, or "ll" line-to-line across a
delta load (derbench's earlier model)."""


@dataclass(frozen=True)
class VoltageLayout:
    """Which voltages are watched and sensed; rows of ``channel_matrix`` are channels."""

    monitor: str
    sensing: str
    channels: list[Channel]  # monitored (VO / VI), first rows of the matrix
    imbalance_buses: list[str]
    imbalance_index: np.ndarray  # [buses, 3] rows of the three-phase buses' channels
    all_channels: list[Channel]  # monitored, then the inverters' extra terminal channels
    inverter_average: np.ndarray  # [N, C_all]: inverter voltage = mean of its channels
    channel_matrix: np.ndarray  # [C_all, nodes] complex, rows in 1/volt

    @property
    def n_monitored(self) -> int:
        return len(self.channels)


def _dss_call(ctx, command: str, what: str) -> None:
    try:
        ctx.Text.Command(command)
    except opendssdirect.DSSException as err:
        raise FeederError(f"{what}: OpenDSS refused {command!r}: {err}") from err


def _parse_bus(spec: str) -> tuple[str, tuple[int, ...]]:
    name, *nodes = spec.lower().split(".")
    return name, tuple(int(n) for n in nodes)


def compile_circuit(ctx, manifest: Manifest) -> None:
    """Compile ``manifest`` into the OpenDSS context ``ctx`` and add its PV dummy loads."""
    ctx.Basic.AllowChangeDir(False)
    _dss_call(ctx, "clear", manifest.name)
    _dss_call(ctx, f'compile "{manifest.master}"', f"feeder {manifest.name}")
    for cmd in manifest.circuit_commands:
        _dss_call(ctx, cmd, f"feeder {manifest.name} manifest command")
    if manifest.source_pu is not None:
        ctx.Vsources.First()
        ctx.Vsources.PU(manifest.source_pu)
    existing = set(ctx.Loads.AllNames())
    missing = [inv.load for inv in manifest.inverters if inv.load not in existing]
    if missing:
        raise FeederError(
            f"manifest {manifest.name} names load(s) not in the circuit: {', '.join(missing)}"
        )
    for inv in manifest.inverters:
        ctx.Loads.Name(inv.load)
        bus = ctx.CktElement.BusNames()[0]
        conn = "delta" if ctx.Loads.IsDelta() else "wye"
        # Constant-power injection (model 1) with a wide voltage band, as PyCIGAR's dummy loads.
        _dss_call(
            ctx,
            f"New Load.{PV_PREFIX}{inv.load} Bus1={bus} Phases={ctx.Loads.Phases()} "
            f"Conn={conn} Model=1 kV={ctx.Loads.kV()} kW=0 kvar=0 vminpu=0.8 vmaxpu=1.2",
            f"feeder {manifest.name}",
        )
    for reg in manifest.tap_regulators:
        set_tap(ctx, reg.transformer, reg.winding, reg.tap)
    ctx.Solution.Solve()
    if not ctx.Solution.Converged():
        raise FeederError(f"feeder {manifest.name}: base power flow does not converge")


TAP_STEP = 0.00625  # 5/8 % per step, the IEEE test feeders' regulators (32 steps over +-10 %)


def set_tap(ctx, transformer: str, winding: int, steps: int) -> None:
    if transformer not in ctx.Transformers.AllNames():
        raise FeederError(f"regulator transformer {transformer!r} is not in the circuit")
    ctx.Transformers.Name(transformer)
    ctx.Transformers.Wdg(winding)
    ctx.Transformers.Tap(1.0 + TAP_STEP * steps)


class Feeder:
    """Static description of a compiled feeder (see module docstring)."""

    def __init__(self, manifest: Manifest):
        self.manifest = manifest
        self.name = manifest.name
        ctx, free = owned_context(self)  # read here, then freed (free() below)
        compile_circuit(ctx, manifest)
        self.node_names: list[str] = [n.lower() for n in ctx.Circuit.AllNodeNames()]
        node_index = {n: i for i, n in enumerate(self.node_names)}
        self._node_index = node_index

        bus_nodes: dict[str, tuple[int, ...]] = {}
        bus_kv: dict[str, float] = {}
        for bus in ctx.Circuit.AllBusNames():
            ctx.Circuit.SetActiveBus(bus)
            bus_nodes[bus.lower()] = tuple(n for n in ctx.Bus.Nodes() if 1 <= n <= 3)
            bus_kv[bus.lower()] = ctx.Bus.kVBase()
        self.bus_names = list(bus_nodes)
        self.bus_kv_ln = bus_kv

        self._bus_nodes = bus_nodes

        # Loads (all of them follow profiles) and inverters (at the manifest's loads).
        self.load_names: list[str] = [
            n for n in ctx.Loads.AllNames() if not n.startswith(PV_PREFIX)
        ]
        kw, kvar = [], []
        for name in self.load_names:
            ctx.Loads.Name(name)
            kw.append(ctx.Loads.kW())
            kvar.append(ctx.Loads.kvar())
        self.load_kw = np.asarray(kw)
        self.load_kvar = np.asarray(kvar)
        load_index = {n: i for i, n in enumerate(self.load_names)}

        # Each inverter's terminals: (bus, phase nodes, delta-connected).
        self._terminals: list[tuple[str, tuple[int, ...], bool]] = []
        self.inverter_bus: list[str] = []
        for inv in manifest.inverters:
            ctx.Loads.Name(inv.load)
            bus, nodes = _parse_bus(ctx.CktElement.BusNames()[0])
            nodes = tuple(n for n in nodes if n != 0) or (1, 2, 3)[: ctx.Loads.Phases()]
            self._terminals.append((bus, nodes, bool(ctx.Loads.IsDelta())))
            self.inverter_bus.append(bus)
        self.inverter_load_index = np.asarray(
            [load_index[inv.load] for inv in manifest.inverters], dtype=np.int64
        )
        self.inverter_phase = np.asarray(
            [PHASE_INDEX[inv.phase] for inv in manifest.inverters], dtype=np.int64
        )
        self.n_inverters = len(manifest.inverters)

        self._layouts: dict[tuple[str, str], VoltageLayout] = {}
        default = self.layout(manifest.voltage, manifest.sensing)
        # The manifest's layout, as plain attributes (viz and tests read these).
        self.channels = default.channels
        self.imbalance_buses = default.imbalance_buses
        self.imbalance_index = default.imbalance_index
        self.all_channels = default.all_channels
        self.n_monitored = default.n_monitored
        self.inverter_average = default.inverter_average
        self.channel_matrix = default.channel_matrix

        self.source_pu = manifest.source_pu
        self.edges = self._edges(ctx)
        ctx.Vsources.First()
        self.source_bus = _parse_bus(ctx.CktElement.BusNames()[0])[0]
        self.inverter_node = self._inverter_nodes()
        self.bus_xy = self._coords()
        self.regulators = manifest.tap_regulators
        self.regulator_control = manifest.regulator_control if manifest.regulator == "control" else None
        if self.regulator_control is not None:
            rc = self.regulator_control
            # The sensed node of each phase the control may watch, and the controlled
            # winding's base voltage (OpenDSS's BoostNeeded is in pu of it).
            self.regulator_sense_nodes = [self._node_index[f"{rc.bus}.{'abc'.index(p) + 1}"] for p in rc.phases]
            ctx.Transformers.Name(rc.transformer)
            ctx.Transformers.Wdg(rc.winding)
            wye = not ctx.Transformers.IsDelta() and ctx.CktElement.NumPhases() > 1
            self.regulator_base_v = ctx.Transformers.kV() * 1000.0 / (math.sqrt(3.0) if wye else 1.0)
        free()

    def _inverter_nodes(self) -> list[str]:
        """Each inverter's nearest three-phase bus (:mod:`derbench.grid.topology`); a manifest
        that names them must agree with the graph."""
        try:
            nodes = nearest_nodes(self.edges, self.imbalance_buses, self.inverter_bus, root=self.source_bus)
        except ValueError as err:
            raise FeederError(f"feeder {self.name}: {err}") from None
        for inv, node in zip(self.manifest.inverters, nodes, strict=True):
            if inv.node is not None and inv.node != node:
                raise FeederError(
                    f"feeder {self.name}: the manifest names bus {inv.node!r} as the nearest three-phase "
                    f"node of inverter {inv.load!r}, the feeder graph gives {node!r} "
                    "(python feeders/make_manifests.py --nodes rewrites them)"
                )
        return nodes

    # -- voltage layouts -----------------------------------------------------------------
    def layout(self, monitor: str, sensing: str) -> VoltageLayout:
        """Channels watched for VO / VI (``monitor``: "ln" node-to-ground, "ll" line-to-line)
        and the voltage each inverter senses (``sensing``, see :data:`SENSING`)."""
        if monitor not in MONITOR:
            raise FeederError(f"monitor must be one of {MONITOR}, got {monitor!r}")
        if sensing not in SENSING:
            raise FeederError(f"sensing must be one of {SENSING}, got {sensing!r}")
        key = (monitor, sensing)
        if key not in self._layouts:
            self._layouts[key] = self._build_layout(monitor, sensing)
        return self._layouts[key]

    def _build_layout(self, monitor: str, sensing: str) -> VoltageLayout:
        monitored: list[Channel] = []
        imbalance_buses, imbalance_rows = [], []
        for bus, nodes in self._bus_nodes.items():
            if bus in self.manifest.exclude_buses or not nodes or self.bus_kv_ln[bus] <= 0:
                continue
            chans = self._bus_channels(bus, nodes, monitor)
            if set(nodes) == {1, 2, 3}:
                imbalance_buses.append(bus)
                imbalance_rows.append([len(monitored) + k for k in range(3)])
            monitored.extend(chans)
        if len(imbalance_buses) == 0:
            raise FeederError(f"feeder {self.name} has no three-phase bus to watch for imbalance")
        inv_channels = [self._sensed_channels(*t, sensing) for t in self._terminals]
        # One matrix for every channel: the monitored ones first, then the inverter terminals.
        rows = list(monitored)
        row_of = {(c.bus, c.nodes): i for i, c in enumerate(rows)}
        pairs = []
        for k, chans in enumerate(inv_channels):
            for ch in chans:
                key = (ch.bus, ch.nodes)
                if key not in row_of:
                    row_of[key] = len(rows)
                    rows.append(ch)
                pairs.append((k, row_of[key], 1.0 / len(chans)))
        avg = np.zeros((self.n_inverters, len(rows)))
        for k, r, w in pairs:
            avg[k, r] += w
        return VoltageLayout(
            monitor=monitor, sensing=sensing, channels=monitored,
            imbalance_buses=imbalance_buses,
            imbalance_index=np.asarray(imbalance_rows, dtype=np.int64).reshape(-1, 3),
            all_channels=rows, inverter_average=avg, channel_matrix=self._matrix(rows),
        )

    def _sensed_channels(self, bus: str, nodes: tuple[int, ...], delta: bool, sensing: str) -> list[Channel]:
        if sensing == "mean":  # PyCIGAR: mean of the terminals' node-to-ground magnitudes
            return [self._channel(bus, (n,), ll=False) for n in nodes]
        if sensing == "first":  # an older PyCIGAR: the first terminal node only
            return [self._channel(bus, nodes[:1], ll=False)]
        if delta and len(nodes) == 2:  # "ll": across a delta load's terminals
            return [self._channel(bus, nodes, ll=True)]
        if delta and len(nodes) == 3:
            return [self._channel(bus, p, ll=True) for p in _LL_PAIRS]
        return [self._channel(bus, (n,), ll=False) for n in nodes]  # wye: to neutral

    # -- helpers -------------------------------------------------------------------------
    def _channel(self, bus: str, nodes: tuple[int, ...], *, ll: bool) -> Channel:
        kv = self.bus_kv_ln[bus] * (math.sqrt(3.0) if ll else 1.0)
        for n in nodes:
            if f"{bus}.{n}" not in self._node_index:
                raise FeederError(f"feeder {self.name}: node {bus}.{n} does not exist")
        return Channel(bus=bus, nodes=tuple(nodes), base_v=kv * 1000.0)

    def _bus_channels(self, bus: str, nodes: tuple[int, ...], voltage: str) -> list[Channel]:
        if voltage == "ll" and len(nodes) >= 2:
            pairs = [p for p in _LL_PAIRS if set(p) <= set(nodes)]
            return [self._channel(bus, p, ll=True) for p in pairs]
        return [self._channel(bus, (n,), ll=False) for n in sorted(nodes)]

    def _matrix(self, rows: list[Channel]) -> np.ndarray:
        m = np.zeros((len(rows), len(self.node_names)), dtype=np.complex128)
        for r, ch in enumerate(rows):
            sign = 1.0
            for n in ch.nodes:
                m[r, self._node_index[f"{ch.bus}.{n}"]] += sign / ch.base_v
                sign = -1.0
        return m

    def _edges(self, ctx) -> list[tuple[str, str]]:
        edges = []
        for cls in ("Lines", "Transformers"):
            api = getattr(ctx, cls)
            i = api.First()
            while i:
                buses = [_parse_bus(b)[0] for b in ctx.CktElement.BusNames()]
                edges.extend((buses[0], b) for b in buses[1:] if b != buses[0])
                i = api.Next()
        return edges

    def _coords(self) -> np.ndarray:
        xy = np.full((len(self.bus_names), 2), np.nan)
        path = self.manifest.bus_coords
        if path is None or not path.exists():
            return xy
        index = {b: i for i, b in enumerate(self.bus_names)}
        for line in path.read_text().splitlines():
            parts = line.replace(",", " ").split()
            if len(parts) < 3 or parts[0].startswith(("!", "/")):
                continue
            try:
                x, y = float(parts[1]), float(parts[2])
            except ValueError:
                continue
            i = index.get(parts[0].lower())
            if i is not None:
                xy[i] = (x, y)
        return xy

    def monitored_voltages(self, v_nodes: np.ndarray) -> np.ndarray:
        """Monitored channel magnitudes in pu from complex node voltages (numpy, [..., nodes])."""
        return np.abs(v_nodes @ self.channel_matrix[: self.n_monitored].T)

    def __repr__(self) -> str:
        return (
            f"Feeder({self.name!r}: {len(self.bus_names)} buses, {len(self.node_names)} nodes, "
            f"{len(self.load_names)} loads, {self.n_inverters} inverters, "
            f"{self.n_monitored} monitored {self.manifest.voltage.upper()} channels, "
            f"{len(self.imbalance_buses)} three-phase buses)"
        )


def load_feeder(name: str, regulator: str | None = None) -> Feeder:
    """The feeder called ``name`` (or a manifest path), compiled once per process;
    ``regulator``: "control" or "fixed" (:meth:`Manifest.with_regulator`), None the manifest's."""
    name = feeder_name(name)  # any case: one compiled feeder for "IEEE37" and "ieee37"
    manifest = load_manifest(name)
    return _feeder(name, manifest.with_regulator(regulator).regulator)


@lru_cache(maxsize=8)
def _feeder(name: str, regulator: str) -> Feeder:
    return Feeder(load_manifest(name).with_regulator(regulator))
