"""Inspection: rerun streams of episodes and training, the feeder map, static figures.

* :func:`view_episodes` (:mod:`.view`): episodes on one scenario -> an .rrd / a viewer;
* :func:`record_episodes` (:mod:`.episode`): the streaming itself, one module per job
  (:mod:`.entities` paths and colours, :mod:`.stream` one episode, :mod:`.mapstream` its map);
* :class:`EpisodeTrace` (:mod:`.trace`): an episode's series, streamed or read back;
* :class:`FeederMap` (:mod:`.feedermap`), :func:`episode_blueprint` (:mod:`.blueprint`);
* :class:`RerunLogger` (:mod:`.logger`): a TorchRL logger backed by rerun;
* :func:`plot_episode`, :func:`plot_training` (:mod:`.plots`, needs matplotlib);
* :func:`read_rrd`, :func:`load_traces` (:mod:`.readback`): read a recording back.

Names are imported on first use (rerun and matplotlib are slow to import).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "view_episodes": "view", "ViewResult": "view",
    "record_episodes": "episode", "EpisodeSpec": "episode", "EpisodeTrace": "trace",
    "FeederMap": "feedermap",
    "episode_blueprint": "blueprint", "training_blueprint": "blueprint",
    "RerunLogger": "logger",
    "open_recording": "recording",
    "plot_episode": "plots", "plot_training": "plots", "read_metrics": "plots",
    "read_rrd": "readback", "load_traces": "readback",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"derbench.viz.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'derbench.viz' has no attribute {name!r}")
