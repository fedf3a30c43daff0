"""A run's sizes, checked before any work: the limits no single field shows (an env's rows,
a network's depth) and the memory its envs are estimated to need (:mod:`derbench.limits`).

The fields' own bounds are the configs' ``RANGES``; these are checked when a run starts
(:func:`derbench.algos.run.train`, ``derbench train`` before it makes ``--out``).
"""

from __future__ import annotations

from derbench.algos.trainconfig import ARSConfig, TrainConfig
from derbench.errors import DerbenchError
from derbench.limits import LAYERS_MAX, ROWS_MAX, check_memory

__all__ = ["check_sizes", "train_rows"]


def train_rows(cfg: TrainConfig) -> tuple[int, str]:
    """The training env's rows, and how they follow from the config."""
    if isinstance(cfg, ARSConfig):  # (duck-typed below: algorithms added later)
        rows = 2 * cfg.directions * cfg.scenarios_per_direction
        return rows, (f"2 x directions x scenarios_per_direction = 2 x {cfg.directions} x "
                      f"{cfg.scenarios_per_direction} = {rows}")
    rows = getattr(cfg, "episodes_per_epoch", None)
    if isinstance(rows, int):
        return rows, f"episodes_per_epoch = {rows}"
    rows = getattr(cfg, "num_envs", 1)
    return rows, f"num_envs = {rows}"


def _inverters(feeder: str) -> int | None:
    """A manifest's inverter count (for feeders the memory table does not list)."""
    try:
        from derbench.grid.manifest import load_manifest

        return len(load_manifest(feeder).loads)
    except Exception:  # an unreadable manifest fails later, with its own message
        return None


def check_sizes(cfg: TrainConfig, *, ray: bool = False, available: int | None = None) -> int:
    """Refuse ``cfg`` (DerbenchError, one line naming the limit or the estimate) when its
    training env has more than ``ROWS_MAX`` rows, a network more than ``LAYERS_MAX`` hidden
    layers, or its envs need more memory than there is here; returns the estimate (bytes).
    With ``ray`` the training rows live on the workers: only the evaluation env is here."""
    rows, how = train_rows(cfg)
    if rows > ROWS_MAX:
        raise DerbenchError(f"the training env would have {how} rows, above the limit of {ROWS_MAX} "
                            "(docs/limits.md)")
    hidden = getattr(cfg, "hidden", ())
    if len(hidden) > LAYERS_MAX:
        raise DerbenchError(f"hidden has {len(hidden)} layers, above the limit of {LAYERS_MAX} "
                            "(docs/limits.md)")
    here = (1 if ray else rows) + (cfg.eval_episodes if cfg.eval_every > 0 else 0)
    engine = cfg.backend if cfg.backend != "auto" else "torch"
    return check_memory(f"training {cfg.algo} on {cfg.feeder}", cfg.feeder, engine, here,
                        inverters=_inverters(cfg.feeder), available=available)
