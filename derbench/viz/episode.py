"""Stream evaluation episodes to rerun, one entity root per episode, at 1 s resolution.

:func:`record_episodes` runs several policies on the same scenario as the rows of ONE
batched environment (a row per policy, same scenario seed), so "no defence vs trained
policy" costs about one episode. Every simulated second is buffered; every ``flush_every``
seconds (default: one agent decision, 30 s) the buffered block goes out with
``send_columns`` (one call per entity), so a live viewer follows the episode while logging
stays a small share of the runtime.

Entity paths under each root (``/<label>``), all on the ``sim_time`` timeline (controlled
seconds, a duration), one row per simulated second unless noted:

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

Outside the episode roots, ``/attack_marks/<panel>`` (:func:`log_attack_marks`) holds one
step series per time-series panel, just below the panel's data outside the attack window
and just above it inside: the attack window drawn as data on ``sim_time``.

"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import rerun as rr
import torch
from tensordict import TensorDict

from derbench.evaluation import episode_metrics
from derbench.rollout import rollout, zero_policy
from derbench.viz.feedermap import (
    FeederMap,
    nice_ceil,
    pack_rgba,
    stress_colors,
    stress_legend,
    voltage_colors,
    voltage_legend,
)

TIMELINE = "sim_time"
STREAM_KEYS = (
    "sim_time", "active", "v", "vo", "vi_bus", "vo_worst", "vi_worst", "worst_bus", "v_worst_bus",
    "offsets", "p_def", "q_def", "p_att", "q_att", "inv_p", "inv_q", "attack_active",
)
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
#: Root of the attack-window markers: one step series per time-series panel (see
#: :func:`log_attack_marks`), shared by the episodes of a recording.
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


@dataclass
class EpisodeTrace:
    """One episode's per-second series (numpy), as streamed and as plotted."""

    label: str
    root: str
    feeder: str
    task: str
    policy: str
    scenario: dict
    attack_start_s: int
    attack_end_s: int | None
    episode_s: int
    t: np.ndarray  # [T] controlled seconds
    v_worst_bus: np.ndarray  # [T, 3]
    v_range: np.ndarray  # [T, 2] min, max
    vo_worst: np.ndarray  # [T]
    vi_worst: np.ndarray  # [T]
    worst_bus: list[str]  # [T] bus names
    offsets: np.ndarray  # [T, 3]
    p_def: np.ndarray  # [T, 3]
    q_def: np.ndarray
    p_att: np.ndarray
    q_att: np.ndarray
    attack_active: np.ndarray  # [T] bool
    metrics: dict = field(default_factory=dict)

    @property
    def attack_window(self) -> tuple[float, float]:
        end = self.attack_end_s if self.attack_end_s is not None else self.episode_s
        return float(self.attack_start_s), float(end)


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


class _NoRecording:
    """Stands in for a recording stream when only the traces are wanted."""

    def log(self, *args, **kwargs) -> None:
        pass

    def send_columns(self, *args, **kwargs) -> None:
        pass


