"""One episode's per-second series as plotted (:class:`EpisodeTrace`), and the attack marks.

:func:`episode_trace` is the one way a trace is made: from the episode's metadata (what
its ``scenario`` entity stores) and its :data:`~derbench.viz.entities.SERIES` fields, both
when an episode is streamed and when a recording is read back.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from derbench.viz.entities import ATTACK_MARKS, MARK_RGB, MARKS_ROOT, SERIES, TIMELINE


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


def episode_trace(
    meta: dict, root: str, t: np.ndarray, series: dict[str, np.ndarray], worst_bus: list[str],
    metrics: dict | None = None,
) -> EpisodeTrace:
    """An :class:`EpisodeTrace` from ``meta`` (label, feeder, task, policy, scenario,
    attack_start_s, attack_end_s, episode_s), the seconds ``t`` and ``series`` (one array per
    :data:`SERIES` field, ``[T]`` or ``[T, width]``)."""
    n = len(t)
    cols = {}
    for key, names in SERIES.values():
        x = np.asarray(series[key], dtype=np.float64)
        cols[key] = x.reshape(n) if len(names) == 1 else x.reshape(n, len(names))
    cols["attack_active"] = cols["attack_active"] > 0.5
    return EpisodeTrace(
        label=meta["label"], root=root, feeder=meta["feeder"], task=meta["task"], policy=meta["policy"],
        scenario=meta["scenario"], attack_start_s=meta["attack_start_s"], attack_end_s=meta["attack_end_s"],
        episode_s=meta["episode_s"], t=np.asarray(t).round().astype(np.int64), worst_bus=list(worst_bus),
        metrics=dict(metrics or {}), **cols,
    )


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
