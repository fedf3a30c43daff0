"""Where an episode goes in a recording: entity paths, timeline, colours, root names.

Entity paths under each episode root (``/<label>``), all on the ``sim_time`` timeline
(controlled seconds, a duration), one row per simulated second unless noted:

=========================  ==================================================================
``voltage/worst_bus``      phase voltages a, b, c (pu) at the bus with the worst imbalance
``voltage/range``          min and max over all monitored channels (pu)
``vo_worst``, ``vi_worst`` worst VO and worst VI over the feeder
``offsets``                the agent's breakpoint offsets per phase (pu)
``power/{p,q}_{def,att}``  P (kW) / Q (kvar) injected per phase by defending / attacking parts
``attack/active``          1 inside the attack window, 0 outside
``attack/window``          :class:`rerun.StateChange` "no attack" / "attack" (at the changes)
``worst_bus``              :class:`rerun.StateChange`: name of the worst-imbalance bus
``scenario``               static :class:`rerun.TextDocument` (attack type, share, seed, ...)
``summary``                static text: the episode's metrics (logged at the end)
``map/lines``              one strip per line, coloured by voltage (per second)
``map/buses``              one point per bus, coloured by voltage (per second)
``map/vo``, ``map/vi``     second layer: VO per bus / VI per three-phase bus (per second; sent
                           after the episode, on the recording's own colour scale)
``map/attackers``          one ring per inverter's attacker part, size ~ its kVA
``map/wires``              static grey lines under the VO / VI layer
``map/legend/<layer>``     static colour swatches (``voltage``, ``vo``, ``vi``) and their
                           labels (``<layer>_labels``), in a column right of the map
=========================  ==================================================================

Outside the episode roots, ``/attack_marks/<panel>`` (:func:`derbench.viz.trace.log_attack_marks`)
holds one step series per time-series panel: the attack window drawn as data on ``sim_time``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np
import rerun as rr

TIMELINE = "sim_time"
#: Time-series entities (relative to the root) -> (trace field, series names).
SERIES: dict[str, tuple[str, tuple[str, ...]]] = {
    "voltage/worst_bus": ("v_worst_bus", ("a", "b", "c")),
    "voltage/range": ("v_range", ("min", "max")),
    "vo_worst": ("vo_worst", ("VO",)),
    "vi_worst": ("vi_worst", ("VI",)),
    "offsets": ("offsets", ("a", "b", "c")),
    "power/p_def": ("p_def", ("a", "b", "c")),
    "power/q_def": ("q_def", ("a", "b", "c")),
    "power/p_att": ("p_att", ("a", "b", "c")),
    "power/q_att": ("q_att", ("a", "b", "c")),
    "attack/active": ("attack_active", ("attack",)),
}
MAP_ENTITIES = ("map/lines", "map/buses", "map/vo", "map/vi", "map/attackers")
#: Static map entities: grey wires under the VO / VI layers, one colour legend per layer.
MAP_STATIC = ("map/wires", *(f"map/legend/{k}{s}" for k in ("voltage", "vo", "vi") for s in ("", "_labels")))
PHASE_RGB = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44]], dtype=np.float64)  # a, b, c
#: Smallest top of the VO / VI colour scales (the scale is the recording's own range).
VO_COLOR_FLOOR = 1e-5
VI_COLOR_FLOOR = 1e-4
#: Root of the attack-window markers: one step series per time-series panel, shared by the
#: episodes of a recording.
MARKS_ROOT = "attack_marks"
#: Panel key -> (trace fields whose range the step spans, fixed (lo, hi) or None).
ATTACK_MARKS: dict[str, tuple[tuple[str, ...], tuple[float, float] | None]] = {
    "voltage": (("v_worst_bus",), None),
    "vi": (("vi_worst",), None),
    "vo": (("vo_worst",), None),
    "offsets": ((), (-0.1, 0.1)),
    "q": (("q_def", "q_att"), None),
    "v_range": (("v_range",), None),
    "vo_vi": (("vo_worst", "vi_worst"), None),
    "p": (("p_def", "p_att"), None),
}
MARK_RGB = (190, 30, 160)  # magenta: no series uses it
MAP_BACKGROUND = np.array([45.0, 45.0, 50.0])  # the map views' background (see blueprint)
ATTACKER_RGB = np.array([214.0, 39.0, 40.0])
IDLE_RGB = np.array([170.0, 170.0, 170.0])  # an attacker part outside the attack window


def entity_root(label: str) -> str:
    """A label as a one-level entity path (letters, digits, ``_`` and ``-``)."""
    root = re.sub(r"[^A-Za-z0-9_\-]+", "_", label).strip("_")
    return root or "episode"


def episode_roots_for(labels: Sequence[str]) -> list[str]:
    """The entity roots of episodes labelled ``labels``: unique, never :data:`MARKS_ROOT`."""
    return unique_labels([MARKS_ROOT, *(entity_root(lab) for lab in labels)])[1:]


def unique_labels(labels: Sequence[str]) -> list[str]:
    out: list[str] = []
    for lab in labels:
        cand, k = lab, 2
        while cand in out:
            cand, k = f"{lab}_{k}", k + 1
        out.append(cand)
    return out


def series_lines(rel: str, names: tuple[str, ...], *, style: int, label: str, multi: bool) -> rr.SeriesLines:
    """The line style of time series ``rel``: phase colours, attackers lighter, the
    ``style``-th episode of a recording darker and wider (``multi``: names carry the label)."""
    if len(names) == 3:
        rgb = PHASE_RGB.copy()
    elif rel == "voltage/range":
        rgb = np.array([[90, 90, 90], [150, 150, 150]], dtype=np.float64)
    elif rel == "attack/active":
        rgb = np.array([[214, 39, 40]], dtype=np.float64)
    else:
        rgb = np.array([[214, 39, 40]] if rel == "vi_worst" else [[148, 103, 189]], dtype=np.float64)
    if rel.endswith("_att"):
        rgb = rgb + (255.0 - rgb) * 0.45  # attacker parts: lighter
    if style:
        rgb = rgb * max(0.35, 1.0 - 0.35 * style)  # later episodes: darker
    suffix = f" ({label})" if multi else ""
    kind = " att" if rel.endswith("_att") else (" def" if rel.endswith("_def") else "")
    return rr.SeriesLines(
        colors=[tuple(int(c) for c in row) for row in rgb.round()],
        names=[f"{n}{kind}{suffix}" for n in names],
        widths=[1.5 + 1.0 * style] * len(names),
    )
