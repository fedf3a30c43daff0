"""The feeder as a map: bus positions, line segments, and per-bus values from per-channel ones.

Positions come from the feeder's BusXY file (``Feeder.bus_xy``). A bus without a coordinate
(ieee123 has two) is placed next to its placed neighbours; a feeder without any coordinate
gets a tree layout (x = hops from the first bus, y = order within that depth), so every bus
is one point and every line one strip. Lines are the feeder's unique undirected edges (lines
and transformers; the three single-phase regulator transformers between the same two buses
are one line on the map).

Per-second values per bus (numpy, ``[T, n_bus]``, NaN where a bus has no value):

* :meth:`FeederMap.bus_voltage`: the monitored channel of the bus farthest from 1 pu;
* :meth:`FeederMap.bus_max`: the largest per-channel value;
* :meth:`FeederMap.bus_vo`: the largest VO of the observers at a bus (per inverter or per
  channel, whichever the simulator runs);
* :meth:`FeederMap.bus_vi`: the imbalance of a three-phase bus.

Colours are plain numpy (no matplotlib): :func:`voltage_colors` (diverging around 1 pu) and
:func:`stress_colors` (sequential, for VO / VI), both RGBA ``uint8``; :func:`voltage_legend`
and :func:`stress_legend` are their swatches, drawn on the map at :meth:`FeederMap.legend_xy`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

NAN_RGBA = (150, 150, 150, 255)


@dataclass(frozen=True)
class FeederMap:
    feeder: str
    bus_names: tuple[str, ...]
    xy: np.ndarray  # [nb, 2], finite
    placed: np.ndarray  # [nb] bool: True where the coordinate is the BusXY file's
    lines: np.ndarray  # [nl, 2] bus indices
    channel_bus: np.ndarray  # [C] bus index of each monitored channel
    imbalance_bus: np.ndarray  # [n3] bus index of each imbalance bus
    inverter_bus: np.ndarray  # [N] bus index of each inverter
    inverter_phase: np.ndarray  # [N] 0/1/2 = a/b/c, 3 = three-phase
    inverter_xy: np.ndarray  # [N, 2]: the bus position, spread when several share a bus
    vo_bus: np.ndarray | None = None  # [K] bus index of each VO observer (None: the channels')

    @property
    def n_bus(self) -> int:
        return len(self.bus_names)

    @property
    def n_lines(self) -> int:
        return len(self.lines)

    @classmethod
    def from_feeder(cls, feeder, *, layout=None, vo_bus=None) -> FeederMap:
        """The map of ``feeder``; ``layout`` (a ``VoltageLayout``: the channels and three-phase
        buses a simulator watches, default the feeder's) and ``vo_bus`` (the bus name of each
        VO observer, e.g. ``FeederSimulator.vo_bus``; default one per channel) say which bus
        each per-second value belongs to."""
        watch = layout if layout is not None else feeder
        names = tuple(feeder.bus_names)
        index = {b: i for i, b in enumerate(names)}
        lines = _unique_lines(feeder.edges, index)
        xy = np.asarray(feeder.bus_xy, dtype=np.float64).reshape(len(names), 2)
        placed = np.isfinite(xy).all(axis=1)
        xy = _complete_layout(xy, placed, lines)
        inv_bus = np.asarray([index[b] for b in feeder.inverter_bus], dtype=np.int64)
        return cls(
            feeder=feeder.name,
            bus_names=names,
            xy=xy,
            placed=placed,
            lines=lines,
            channel_bus=np.asarray([index[c.bus] for c in watch.channels], dtype=np.int64),
            imbalance_bus=np.asarray([index[b] for b in watch.imbalance_buses], dtype=np.int64),
            inverter_bus=inv_bus,
            inverter_phase=np.asarray(feeder.inverter_phase, dtype=np.int64),
            inverter_xy=_spread(xy, inv_bus),
            vo_bus=None if vo_bus is None else np.asarray([index[b] for b in vo_bus], dtype=np.int64),
        )

    # -- geometry ----------------------------------------------------------------------
    def strips(self) -> np.ndarray:
        """``[n_lines, 2, 2]``: one two-point strip per line."""
        return self.xy[self.lines]

    def extent(self, *, legend: bool = False) -> tuple[tuple[float, float], tuple[float, float]]:
        """``((xmin, xmax), (ymin, ymax))`` with a 5 % margin; ``legend``: with room on the right
        for the swatches of :meth:`legend_xy` and their labels."""
        lo, hi = self.xy.min(axis=0), self.xy.max(axis=0)
        pad = np.maximum((hi - lo) * 0.05, 1e-3)
        right = hi[0] + (2.0 * self._legend_gap() if legend else pad[0])
        return (float(lo[0] - pad[0]), float(right)), (float(lo[1] - pad[1]), float(hi[1] + pad[1]))

    def _legend_gap(self) -> float:
        return 0.15 * max(float(np.ptp(self.xy, axis=0).max()), 1e-3)

    def legend_xy(self, k: int) -> np.ndarray:
        """``[k, 2]``: a column of colour swatches right of the map, first at the top (a rerun 2D
        view's y axis points down); rerun writes each label under its point, so a column keeps
        them apart where a row would overlap them."""
        lo, hi = self.xy.min(axis=0), self.xy.max(axis=0)
        top = lo[1] + 0.02 * (hi[1] - lo[1])
        y = top + self.legend_step() * np.arange(k)
        return np.stack([np.full(k, hi[0] + self._legend_gap()), y], axis=1)

    def legend_step(self) -> float:
        """Distance between two legend swatches (map units)."""
        return 0.12 * max(float(np.ptp(self.xy[:, 1])), 1e-3)

    # -- per-bus values -----------------------------------------------------------------
    def bus_voltage(self, v: np.ndarray) -> np.ndarray:
        """``[T, C]`` channel voltages (pu) -> ``[T, nb]``: each bus's channel farthest from 1 pu."""
        v = np.asarray(v, dtype=np.float64)
        idx = self._bus_channel_table()  # [nb, k], -1 padded
        vals = np.where(idx >= 0, v[:, np.maximum(idx, 0)], np.nan)  # [T, nb, k]
        dev = np.where(idx >= 0, np.abs(vals - 1.0), -1.0)
        pick = dev.argmax(axis=-1)[..., None]
        return np.take_along_axis(vals, pick, axis=-1)[..., 0]

    def _bus_channel_table(self) -> np.ndarray:
        table = self.__dict__.get("_table")
        if table is None:
            counts = np.bincount(self.channel_bus, minlength=self.n_bus)
            table = np.full((self.n_bus, max(int(counts.max(initial=0)), 1)), -1, dtype=np.int64)
            fill = np.zeros(self.n_bus, dtype=np.int64)
            for c, b in enumerate(self.channel_bus):
                table[b, fill[b]] = c
                fill[b] += 1
            object.__setattr__(self, "_table", table)  # cached on the frozen dataclass
        return table

    def bus_max(self, x: np.ndarray, owner: np.ndarray | None = None) -> np.ndarray:
        """``[T, C]`` per-channel values -> ``[T, nb]`` maximum over each bus's channels
        (``owner``: the bus index of each column instead of the channels')."""
        x = np.asarray(x, dtype=np.float64)
        owner = self.channel_bus if owner is None else owner
        if x.shape[1] != len(owner):
            raise ValueError(f"{x.shape[1]} values per second for {len(owner)} owners")
        out = np.full((x.shape[0], self.n_bus), -np.inf)
        np.maximum.at(out, (slice(None), owner), x)
        out[np.isneginf(out)] = np.nan
        return out

    def bus_vo(self, vo: np.ndarray) -> np.ndarray:
        """``[T, K]`` VO per observer (per inverter or per channel) -> ``[T, nb]``: the largest VO
        at each bus (NaN where nothing is observed)."""
        vo = np.asarray(vo, dtype=np.float64)
        if self.vo_bus is not None:
            return self.bus_max(vo, self.vo_bus)
        if vo.shape[1] == len(self.channel_bus):
            return self.bus_max(vo)
        if vo.shape[1] == len(self.inverter_bus):  # a per-device observer, not declared
            return self.bus_max(vo, self.inverter_bus)
        raise ValueError(f"{vo.shape[1]} VO values per second: neither per channel nor per inverter")

    def bus_vi(self, vi_bus: np.ndarray) -> np.ndarray:
        """``[T, n3]`` imbalance per three-phase bus -> ``[T, nb]`` (NaN elsewhere)."""
        vi_bus = np.asarray(vi_bus, dtype=np.float64)
        out = np.full((vi_bus.shape[0], self.n_bus), np.nan)
        out[:, self.imbalance_bus] = vi_bus
        return out

    def line_values(self, bus_values: np.ndarray) -> np.ndarray:
        """``[T, nb]`` -> ``[T, nl]``: the value of a line's end farther from the reference.

        ``bus_values`` are voltages: the end farther from 1 pu; NaN ends are ignored.
        """
        a, b = bus_values[:, self.lines[:, 0]], bus_values[:, self.lines[:, 1]]
        pick_b = np.isnan(a) | (np.abs(b - 1.0) > np.abs(a - 1.0))
        return np.where(pick_b, b, a)


def _unique_lines(edges, index: dict[str, int]) -> np.ndarray:
    seen, out = set(), []
    for a, b in edges:
        if a not in index or b not in index or a == b:
            continue
        key = (min(index[a], index[b]), max(index[a], index[b]))
        if key not in seen:
            seen.add(key)
            out.append((index[a], index[b]))
    return np.asarray(out, dtype=np.int64).reshape(-1, 2)


def _neighbours(n: int, lines: np.ndarray) -> list[list[int]]:
    nb: list[list[int]] = [[] for _ in range(n)]
    for a, b in lines:
        nb[a].append(int(b))
        nb[b].append(int(a))
    return nb


def _complete_layout(xy: np.ndarray, placed: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """Finite positions for every bus (see the module docstring)."""
    n = len(xy)
    xy = xy.copy()
    nbrs = _neighbours(n, lines)
    if not placed.any():
        return _tree_layout(n, nbrs)
    span = float(np.ptp(xy[placed], axis=0).max()) if placed.sum() > 1 else 1.0
    step = 0.03 * (span or 1.0)
    done = placed.copy()
    for _ in range(n):  # spread from placed buses along the edges
        todo = [i for i in range(n) if not done[i] and any(done[j] for j in nbrs[i])]
        if not todo:
            break
        for k, i in enumerate(todo):
            ref = np.mean([xy[j] for j in nbrs[i] if done[j]], axis=0)
            angle = 2.0 * np.pi * (0.125 + 0.37 * k)
            xy[i] = ref + step * np.array([np.cos(angle), np.sin(angle)])
        done[todo] = True
    if not done.all():  # islands without any placed bus: a row below the map
        lo = xy[done].min(axis=0)
        rest = np.flatnonzero(~done)
        xy[rest, 0] = lo[0] + step * np.arange(len(rest))
        xy[rest, 1] = lo[1] - 2 * step
    return xy


def _tree_layout(n: int, nbrs: list[list[int]]) -> np.ndarray:
    depth = np.full(n, -1)
    xy = np.zeros((n, 2))
    row_count: dict[int, int] = {}
    for root in range(n):
        if depth[root] >= 0:
            continue
        depth[root] = 0
        queue = deque([root])
        while queue:
            i = queue.popleft()
            d = int(depth[i])
            xy[i] = (d, -row_count.get(d, 0))
            row_count[d] = row_count.get(d, 0) + 1
            for j in nbrs[i]:
                if depth[j] < 0:
                    depth[j] = d + 1
                    queue.append(j)
    return xy


def _spread(xy: np.ndarray, bus: np.ndarray) -> np.ndarray:
    """Inverter positions: their bus, on a small circle when several share a bus."""
    span = float(np.ptp(xy, axis=0).max()) or 1.0
    out = xy[bus].copy()
    for b in np.unique(bus):
        idx = np.flatnonzero(bus == b)
        if len(idx) > 1:
            angle = 2.0 * np.pi * np.arange(len(idx)) / len(idx)
            out[idx] += 0.012 * span * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return out


# -- colours ---------------------------------------------------------------------------
_DIVERGING = np.array(  # blue (low) - white (1 pu) - red (high), RdBu reversed
    [[5, 48, 97], [67, 147, 195], [209, 229, 240], [247, 247, 247], [253, 219, 199], [214, 96, 77], [103, 0, 31]],
    dtype=np.float64,
)
_SEQUENTIAL = np.array(  # pale yellow - orange - dark red, YlOrRd
    [[255, 255, 204], [254, 217, 118], [253, 141, 60], [227, 26, 28], [128, 0, 38]], dtype=np.float64
)


def _ramp(x: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """``x`` in [0, 1] (NaN allowed) -> RGBA uint8 along the colour stops."""
    x = np.asarray(x, dtype=np.float64)
    nan = ~np.isfinite(x)
    pos = np.clip(np.where(nan, 0.0, x), 0.0, 1.0) * (len(stops) - 1)
    lo = np.minimum(pos.astype(np.int64), len(stops) - 2)
    frac = (pos - lo)[..., None]
    rgb = stops[lo] * (1.0 - frac) + stops[lo + 1] * frac
    rgba = np.concatenate([rgb, np.full((*x.shape, 1), 255.0)], axis=-1).round().astype(np.uint8)
    rgba[nan] = NAN_RGBA
    return rgba


def voltage_colors(v: np.ndarray, *, half_range: float = 0.05) -> np.ndarray:
    """Voltages (pu) -> RGBA: blue below 1 pu, white at 1 pu, red above (saturating at +-half_range)."""
    return _ramp(0.5 + (np.asarray(v, dtype=np.float64) - 1.0) / (2.0 * half_range), _DIVERGING)


def stress_colors(x: np.ndarray, *, vmax: float) -> np.ndarray:
    """Non-negative VO / VI values -> RGBA from pale (0) to dark red (>= vmax)."""
    return _ramp(np.asarray(x, dtype=np.float64) / vmax, _SEQUENTIAL)


def voltage_legend(*, half_range: float = 0.05) -> tuple[np.ndarray, list[str]]:
    """Swatches of :func:`voltage_colors`: (RGBA ``[6, 4]``, labels), the last one for no value."""
    v = 1.0 + half_range * np.linspace(-1.0, 1.0, 5)
    labels = [f"<= {v[0]:.3f} pu", *(f"{x:.3f} pu" for x in v[1:-1]), f">= {v[-1]:.3f} pu", "no channel"]
    return np.concatenate([voltage_colors(v), np.array([NAN_RGBA], dtype=np.uint8)]), labels


def stress_legend(vmax: float, name: str) -> tuple[np.ndarray, list[str]]:
    """Swatches of :func:`stress_colors` from 0 to ``vmax``: (RGBA ``[5, 4]``, labels)."""
    x = np.linspace(0.0, vmax, 5)
    return stress_colors(x, vmax=vmax), [f"{name} {v:.2g}" for v in x]


def nice_ceil(x: float, floor: float = 1e-6) -> float:
    """``x`` rounded up to two significant digits (at least ``floor``): a legend's top value."""
    x = max(float(x), floor) if np.isfinite(x) else floor
    exp = int(np.floor(np.log10(x))) - 1
    return float(f"{int(np.ceil(x / 10.0**exp - 1e-9))}e{exp}")  # via text: no 0.0043000000000000001


def pack_rgba(rgba: np.ndarray) -> np.ndarray:
    """RGBA uint8 ``[..., 4]`` -> packed 0xRRGGBBAA uint32 (rerun's colour encoding)."""
    rgba = rgba.astype(np.uint32)
    return (rgba[..., 0] << 24) | (rgba[..., 1] << 16) | (rgba[..., 2] << 8) | rgba[..., 3]
