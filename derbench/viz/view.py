"""One call from policies to a recording: what ``derbench view`` and the demo run.

:func:`view_episodes` builds the layout, opens the destination (file / spawned viewer /
viewer at an address, with the file fallback of :mod:`derbench.viz.recording`), streams the
episodes (:func:`derbench.viz.episode.record_episodes`), closes the recording and returns
the traces (to plot them, :func:`derbench.viz.plots.plot_episode`) with where they went.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tensordict import TensorDict

from derbench.viz.blueprint import episode_blueprint
from derbench.viz.entities import episode_roots_for, unique_labels
from derbench.viz.episode import EpisodeSpec, record_episodes
from derbench.viz.feedermap import FeederMap
from derbench.viz.recording import FALLBACK_FILE, open_recording
from derbench.viz.trace import EpisodeTrace

Policy = Callable[[TensorDict], TensorDict] | None


@dataclass
class ViewResult:
    traces: list[EpisodeTrace]
    file: Path | None
    live: str | None
    notes: list[str] = field(default_factory=list)


def view_episodes(
    episodes: Sequence[tuple[str, Policy] | tuple[str, Policy, str] | EpisodeSpec],
    *,
    feeder: str = "ieee37",
    task: str = "imbalance",
    attack_share: float | None = None,
    seed: int = 0,
    scenarios: str = "eval",
    backend: str = "auto",
    save: str | os.PathLike | None = None,
    spawn: bool = False,
    connect: str | None = None,
    fallback: str | os.PathLike = FALLBACK_FILE,
    with_map: bool = True,
    flush_every: int | None = None,
    verbose: bool = True,
    **overrides,
) -> ViewResult:
    """Stream ``episodes`` (``(label, policy[, policy_name])``; policy None = no defence), all
    on the scenario of seed ``seed``, to a recording; see the module docstring.

    Example (no defence vs a trained policy, saved and plotted)::

        res = view_episodes([("no defence", None), ("Adam-ARS", policy)], task="imbalance",
                            attack_share=0.3, save="demo/episode.rrd")
        plot_episode(res.traces, "demo/episode.png")
    """
    from derbench.envs import make_env

    specs = [e if isinstance(e, EpisodeSpec) else EpisodeSpec(e[0], e[1], e[2] if len(e) > 2 else
                                                              ("none" if e[1] is None else e[0]))
             for e in episodes]
    if not specs:
        raise ValueError("no episode to view")
    if attack_share is not None and not 0.0 <= attack_share <= 0.5:
        raise ValueError(f"attack share must be in [0, 0.5], got {attack_share}")
    labels = unique_labels([s.label for s in specs])
    roots = episode_roots_for(labels)
    env = make_env(feeder=feeder, task=task, batch_size=(len(specs),), seed=seed, backend=backend,
                   scenarios=scenarios, attack_share=attack_share, record_seconds=True, **overrides)
    cfg = env.cfg  # built (and checked) before any destination is opened
    end = cfg.attack_end_s if cfg.attack_end_s is not None else cfg.episode_s
    blueprint = episode_blueprint(roots, task=task, labels=labels, attack_window=(cfg.attack_start_s, end),
                                  episode_s=cfg.episode_s, with_map=with_map,
                                  map_bounds=FeederMap.from_feeder(env.feeder).extent(legend=True))
    rec = open_recording(save=save, spawn=spawn, connect=connect, blueprint=blueprint, fallback=fallback,
                         verbose=verbose)
    try:
        traces = record_episodes(
            rec.stream, [EpisodeSpec(lab, s.policy, s.policy_name) for lab, s in zip(labels, specs, strict=True)],
            env=env, seed=seed, with_map=with_map,
            # live: a block per agent decision; file only: every 4 decisions (less overhead)
            flush_every=flush_every or (cfg.step_s if rec.live else 4 * cfg.step_s),
        )
    finally:
        rec.close()
    return ViewResult(traces=traces, file=rec.file, live=rec.live, notes=list(rec.notes))
