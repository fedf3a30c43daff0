"""Read a derbench .rrd back with rerun's own reader (``rerun.chunk.RrdReader``).

:func:`read_rrd` gives, per entity path, its static components and its time-indexed rows
(concatenated over chunks, sorted by time). :func:`load_traces` rebuilds the
:class:`~derbench.viz.trace.EpisodeTrace` of every episode root in a recording (the time
series, not the map), e.g. to plot a saved recording without re-running it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

from derbench.viz.entities import SERIES, TIMELINE
from derbench.viz.trace import EpisodeTrace, episode_trace


@dataclass
class EntityData:
    path: str
    static: dict[str, list] = field(default_factory=dict)  # component -> its values
    times: dict[str, np.ndarray] = field(default_factory=dict)  # timeline -> [rows]
    rows: dict[str, list] = field(default_factory=dict)  # component -> one list of values per row

    def series(self, component: str = "Scalars:scalars", timeline: str = TIMELINE) -> tuple[np.ndarray, np.ndarray]:
        """``(times, values [rows, width])`` of a numeric component."""
        return self.times[timeline], np.asarray(self.rows[component], dtype=np.float64)


def _index_values(col: pa.Array) -> np.ndarray:
    if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
        return col.cast(pa.int64()).to_numpy(zero_copy_only=False).astype(np.float64) / 1e9
    return col.to_numpy(zero_copy_only=False)


def read_rrd(path: str | os.PathLike) -> dict[str, EntityData]:
    """Every entity of the (first) recording in ``path``; raises ValueError if unreadable."""
    try:
        reader = RrdReader(path)
        chunks = list(reader.stream())
    except Exception as err:  # noqa: BLE001 - the reader's own error types vary
        raise ValueError(f"cannot read {path} as a rerun recording: {err}") from None
    parts: dict[str, list[tuple[dict[str, np.ndarray], dict[str, list]]]] = {}
    out: dict[str, EntityData] = {}
    for chunk in chunks:
        batch = chunk.to_record_batch()
        ent = out.setdefault(chunk.entity_path, EntityData(chunk.entity_path))
        kinds = {f.name: (f.metadata or {}).get(b"rerun:kind", b"").decode() for f in batch.schema}
        data = {n: batch.column(n).to_pylist() for n, k in kinds.items() if k == "data"}
        if chunk.is_static:
            for name, vals in data.items():
                ent.static[name] = vals[-1] if vals else []
            continue
        index = {n: _index_values(batch.column(n)) for n, k in kinds.items() if k == "index"}
        parts.setdefault(chunk.entity_path, []).append((index, data))
    for path_, items in parts.items():
        ent = out[path_]
        timelines = set().union(*(set(ix) for ix, _ in items))
        comps = set().union(*(set(d) for _, d in items))
        for tl in timelines:
            ent.times[tl] = np.concatenate([ix.get(tl, np.full(_nrows(d, ix), np.nan)) for ix, d in items])
        for c in comps:
            ent.rows[c] = [v for ix, d in items for v in d.get(c, [None] * _nrows(d, ix))]
        key = TIMELINE if TIMELINE in ent.times else (sorted(ent.times)[0] if ent.times else None)
        if key is not None:
            order = np.argsort(ent.times[key], kind="stable")
            ent.times = {tl: v[order] for tl, v in ent.times.items()}
            ent.rows = {c: [v[i] for i in order] for c, v in ent.rows.items()}
    return out


def _nrows(data: dict[str, list], index: dict[str, np.ndarray]) -> int:
    for v in index.values():
        return len(v)
    for v in data.values():
        return len(v)
    return 0


def episode_roots(entities: dict[str, EntityData]) -> list[str]:
    """The roots written by :mod:`derbench.viz.episode` (those with a ``scenario`` entity), in
    the order they were recorded."""
    found = []
    for p, ent in entities.items():
        if p.count("/") == 2 and p.endswith("/scenario") and "scenario_json" in ent.static:
            meta = json.loads(_first(ent.static["scenario_json"]))
            found.append((meta.get("index", 0), p.split("/")[1]))
    return [root for _, root in sorted(found)]


def load_traces(path: str | os.PathLike) -> list[EpisodeTrace]:
    """The episodes saved in ``path`` (in the order they were written)."""
    ents = read_rrd(path)
    traces = []
    for root in episode_roots(ents):
        meta = json.loads(_first(ents[f"/{root}/scenario"].static["scenario_json"]))

        def series(rel: str, root=root) -> tuple[np.ndarray, np.ndarray]:
            return ents[f"/{root}/{rel}"].series()

        t = series("voltage/worst_bus")[0]
        bus_ent = ents.get(f"/{root}/worst_bus")
        worst = [""] * len(t)
        if bus_ent is not None and bus_ent.rows.get("StateChange:state"):
            times, states = bus_ent.times[TIMELINE], [_first(s) for s in bus_ent.rows["StateChange:state"]]
            pos = np.searchsorted(times, t, side="right") - 1
            worst = [states[i] if i >= 0 else "" for i in pos]
        summary = ents.get(f"/{root}/summary")
        metrics = json.loads(_first(summary.static["metrics_json"])) if summary and "metrics_json" in summary.static else {}
        cols = {key: series(rel)[1] for rel, (key, _) in SERIES.items()}
        traces.append(episode_trace(meta, root, t, cols, worst, metrics))
    return traces


def _first(value):
    while isinstance(value, list):
        value = value[0] if value else None
    return value