# --------------------------------------------------------------------------------------
class EpisodeStream:
    """Writes one episode (one row of a batched rollout) under ``/<root>``."""

    def __init__(
        self,
        rec: rr.RecordingStream | None,
        root: str,
        *,
        label: str,
        fmap: FeederMap,
        feeder,
        task: str,
        policy: str,
        scenario: dict,
        cfg,
        style: int = 0,
        multi: bool = False,
        with_map: bool = True,
    ):
        self.rec, self.root, self.label = rec if rec is not None else _NoRecording(), root, label
        self.fmap, self.feeder, self.task, self.policy = fmap, feeder, task, policy
        self.scenario, self.cfg = scenario, cfg
        self.style, self.multi, self.with_map = style, multi, with_map
        self._parts: list[dict[str, np.ndarray]] = []
        self._last_attack: bool | None = None
        self._last_bus: int | None = None
        self._inv_rating: np.ndarray | None = None
        self._stress: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (t, VO per bus, VI per bus)

    def path(self, rel: str) -> str:
        return f"/{self.root}/{rel}"

    def _bus_name(self, k: int) -> str:
        """The name of three-phase bus ``k`` (the simulator's ``worst_bus`` index)."""
        return self.fmap.bus_names[self.fmap.imbalance_bus[k]]

    # -- static ------------------------------------------------------------------------
    def log_static(self, attacker_kva: np.ndarray | None = None) -> None:
        rec = self.rec
        rec.log(self.path("scenario"), rr.TextDocument(self.scenario_markdown(), media_type="text/markdown"),
                rr.AnyValues(scenario_json=json.dumps(self._meta())), static=True)
        for rel, (_, names) in SERIES.items():
            rec.log(self.path(rel), self._series_style(rel, names), static=True)
        if not self.with_map:
            return
        fm = self.fmap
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
        if attacker_kva is not None:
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

    def _meta(self) -> dict:
        return {
            "index": self.style, "label": self.label, "feeder": self.feeder.name, "task": self.task, "policy": self.policy,
            "scenario": self.scenario, "attack_start_s": self.cfg.attack_start_s,
            "attack_end_s": self.cfg.attack_end_s, "episode_s": self.cfg.episode_s, "step_s": self.cfg.step_s,
        }

    def scenario_markdown(self) -> str:
        sc, cfg = self.scenario, self.cfg
        end = f"{cfg.attack_end_s} s" if cfg.attack_end_s is not None else f"the end ({cfg.episode_s} s)"
        return "\n".join([
            f"**{self.label}**",  # a heading would take half of a small view
            f"* policy: `{self.policy}`",
            f"* feeder: **{self.feeder.name}**, task: **{self.task}**",
            "* attack: none" if sc.get("attack") == "none" else
            f"* attack: **{sc.get('attack')}**, compromised share **{100 * sc.get('share', 0):.0f} %**, "
            f"from {cfg.attack_start_s} s to {end}",
            f"* scenario seed {sc.get('seed')}, profile start {sc.get('profile_start')} s, "
            f"load x{sc.get('load_scale', 1):.2f}, PV x{sc.get('pv_scale', 1):.2f}, "
            + (f"regulator control senses phase {'abc'[sc.get('regulator_phase', 0)]}, tap {tuple(sc.get('taps', ()))} at reset"
               if self.feeder.regulator_control is not None else f"taps {tuple(sc.get('taps', ()))}"),
            f"* {cfg.episode_s} s per episode, one decision every {cfg.step_s} s",
        ])

    def _series_style(self, rel: str, names: tuple[str, ...]):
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
        if self.style:
            rgb = rgb * max(0.35, 1.0 - 0.35 * self.style)  # later episodes: darker
        suffix = f" ({self.label})" if self.multi else ""
        kind = " att" if rel.endswith("_att") else (" def" if rel.endswith("_def") else "")
        return rr.SeriesLines(
            colors=[tuple(int(c) for c in row) for row in rgb.round()],
            names=[f"{n}{kind}{suffix}" for n in names],
            widths=[1.5 + 1.0 * self.style] * len(names),
        )

    # -- per second --------------------------------------------------------------------
    def send(self, block: dict[str, np.ndarray]) -> None:
        """Log a block of consecutive seconds (arrays with a leading time axis)."""
        t = block["sim_time"]
        if len(t) == 0:
            return
        self._parts.append({k: block[k] for k in _TRACE_FIELDS_SRC})
        rec, idx = self.rec, [rr.TimeColumn(TIMELINE, duration=t.astype(np.int64))]
        v = block["v"]
        derived = {
            "v_range": np.stack([v.min(axis=1), v.max(axis=1)], axis=1),
            "attack_active": block["attack_active"].astype(np.float64),
        }
        for rel, (key, _) in SERIES.items():
            data = derived[key] if key in derived else block[key]
            rec.send_columns(self.path(rel), indexes=idx, columns=rr.Scalars.columns(scalars=data))
        self._send_states(t, block["attack_active"], block["worst_bus"])
        if self.with_map and not isinstance(self.rec, _NoRecording):  # colours only for a recording
            self._send_map(idx, t, block)

    def _send_states(self, t: np.ndarray, attack: np.ndarray, worst: np.ndarray) -> None:
        prev_a = np.concatenate([[not attack[0] if self._last_attack is None else self._last_attack], attack[:-1]])
        ch = np.flatnonzero(attack != prev_a)
        if len(ch):
            self.rec.send_columns(self.path("attack/window"), indexes=[rr.TimeColumn(TIMELINE, duration=t[ch])],
                                  columns=rr.StateChange.columns(state=["attack" if attack[i] else "no attack" for i in ch]))
        self._last_attack = bool(attack[-1])
        prev_b = np.concatenate([[-1 if self._last_bus is None else self._last_bus], worst[:-1]])
        ch = np.flatnonzero(worst != prev_b)
        if len(ch):
            names = [self._bus_name(int(worst[i])) for i in ch]
            self.rec.send_columns(self.path("worst_bus"), indexes=[rr.TimeColumn(TIMELINE, duration=t[ch])],
                                  columns=rr.StateChange.columns(state=names))
        self._last_bus = int(worst[-1])

    def _send_map(self, idx, t: np.ndarray, block: dict[str, np.ndarray]) -> None:
        fm = self.fmap
        bus_v = fm.bus_voltage(block["v"])
        colors = {
            "map/buses": pack_rgba(voltage_colors(bus_v)),
            "map/lines": pack_rgba(voltage_colors(fm.line_values(bus_v))),
        }
        # VO / VI go out at the end, on the recording's own scale (see send_stress)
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
        if not self.with_map or not self._stress:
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

    def log_summary(self, metrics: dict) -> None:
        keys = ("vo_pre_max", "vo_attack_max", "vo_attack_mean", "vi_pre_max", "vi_attack_max", "vi_attack_mean",
                "reward", "converged")
        rows = [f"| {k} | {metrics[k]:.4f} |" if isinstance(metrics[k], float) else f"| {k} | {metrics[k]} |"
                for k in keys if k in metrics]
        text = "\n".join([f"**{self.label}**", "", "| metric | value |", "|---|---|", *rows])
        self.rec.log(self.path("summary"), rr.TextDocument(text, media_type="text/markdown"),
                     rr.AnyValues(metrics_json=json.dumps(metrics, default=str)), static=True)

    # -- result ------------------------------------------------------------------------
    def trace(self, metrics: dict | None = None) -> EpisodeTrace:
        parts = self._parts
        cat = {k: (np.concatenate([p[k] for p in parts]) if parts else np.zeros((0,))) for k in _TRACE_FIELDS_SRC}
        v = cat["v"]
        v_range = np.stack([v.min(axis=1), v.max(axis=1)], axis=1) if len(v) else np.zeros((0, 2))
        return EpisodeTrace(
            label=self.label, root=self.root, feeder=self.feeder.name, task=self.task, policy=self.policy,
            scenario=self.scenario, attack_start_s=self.cfg.attack_start_s, attack_end_s=self.cfg.attack_end_s,
            episode_s=self.cfg.episode_s, t=cat["sim_time"].astype(np.int64), v_worst_bus=cat["v_worst_bus"],
            v_range=v_range, vo_worst=cat["vo_worst"], vi_worst=cat["vi_worst"],
            worst_bus=[self._bus_name(int(i)) for i in cat["worst_bus"]], offsets=cat["offsets"],
            p_def=cat["p_def"], q_def=cat["q_def"], p_att=cat["p_att"], q_att=cat["q_att"],
            attack_active=cat["attack_active"].astype(bool), metrics=dict(metrics or {}),
        )


