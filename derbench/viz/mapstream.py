"""The feeder map of one episode: static geometry and legends, then colours per second.

Voltage colours (lines, buses) and the attacker rings go out with each block of seconds;
the VO / VI layers are kept and sent after the episode (:meth:`MapStream.send_stress`) on
the recording's own colour scale, so episodes compare.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from derbench.viz.entities import ATTACKER_RGB, IDLE_RGB, MAP_BACKGROUND, TIMELINE
from derbench.viz.feedermap import (
    FeederMap,
    pack_rgba,
    stress_colors,
    stress_legend,
    voltage_colors,
    voltage_legend,
)


class MapStream:
    """Writes the ``map/...`` entities of the episode under ``/<root>``."""

    def __init__(self, rec, root: str, fmap: FeederMap):
        self.rec, self.root, self.fmap = rec, root, fmap
        self._inv_rating: np.ndarray | None = None
        self._stress: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (t, VO per bus, VI per bus)

    def path(self, rel: str) -> str:
        return f"/{self.root}/{rel}"

    def log_static(self, attacker_kva: np.ndarray) -> None:
        """Lines, wires, buses, the VO / VI points, the voltage legend and one ring per
        inverter's attacker part (``attacker_kva``: its rated kVA)."""
        rec, fm = self.rec, self.fmap
        rec.log(self.path("map/lines"), rr.LineStrips2D(fm.strips(), radii=rr.Radius.ui_points(2.0)), static=True)
        rec.log(self.path("map/wires"), rr.LineStrips2D(fm.strips(), radii=rr.Radius.ui_points(1.5),
                                                         colors=[(110, 110, 115)]), static=True)
        rec.log(self.path("map/buses"), rr.Points2D(
            fm.xy, radii=rr.Radius.ui_points(5.0), labels=list(fm.bus_names), show_labels=False,
            draw_order=35.0), static=True)
        rgba, labels = voltage_legend()
        ring = np.array([[*ATTACKER_RGB, 255.0]], dtype=np.uint8)
        self._log_legend("voltage", np.concatenate([rgba, ring]), [*labels, "attacker (ring)"])
        rec.log(self.path("map/vo"), rr.Points2D(
            fm.xy, radii=rr.Radius.ui_points(6.0), labels=list(fm.bus_names), show_labels=False), static=True)
        vi_xy = fm.xy[fm.imbalance_bus]
        rec.log(self.path("map/vi"), rr.Points2D(
            vi_xy, radii=rr.Radius.ui_points(6.0), labels=[fm.bus_names[i] for i in fm.imbalance_bus],
            show_labels=False), static=True)
        kva = np.asarray(attacker_kva, dtype=np.float64)
        self._inv_rating = np.maximum(kva, 1e-9)
        top = max(float(kva.max()), 1e-9)
        radii = 6.5 + 6.0 * np.sqrt(kva / top)  # a halo around the bus dot (radius 5), never over it
        labels = [
            f"inverter {k} at {fm.bus_names[b]} ({'abc'[p] if p < 3 else 'abc'}): attacker {kva[k]:.0f} kVA"
            for k, (b, p) in enumerate(zip(fm.inverter_bus, fm.inverter_phase, strict=True))
        ]
        rec.log(self.path("map/attackers"), rr.Points2D(
            fm.inverter_xy, radii=[rr.Radius.ui_points(float(r)) for r in radii], labels=labels,
            show_labels=False, draw_order=25.0), static=True)  # under the buses (30)

    def _log_legend(self, layer: str, rgba: np.ndarray, labels: list[str]) -> None:
        """Swatches at :meth:`FeederMap.legend_xy`, and their labels in white just below them
        (the viewer writes a label in its point's colour: unreadable for dark or grey ones)."""
        xy = self.fmap.legend_xy(len(labels))
        self.rec.log(self.path(f"map/legend/{layer}"), rr.Points2D(
            xy, colors=rgba, radii=rr.Radius.ui_points(7.0), labels=labels, show_labels=False, draw_order=50.0),
            static=True)
        below = xy + np.array([0.0, 0.3 * self.fmap.legend_step()])
        self.rec.log(self.path(f"map/legend/{layer}_labels"), rr.Points2D(
            below, colors=[(255, 255, 255)], radii=rr.Radius.ui_points(0.5), labels=labels, show_labels=True,
            draw_order=45.0), static=True)

    def send(self, idx, t: np.ndarray, block: dict[str, np.ndarray]) -> None:
        """Colours of a block of seconds (``idx``: its time column; ``block``: the episode's
        per-second arrays ``v``, ``vo``, ``vi_bus``, ``inv_p``, ``inv_q``, ``attack_active``)."""
        fm = self.fmap
        bus_v = fm.bus_voltage(block["v"])
        colors = {
            "map/buses": pack_rgba(voltage_colors(bus_v)),
            "map/lines": pack_rgba(voltage_colors(fm.line_values(bus_v))),
        }
        self._stress.append((t, fm.bus_vo(block["vo"]), np.asarray(block["vi_bus"], dtype=np.float64)))
        if self._inv_rating is not None:
            s_att = np.hypot(block["inv_p"][:, 1], block["inv_q"][:, 1])  # [k, N] attacker |S|
            level = np.clip(s_att / self._inv_rating, 0.0, 1.0)
            on = block["attack_active"][:, None]
            # opaque, faded towards the background: the viewer draws translucent points last,
            # over the bus dots, whatever their draw order
            mix = np.where(on, 0.35 + 0.65 * level, 0.3)[..., None]
            rgb = MAP_BACKGROUND + (np.where(on[..., None], ATTACKER_RGB, IDLE_RGB) - MAP_BACKGROUND) * mix
            rgba = np.concatenate([rgb, np.full((*level.shape, 1), 255.0)], axis=-1)
            colors["map/attackers"] = pack_rgba(rgba.round())
        self._send_colors(idx, colors)

    def _send_colors(self, idx, colors: dict[str, np.ndarray]) -> None:
        for rel, c in colors.items():
            n, width = c.shape
            cls = rr.LineStrips2D if rel == "map/lines" else rr.Points2D
            self.rec.send_columns(self.path(rel), indexes=idx,
                                  columns=cls.columns(colors=c.reshape(-1)).partition(np.full(n, width)))

    def stress_max(self) -> tuple[float, float]:
        """The largest per-bus VO and VI of the episode (NaN when nothing was recorded)."""
        if not self._stress:
            return float("nan"), float("nan")
        vo = np.concatenate([s[1] for s in self._stress])
        vi = np.concatenate([s[2] for s in self._stress])
        return (float(np.nanmax(vo)) if np.isfinite(vo).any() else float("nan"),
                float(np.nanmax(vi)) if np.isfinite(vi).any() else float("nan"))

    def send_stress(self, vo_max: float, vi_max: float) -> None:
        """The VO / VI map layers of the whole episode, pale at 0 and dark red at ``vo_max`` /
        ``vi_max`` (the recording's largest values, so a bus's colour says where it stands
        within the episode rather than saturating or staying pale), and their legends."""
        if not self._stress:
            return
        t = np.concatenate([s[0] for s in self._stress])
        vo = np.concatenate([s[1] for s in self._stress])
        vi = np.concatenate([s[2] for s in self._stress])
        self._stress = []
        idx = [rr.TimeColumn(TIMELINE, duration=t.astype(np.int64))]
        self._send_colors(idx, {"map/vo": pack_rgba(stress_colors(vo, vmax=vo_max)),
                                "map/vi": pack_rgba(stress_colors(vi, vmax=vi_max))})
        self._log_legend("vo", *stress_legend(vo_max, "VO"))
        self._log_legend("vi", *stress_legend(vi_max, "VI"))
