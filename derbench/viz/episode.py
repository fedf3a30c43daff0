"""Stream evaluation episodes to rerun, one entity root per episode, at 1 s resolution.

:func:`record_episodes` runs several policies on the same scenario as the rows of ONE
batched environment (a row per policy, same scenario seed), so "no defence vs trained
policy" costs about one episode. Each env step's per-second TensorDict
(``("next", "seconds")``, :mod:`derbench.rollout`) is buffered; every ``flush_every``
seconds (default: one agent decision, 30 s) the buffered block goes out with
``send_columns`` (one call per entity), so a live viewer follows the episode while logging
stays a small share of the runtime. What goes where: :mod:`derbench.viz.entities`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import rerun as rr
import torch
from tensordict import TensorDict, TensorDictBase

from derbench.errors import DerbenchError
from derbench.evaluation import episode_metrics
from derbench.rollout import rollout, zero_policy
from derbench.viz.entities import VI_COLOR_FLOOR, VO_COLOR_FLOOR, episode_roots_for, unique_labels
from derbench.viz.feedermap import FeederMap, nice_ceil
from derbench.viz.stream import EpisodeStream
from derbench.viz.trace import EpisodeTrace, log_attack_marks

#: The per-second entries an episode stream reads.
STREAM_KEYS = (
    "sim_time", "active", "v", "vo", "vi_bus", "vo_worst", "vi_worst", "worst_bus", "v_worst_bus",
    "offsets", "p_def", "q_def", "p_att", "q_att", "inv_p", "inv_q", "attack_active",
)


@dataclass
class EpisodeSpec:
    label: str
    policy: Callable[[TensorDict], TensorDict] | None
    policy_name: str = "none"


class RowPolicy:
    """Row ``i`` of the batch acts with ``policies[i]`` (None: no defence)."""

    def __init__(self, policies: Sequence[Callable[[TensorDict], TensorDict] | None]):
        self.policies = [p or zero_policy for p in policies]

    def __call__(self, td: TensorDict) -> TensorDict:
        if len(self.policies) == 1:
            return self.policies[0](td)
        actions = [self.policies[i](td[i : i + 1].clone()).get("action") for i in range(len(self.policies))]
        return td.set("action", torch.cat(actions, dim=0).to(td.get("observation").dtype))


class _StepStreamer:
    """The rollout's ``on_step``: buffers each step's seconds, sends a block to every row's
    stream once ``flush_every`` seconds are buffered."""

    def __init__(self, streams: list[EpisodeStream], flush_every: int):
        self.streams, self.flush_every = streams, max(1, int(flush_every))
        self.pending: list[dict[str, np.ndarray]] = []
        self.buffered_s = 0
        self.started = False
        self.log_s = 0.0

    def __call__(self, td: TensorDictBase) -> None:
        t0 = time.perf_counter()
        seconds = td["next", "seconds"]  # [rows, step_s]
        if not self.started:  # the first step: the rows' attacker parts are known
            self.started = True
            kva = seconds["att_kva"].amax(1).cpu().numpy()  # padding is 0; the rating is constant
            for row, s in enumerate(self.streams):
                s.log_static(attacker_kva=kva[row])
        self.pending.append({k: seconds[k].cpu().numpy() for k in STREAM_KEYS})
        self.buffered_s += seconds.shape[1]
        if self.buffered_s >= self.flush_every:
            self._flush()
        self.log_s += time.perf_counter() - t0

    def flush(self) -> None:
        t0 = time.perf_counter()
        self._flush()
        self.log_s += time.perf_counter() - t0

    def _flush(self) -> None:
        if not self.pending:
            return
        arrays = {k: np.concatenate([p[k] for p in self.pending], axis=1) for k in STREAM_KEYS}
        self.pending, self.buffered_s = [], 0
        for row, s in enumerate(self.streams):
            m = arrays["active"][row]
            s.send({k: a[row][m] for k, a in arrays.items()})


def record_episodes(
    rec: rr.RecordingStream | None,
    episodes: Sequence[EpisodeSpec],
    *,
    feeder: str = "ieee37",
    task: str = "imbalance",
    attack_share: float | None = None,
    seed: int = 0,
    scenarios: str = "eval",
    backend: str = "auto",
    flush_every: int | None = None,
    with_map: bool = True,
    env=None,
    **overrides,
) -> list[EpisodeTrace]:
    """Run ``episodes`` on the same scenario (one batched env) and stream them to ``rec``
    (None: nothing is logged, only the traces are returned).

    The scenario is the one ``derbench evaluate --episodes 1 --seed seed`` runs (scenario
    seed ``seed``). Returns one :class:`EpisodeTrace` per episode, with its metrics; the
    recording's roots are ``entity_root(label)``. ``flush_every`` (seconds, sent a whole
    step at a time) defaults to the env's ``step_s`` (one block per agent decision). ``env``:
    one built with ``record_seconds=True`` and a row per episode.
    """
    from derbench.envs import make_env

    if not episodes:
        raise DerbenchError("no episode to record")
    labels = unique_labels([e.label for e in episodes])
    roots = episode_roots_for(labels)
    if env is None:
        env = make_env(feeder=feeder, task=task, batch_size=(len(episodes),), seed=seed, backend=backend,
                       scenarios=scenarios, attack_share=attack_share, record_seconds=True, **overrides)
    elif env.n != len(episodes):
        raise DerbenchError(f"env has {env.n} rows for {len(episodes)} episodes")
    seeds = torch.full((len(episodes),), int(seed), dtype=torch.int64)
    scenario = json.loads(json.dumps(asdict(env.sampler(int(seed)))))  # what every row runs, plain data
    # the buses of the simulator's channels and VO observers, whatever its options
    fmap = FeederMap.from_feeder(env.feeder, layout=env.sim.layout, vo_bus=env.sim.vo_bus)
    streams = [
        EpisodeStream(rec, root, label=lab, fmap=fmap, feeder=env.feeder, task=env.task, policy=e.policy_name,
                      scenario=scenario, cfg=env.cfg, style=k, multi=len(episodes) > 1, with_map=with_map)
        for k, (e, lab, root) in enumerate(zip(episodes, labels, roots, strict=True))
    ]
    streamer = _StepStreamer(streams, flush_every or env.cfg.step_s)
    ro = rollout(env, RowPolicy([e.policy for e in episodes]), seeds,
                 trace_keys=("sim_time", "active", "vo_worst", "vi_worst"), on_step=streamer)
    streamer.flush()
    maps = [s.map for s in streams if s.map is not None]
    if maps:  # one colour scale for all episodes, so they compare
        tops = np.array([m.stress_max() for m in maps], dtype=np.float64)
        vo_top, vi_top = (np.nanmax(tops[:, k]) if np.isfinite(tops[:, k]).any() else np.nan for k in (0, 1))
        for m in maps:
            m.send_stress(nice_ceil(vo_top, VO_COLOR_FLOOR), nice_ceil(vi_top, VI_COLOR_FLOOR))
    traces = []
    for s, m in zip(streams, episode_metrics(ro, env.cfg), strict=True):
        s.log_summary(m)
        traces.append(s.trace({**m, "wall_s": ro.wall_s, "log_s": streamer.log_s}))
    if rec is not None:
        log_attack_marks(rec, traces)
    return traces