_TRACE_FIELDS_SRC = ("sim_time", "v", "v_worst_bus", "vo_worst", "vi_worst", "worst_bus", "offsets",
                     "p_def", "q_def", "p_att", "q_att", "attack_active")


# --------------------------------------------------------------------------------------
class RowPolicy:
    """Row ``i`` of the batch acts with ``policies[i]`` (None: no defence)."""

    def __init__(self, policies: Sequence[Callable[[TensorDict], TensorDict] | None]):
        self.policies = [p or zero_policy for p in policies]

    def __call__(self, td: TensorDict) -> TensorDict:
        if len(self.policies) == 1:
            return self.policies[0](td)
        actions = [self.policies[i](td[i : i + 1].clone()).get("action") for i in range(len(self.policies))]
        return td.set("action", torch.cat(actions, dim=0).to(td.get("observation").dtype))


def _attacker_kva(env, row: int) -> np.ndarray:
    """Rated kVA of each inverter's attacker part in ``row``: share x Sbar (after the reset)."""
    sim = env.sim
    s_rated = getattr(sim, "s_rated", None)
    if s_rated is None:  # Sbar = sbar_ratio x peak PV (x the scenario's PV scale)
        scale = sim.pv_scale[row] if hasattr(sim, "pv_scale") else 1.0
        s_rated = env.cfg.sbar_ratio * sim.pv_peak * scale
    else:
        s_rated = s_rated[row]
    return (sim.share[row] * torch.as_tensor(s_rated)).detach().cpu().numpy().reshape(-1)


