"""One episode (one row of a batched rollout) written under ``/<root>``, a block at a time.

:class:`EpisodeStream` logs the static scenario text and series styles, then each block
of seconds (the row's active seconds of one or more env steps) as time columns: the
:data:`~derbench.viz.entities.SERIES`, the attack-window and worst-bus state changes and,
through :class:`~derbench.viz.mapstream.MapStream`, the map. It keeps the series for
:meth:`EpisodeStream.trace`.
"""

from __future__ import annotations

import json

import numpy as np
import rerun as rr

from derbench.viz.entities import SERIES, TIMELINE, series_lines
from derbench.viz.feedermap import FeederMap
from derbench.viz.mapstream import MapStream
from derbench.viz.trace import EpisodeTrace, episode_trace


class _NoRecording:
    """Stands in for a recording stream when only the traces are wanted."""

    def log(self, *args, **kwargs) -> None:
        pass

    def send_columns(self, *args, **kwargs) -> None:
        pass


class EpisodeStream:
    """Writes one episode under ``/<root>`` (``rec`` None: only keeps its trace)."""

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
        self.style, self.multi = style, multi
        # colours only for a recording
        self.map = MapStream(self.rec, root, fmap) if with_map and rec is not None else None
        self._parts: list[dict[str, np.ndarray]] = []
        self._last_attack: bool | None = None
        self._last_bus: int | None = None

    def path(self, rel: str) -> str:
        return f"/{self.root}/{rel}"

    def _bus_name(self, k: int) -> str:
        """The name of three-phase bus ``k`` (the simulator's ``worst_bus`` index)."""
        return self.fmap.bus_names[self.fmap.imbalance_bus[k]]

    # -- static ------------------------------------------------------------------------
    def log_static(self, attacker_kva: np.ndarray) -> None:
        rec = self.rec
        rec.log(self.path("scenario"), rr.TextDocument(self.scenario_markdown(), media_type="text/markdown"),
                rr.AnyValues(scenario_json=json.dumps(self.meta())), static=True)
        for rel, (_, names) in SERIES.items():
            rec.log(self.path(rel), series_lines(rel, names, style=self.style, label=self.label, multi=self.multi),
                    static=True)
        if self.map is not None:
            self.map.log_static(attacker_kva)

    def meta(self) -> dict:
        """The episode's description, as its ``scenario`` entity stores it."""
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

    # -- per block of seconds ------------------------------------------------------------
    def send(self, block: dict[str, np.ndarray]) -> None:
        """Log a block of consecutive seconds (the row's per-second arrays, time first)."""
        t = block["sim_time"]
        if len(t) == 0:
            return
        v = block["v"]
        series = {key: block[key] for key, _ in SERIES.values() if key in block}
        series["v_range"] = np.stack([v.min(axis=1), v.max(axis=1)], axis=1)
        series["attack_active"] = block["attack_active"].astype(np.float64)
        self._parts.append({"t": t, "worst_bus": block["worst_bus"], **series})
        rec, idx = self.rec, [rr.TimeColumn(TIMELINE, duration=t.astype(np.int64))]
        for rel, (key, _) in SERIES.items():
            rec.send_columns(self.path(rel), indexes=idx, columns=rr.Scalars.columns(scalars=series[key]))
        self._send_states(t, block["attack_active"], block["worst_bus"])
        if self.map is not None:
            self.map.send(idx, t, block)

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
        """The seconds sent so far as an :class:`EpisodeTrace`."""
        parts = self._parts
        cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
        t = cat.pop("t", np.zeros(0, dtype=np.int64))
        worst = [self._bus_name(int(i)) for i in cat.pop("worst_bus", ())]
        series = {key: cat.get(key, np.zeros(0)) for key, _ in SERIES.values()}
        return episode_trace(self.meta(), self.root, t, series, worst, metrics)
