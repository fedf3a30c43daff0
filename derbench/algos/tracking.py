"""Experiment trackers for ``derbench train --logger``: torchrl's TensorBoard, MLflow and W&B
loggers, each in the run folder and each an optional extra (``pip install 'derbench[NAME]'``).

They receive what ``metrics.csv`` holds, under the same names (``train/reward``,
``eval/reward``, ``time/env_steps``, ...; :class:`derbench.algos.hooks.LogHook`), one value per
epoch with the epoch as the step. The epoch comes from the trainer, restored from
``checkpoint.pt`` on ``--resume``, so a resumed run continues the step count; epochs a run
logged after its last checkpoint (it stopped in between) are trained again, and then:

* TensorBoard (``DIR/tensorboard/``): the writer opens with ``purge_step`` = the checkpoint's
  epoch + 1, so TensorBoard drops the earlier events from there on and shows the new ones.
* MLflow (``DIR/mlflow.db``, a SQLite store; artifacts in ``DIR/mlartifacts``) and W&B
  (offline, ``DIR/wandb/``, synced later with ``wandb sync``) cannot delete a logged value:
  the resumed run logs into the same run (its id kept in ``DIR/tracking.json``) and skips
  the steps it already recorded, so no step appears twice.
"""

from __future__ import annotations

import importlib.util
import json
import os
import uuid
from pathlib import Path
from typing import Any

from torchrl.record.loggers import Logger, MLFlowLogger, TensorboardLogger, WandbLogger

from derbench.errors import DerbenchError
from derbench.files import write_text_atomic

__all__ = ["TRACKERS", "make_tracker", "require_extra", "tracked_at"]

#: ``--logger`` name -> the module its extra installs
TRACKERS = {"tensorboard": "tensorboard", "mlflow": "mlflow", "wandb": "wandb"}
STATE_FILE = "tracking.json"


def require_extra(kind: str) -> None:
    """One line naming the extra when the tracker's package is missing."""
    if importlib.util.find_spec(TRACKERS[kind]) is None:
        raise DerbenchError(f"--logger {kind} needs the {kind} extra: pip install 'derbench[{kind}]'")


def tracked_at(kind: str, out_dir: Path) -> str:
    """Where the scalars went, and how to look at them."""
    return {
        "tensorboard": f"{out_dir / 'tensorboard'} (tensorboard --logdir {out_dir / 'tensorboard'})",
        "mlflow": f"{out_dir / 'mlflow.db'} (mlflow ui --backend-store-uri sqlite:///{out_dir / 'mlflow.db'})",
        "wandb": f"{out_dir / 'wandb'} (offline; upload with: wandb sync {out_dir / 'wandb'}/offline-run-*)",
    }[kind]


def make_tracker(kind: str, out_dir: str | os.PathLike, *, resume: bool = False) -> Logger:
    """The ``kind`` tracker of the run folder ``out_dir``; ``resume``: continue the run there
    (the epoch of its ``checkpoint.pt``, the tracker's run id in ``tracking.json``)."""
    if kind not in TRACKERS:
        raise DerbenchError(f"unknown tracker {kind!r}; choose from {sorted(TRACKERS)}")
    require_extra(kind)
    out_dir = Path(out_dir).resolve()
    state = _read_state(out_dir, kind) if resume else {}
    if kind == "tensorboard":
        return _Tensorboard("tensorboard", str(out_dir), purge_step=_checkpoint_epoch(out_dir) + 1 if resume else 1)
    run_id = state.get("run_id")
    recorded = int(state.get("last_step", 0)) if run_id else 0
    if kind == "mlflow":
        return _MLflow(out_dir, run_id=run_id, recorded=recorded)
    return _Wandb(out_dir, run_id=run_id or uuid.uuid4().hex[:12], recorded=recorded)


def _checkpoint_epoch(out_dir: Path) -> int:
    """The epoch training resumes after (0: no checkpoint, the run starts again)."""
    from derbench.algos.checkpoint import load_checkpoint

    path = out_dir / "checkpoint.pt"
    return int(load_checkpoint(path)["epoch"]) if path.is_file() else 0


def _read_state(out_dir: Path, kind: str) -> dict[str, Any]:
    try:
        state = json.loads((out_dir / STATE_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return state if isinstance(state, dict) and state.get("logger") == kind else {}


class _Tensorboard(TensorboardLogger):
    """torchrl's TensorboardLogger whose writer purges events from ``purge_step`` on."""

    def __init__(self, exp_name: str, log_dir: str, *, purge_step: int) -> None:
        self._purge_step = purge_step
        super().__init__(exp_name=exp_name, log_dir=log_dir)

    def _create_experiment(self):
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=self._purge_step)


class _Once:
    """Skip the steps a run already recorded (``recorded``); note each new step in
    ``tracking.json`` with the run id, so a resumed run neither repeats nor forks."""

    kind: str

    def _setup_once(self, out_dir: Path, recorded: int) -> None:
        self._out_dir, self._recorded, self._noted = out_dir, recorded, recorded

    def _run_id(self) -> str:
        raise NotImplementedError

    def log_scalar(self, name: str, value: float, step: int | None = None, **kwargs) -> None:
        if step is not None and step <= self._recorded:
            return  # logged before the run stopped; the tracker keeps that value
        super().log_scalar(name, value, step=step, **kwargs)
        if step is not None and step > self._noted:
            self._noted = step
            state = {"logger": self.kind, "run_id": self._run_id(), "last_step": step}
            write_text_atomic(self._out_dir / STATE_FILE, json.dumps(state) + "\n")


class _MLflow(_Once, MLFlowLogger):
    kind = "mlflow"

    def __init__(self, out_dir: Path, *, run_id: str | None, recorded: int) -> None:
        self._resume_id = run_id
        self._setup_once(out_dir, recorded)
        super().__init__(exp_name="derbench", tracking_uri=f"sqlite:///{out_dir / 'mlflow.db'}",
                         artifact_location=(out_dir / "mlartifacts").as_uri(), tags={"run_dir": str(out_dir)})

    def _create_experiment(self):
        import mlflow

        if self._resume_id is None:
            return super()._create_experiment()
        run = mlflow.start_run(run_id=self._resume_id)  # the same run, continued
        self.id = run.info.experiment_id
        return run

    def _run_id(self) -> str:
        return self.experiment.info.run_id

    def shutdown(self, timeout: float | None = None) -> None:
        import mlflow

        if not self._service_shutdown and mlflow.active_run() is not None:
            mlflow.end_run()
        self._service_shutdown = True


class _Wandb(_Once, WandbLogger):
    kind = "wandb"

    def __init__(self, out_dir: Path, *, run_id: str, recorded: int) -> None:
        self._fixed_id = run_id
        self._setup_once(out_dir, recorded)
        super().__init__(exp_name=out_dir.name, offline=True, save_dir=str(out_dir), id=run_id,
                         project="derbench", log_env_packages=False)

    def _run_id(self) -> str:
        return self._fixed_id