class _BlockHook:
    """The per-second hook: buffers seconds, sends a block every ``flush_every`` seconds."""

    def __init__(self, env, streams: list[EpisodeStream], flush_every: int):
        self.env, self.streams, self.flush_every = env, streams, max(1, int(flush_every))
        self.pending: list[list[torch.Tensor]] = []
        self.started = False
        self.log_s = 0.0

    def __call__(self, td: TensorDict) -> None:
        t0 = time.perf_counter()
        if not self.started:
            self.started = True
            sim = self.env.sim
            for row, s in enumerate(self.streams):  # the rows are reset now: scenarios are known
                s.scenario = json.loads(json.dumps(asdict(sim.scenarios[row])))  # plain data
                s.log_static(attacker_kva=_attacker_kva(self.env, row))
        # The simulator emits fresh tensors every second (its state is replaced, never written
        # in place), so they are kept as they are.
        items = dict(td.items())
        self.pending.append([items[k] for k in STREAM_KEYS])
        if len(self.pending) >= self.flush_every:
            self._flush()
        self.log_s += time.perf_counter() - t0

    def flush(self) -> None:
        t0 = time.perf_counter()
        self._flush()
        self.log_s += time.perf_counter() - t0

    def _flush(self) -> None:
        if not self.pending:
            return
        cols = list(zip(*self.pending, strict=True))
        self.pending = []
        arrays = {k: torch.stack(c, dim=1).cpu().numpy() for k, c in zip(STREAM_KEYS, cols, strict=True)}
        for row, s in enumerate(self.streams):
            m = arrays["active"][row]
            s.send({k: a[row][m] for k, a in arrays.items()})


@dataclass
class EpisodeSpec:
    label: str
    policy: Callable[[TensorDict], TensorDict] | None
    policy_name: str = "none"


