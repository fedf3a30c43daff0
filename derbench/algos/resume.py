"""New run or resume: what a run folder holds for a config, decided in one place.

``derbench train --resume`` (:func:`derbench.algos.run.train`), the leaderboard (each cell's
run folder) and ``derbench demo`` ask :func:`run_status`. A folder continues a run only when
its ``config.toml`` is the same config (only ``epochs`` may change) and its ``checkpoint.pt``
is a verified checkpoint of that run (its identity, :func:`~derbench.algos.config.run_identity`).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from derbench.algos.checkpoint import load_checkpoint
from derbench.algos.config import TrainConfig, load_toml, run_identity, to_dict
from derbench.errors import DerbenchError

__all__ = ["RunStatus", "config_changes", "run_status"]


@dataclass(frozen=True)
class RunStatus:
    """What a folder holds for a config (see :func:`run_status`)."""

    kind: Literal["new", "resume", "done"]
    saved: TrainConfig | None = None  # the folder's config, when it is this run's
    checkpoint: dict[str, Any] | None = None  # the verified checkpoint ("resume", "done")


def run_status(
    folder: str | os.PathLike, cfg: TrainConfig, *, keep_epochs: bool = False, force: bool = False
) -> RunStatus:
    """Whether training ``cfg`` into ``folder`` starts a new run or continues the one there.

    * ``"new"``: no checkpoint to continue. ``saved`` is set when ``config.toml`` holds this
      run (one stopped before its first checkpoint); results without any ``config.toml``
      are the caller's to judge.
    * ``"resume"``: a checkpoint of this run short of ``cfg.epochs``;
    * ``"done"``: a checkpoint of this run at or past ``cfg.epochs``.

    *This run*: ``config.toml`` equals ``cfg`` but for ``epochs`` (with ``keep_epochs``, those
    too: a leaderboard cell's budget fixes them). Another run's config (the error lists the
    changed fields), an unreadable config or a foreign or corrupt checkpoint raises
    DerbenchError, or with ``force`` counts as ``"new"``: the caller starts afresh over it.
    """
    folder = Path(folder)
    if not (folder / "config.toml").exists() and not (folder / "checkpoint.pt").exists():
        return RunStatus("new")
    try:
        saved, state = _this_run(folder, cfg, keep_epochs)
    except DerbenchError:
        if force:
            return RunStatus("new")
        raise
    if state is None:
        return RunStatus("new", saved)
    return RunStatus("done" if state["epoch"] >= cfg.epochs else "resume", saved, state)


def _this_run(folder: Path, cfg: TrainConfig, keep_epochs: bool) -> tuple[TrainConfig, dict | None]:
    """The folder's config and verified checkpoint (None: none yet) when they are ``cfg``'s run."""
    try:
        saved = load_toml(folder / "config.toml")
    except DerbenchError as err:
        raise DerbenchError(
            f"{folder} holds a run whose config cannot be read ({err}); "
            "use another folder or start afresh with --force"
        ) from None
    if cfg.backend == "auto":  # "the fastest engine": whichever the run resolved it to
        cfg = dataclasses.replace(cfg, backend=saved.backend)
    changes = config_changes(to_dict(saved), to_dict(cfg), ignore=() if keep_epochs else ("epochs",))
    if changes:
        only = "" if keep_epochs else " (only epochs may change)"
        raise DerbenchError(
            f"{folder} holds another run: a resumed run must keep its config{only}; changed: "
            f"{', '.join(changes)}; use another folder or start afresh with --force"
        )
    checkpoint = folder / "checkpoint.pt"
    if not checkpoint.exists():
        return saved, None
    return saved, load_checkpoint(checkpoint, expect_identity=run_identity(cfg))


def config_changes(saved: dict[str, Any], wanted: dict[str, Any], *, ignore: tuple[str, ...] = ()) -> list[str]:
    """``"field: saved -> wanted"`` for every field (not in ``ignore``) the two configs differ in."""
    keys = sorted(set(saved) | set(wanted))
    return [f"{k}: {saved.get(k)!r} -> {wanted.get(k)!r}" for k in keys
            if k not in ignore and saved.get(k) != wanted.get(k)]