def record_episodes(
    rec: rr.RecordingStream | None,
    episodes: Sequence[EpisodeSpec],
    *,
    feeder: str = "ieee37",
    task: str = "imbalance",
    attack_share: float | None = None,
    seed: int = 0,
    scenarios: str = "eval",
    backend: str = "opendss",
    flush_every: int | None = None,
    with_map: bool = True,
    env=None,
    **overrides,
) -> list[EpisodeTrace]:
    """Run ``episodes`` on the same scenario (one batched env) and stream them to ``rec``
    (None: nothing is logged, only the traces are returned).

    The scenario is the one ``derbench evaluate --episodes 1 --seed seed`` runs (scenario
    seed ``seed``). Returns one :class:`EpisodeTrace` per episode, with its metrics; the
    recording's roots are ``entity_root(label)``. ``flush_every`` defaults to the env's
    ``step_s`` (one block per agent decision).
    """
    from derbench.envs import make_env

    if not episodes:
        raise ValueError("no episode to record")
    labels = unique_labels([e.label for e in episodes])
    roots = episode_roots_for(labels)
    if env is None:
        env = make_env(feeder=feeder, task=task, batch_size=(len(episodes),), seed=seed, backend=backend,
                       scenarios=scenarios, attack_share=attack_share, record_seconds=True, **overrides)
    elif env.n != len(episodes):
        raise ValueError(f"env has {env.n} rows for {len(episodes)} episodes")
    seeds = torch.full((len(episodes),), int(seed), dtype=torch.int64)
    sim = env.sim  # the buses of its channels and VO observers, whatever its options
    fmap = FeederMap.from_feeder(env.feeder, layout=getattr(sim, "layout", None), vo_bus=getattr(sim, "vo_bus", None))
    streams = [
        EpisodeStream(rec, root, label=lab, fmap=fmap, feeder=env.feeder, task=env.task, policy=e.policy_name,
                      scenario={}, cfg=env.cfg, style=k, multi=len(episodes) > 1, with_map=with_map)
        for k, (e, lab, root) in enumerate(zip(episodes, labels, roots, strict=True))
    ]
    hook = _BlockHook(env, streams, flush_every or env.cfg.step_s)
    def on_step(td):  # the step's seconds, one at a time
        seconds = td["next", "seconds"]
        for k in range(seconds.shape[1]):
            if bool(seconds["solved"][:, k].any()):
                hook(seconds[:, k])

    ro = rollout(env, RowPolicy([e.policy for e in episodes]), seeds, trace_keys=("sim_time", "active", "vo_worst", "vi_worst"),
                 on_step=on_step)
    hook.flush()
    if with_map and rec is not None:  # one colour scale for all episodes, so they compare
        tops = np.array([s.stress_max() for s in streams], dtype=np.float64)
        vo_top, vi_top = (np.nanmax(tops[:, k]) if np.isfinite(tops[:, k]).any() else np.nan for k in (0, 1))
        for s in streams:
            s.send_stress(nice_ceil(vo_top, VO_COLOR_FLOOR), nice_ceil(vi_top, VI_COLOR_FLOOR))
    metrics = episode_metrics(ro, env.cfg)
    traces = []
    for s, m in zip(streams, metrics, strict=True):
        s.log_summary(m)
        tr = s.trace(m)
        traces.append(tr)
    if rec is not None:
        log_attack_marks(rec, traces)
    for tr in traces:
        tr.metrics["wall_s"] = ro.wall_s
        tr.metrics["log_s"] = hook.log_s
    return traces


def attack_marks(traces: Sequence[EpisodeTrace]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per panel of :data:`ATTACK_MARKS`: ``(t, values)`` of a step just below the panel's data
    outside the attack window and just above it inside, so the attack's onset and end are
    vertical edges through every plot, drawn from data rather than viewer state."""
    if not traces or len(traces[0].t) == 0:
        return {}
    t, on = traces[0].t, traces[0].attack_active  # one scenario: the same window in every episode
    out = {}
    for key, (fields, fixed) in ATTACK_MARKS.items():
        if fixed is not None:
            lo, hi = fixed
        else:
            vals = np.concatenate([np.ravel(getattr(tr, f)) for tr in traces for f in fields])
            vals = vals[np.isfinite(vals)]
            if len(vals) == 0:
                continue
            lo, hi = float(vals.min()), float(vals.max())
            pad = 0.04 * (hi - lo) if hi > lo else max(1e-6, 1e-3 * abs(hi))
            lo, hi = lo - pad, hi + pad
        out[key] = (t, np.where(on, hi, lo).astype(np.float64))
    return out


def log_attack_marks(rec, traces: Sequence[EpisodeTrace]) -> None:
    """Log :func:`attack_marks` under ``/attack_marks/<panel>`` (once, after the episodes)."""
    for key, (t, vals) in attack_marks(traces).items():
        path = f"/{MARKS_ROOT}/{key}"
        rec.log(path, rr.SeriesLines(colors=[MARK_RGB], names=["attack window"], widths=[1.0]), static=True)
        rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t.astype(np.int64))],
                         columns=rr.Scalars.columns(scalars=vals))

