"""Trainer hooks: evaluation, logging, checkpoints and the progress bar.

Each hook is a :class:`torchrl.trainers.TrainerHookBase`: ``hook.register(trainer)`` registers
it at its stage (``post_epoch``, plus ``setup``/``shutdown`` where needed) and in the trainer's
checkpointed modules. Register them in this order: evaluation, logging, checkpoint, progress.

Metric names: ``train/reward``, ``eval/reward``, ``eval/vo_max``, ``eval/vi_max``,
``time/epoch_s`` (wall time of the training step), ``time/env_steps`` (cumulative env
transitions, rows x steps), plus algorithm-specific extras.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tensordict.nn import TensorDictModule
from torchrl.record.loggers import CSVLogger, Logger
from torchrl.trainers import TrainerHookBase

from derbench.algos.checkpoint import save_checkpoint, save_policy
from derbench.algos.trainer import Trainer
from derbench.files import write_text_atomic

__all__ = ["CheckpointHook", "EvaluationHook", "LogHook", "METRIC_COLUMNS", "ProgressHook"]

#: Columns that lead ``metrics.csv`` (algorithm-specific ones follow).
METRIC_COLUMNS = (
    "epoch",
    "train/reward",
    "eval/reward",
    "eval/vo_max",
    "eval/vi_max",
    "time/epoch_s",
    "time/env_steps",
)


class _Hook(TrainerHookBase):
    """A stateless hook registered at ``post_epoch``."""

    trainer: Trainer

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass

    def register(self, trainer: Trainer, name: str | None = None) -> None:
        self.trainer = trainer
        trainer.register_op("post_epoch", self.post_epoch)
        trainer.register_module(name or type(self).__name__, self)

    def post_epoch(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class EvaluationHook(_Hook):
    """Every ``every`` epochs (and after the last), add ``evaluate_fn(policy)`` to the metrics.

    ``evaluate_fn`` receives the deterministic policy module and returns ``{"eval/...": value}``
    (:func:`derbench.algos.rollout.evaluate_policy` bound to an evaluation env, typically).
    """

    def __init__(
        self, evaluate_fn: Callable[[TensorDictModule], dict[str, float]], *, every: int = 1
    ) -> None:
        self.evaluate_fn = evaluate_fn
        self.every = int(every)

    def post_epoch(self) -> None:
        if self.trainer.due(self.every):
            self.trainer.metrics.update(self.evaluate_fn(self.trainer.algorithm.policy_module()))


class LogHook(_Hook):
    """Send the epoch's metrics to a TorchRL logger and append them to ``metrics.csv``.

    Args:
        logger: any :class:`torchrl.record.loggers.Logger` (``CSVLogger`` by default in the
            training builder; a rerun-backed logger plugs in the same way), or ``None``.
        csv_path: the wide per-epoch CSV (one row per epoch, columns :data:`METRIC_COLUMNS` and
            the algorithm's extras); on resume, rows after the checkpoint's epoch are dropped,
            and so are those of a ``CSVLogger``'s scalar files (one ``step,value`` per line).
    """

    def __init__(self, logger: Logger | None = None, csv_path: str | Path | None = None) -> None:
        self.logger = logger
        self.csv_path = Path(csv_path) if csv_path is not None else None
        self.columns: list[str] | None = None

    def register(self, trainer: Trainer, name: str | None = None) -> None:
        super().register(trainer, name)
        trainer.register_op("setup", self.setup)

    def setup(self) -> None:
        """Keep the rows of epochs already done (a resumed run), drop any later ones."""
        epoch = self.trainer.epoch
        if isinstance(self.logger, CSVLogger):  # before it opens its files (it appends)
            _trim_scalar_files(Path(self.logger.experiment.log_dir) / "scalars", epoch)
        if self.csv_path is None or not self.csv_path.exists():
            return
        if epoch == 0:
            self.csv_path.unlink()
            return
        with self.csv_path.open(newline="") as f:
            reader = csv.DictReader(f)
            self.columns = list(reader.fieldnames or [])
            rows = {}  # by epoch: a row repeated by an older resume counts once
            for row in reader:
                if _int(row.get("epoch")) is not None and _int(row["epoch"]) <= epoch:
                    rows[_int(row["epoch"])] = row
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.columns)
        writer.writeheader()
        writer.writerows(rows[k] for k in sorted(rows))
        write_text_atomic(self.csv_path, buf.getvalue())

    def post_epoch(self) -> None:
        metrics = self.trainer.metrics
        epoch = int(metrics["epoch"])
        if self.logger is not None:
            for key, value in metrics.items():
                if key != "epoch" and _finite_number(value):
                    self.logger.log_scalar(key, float(value), step=epoch)
        if self.csv_path is None:
            return
        if self.columns is None:
            extras = sorted(k for k in metrics if k not in METRIC_COLUMNS)
            self.columns = [*METRIC_COLUMNS, *extras]
        new = not self.csv_path.exists()
        self.csv_path.parent.mkdir(parents=True, exist_ok=True)
        with self.csv_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow({k: _format(v) for k, v in metrics.items()})


class CheckpointHook(_Hook):
    """Every ``every`` epochs (0: only after the last), write ``checkpoint.pt`` and ``policy.pt``.

    Both are written atomically and sealed with a digest (:mod:`derbench.algos.checkpoint`);
    ``checkpoint.pt`` carries the run's ``identity`` (``run_identity(cfg)``), ``policy.pt``
    ``metadata`` (algo, task, feeder, seed, identity, config) plus the epoch.
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        every: int = 1,
        metadata: dict[str, Any] | None = None,
        identity: dict[str, Any] | None = None,
    ) -> None:
        self.directory = Path(directory)
        self.every = int(every)
        self.metadata = dict(metadata or {})
        self.identity = dict(identity or self.metadata.get("identity") or {})

    @property
    def checkpoint_path(self) -> Path:
        return self.directory / "checkpoint.pt"

    @property
    def policy_path(self) -> Path:
        return self.directory / "policy.pt"

    def post_epoch(self) -> None:
        if not (self.trainer.due(self.every) or self.trainer.is_last_epoch):
            return
        save_checkpoint(self.checkpoint_path, self.trainer.state_dict(), identity=self.identity)
        meta = {**self.metadata, "epoch": self.trainer.epoch}
        save_policy(self.policy_path, self.trainer.algorithm.policy, meta)


class ProgressHook(_Hook):
    """A tqdm progress bar over epochs showing the latest rewards."""

    def __init__(self, *, desc: str | None = None, disable: bool = False) -> None:
        self.desc = desc
        self.disable = disable
        self.bar = None

    def register(self, trainer: Trainer, name: str | None = None) -> None:
        super().register(trainer, name)
        trainer.register_op("setup", self.setup)
        trainer.register_op("shutdown", self.shutdown)

    def setup(self) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(
            total=self.trainer.epochs,
            initial=self.trainer.epoch,
            desc=self.desc,
            unit="epoch",
            disable=self.disable,
        )

    def post_epoch(self) -> None:
        if self.bar is None:
            return
        metrics = self.trainer.metrics
        postfix = {
            k.split("/")[-1] if k != "eval/reward" else "eval": f"{metrics[k]:.4g}"
            for k in ("train/reward", "eval/reward")
            if k in metrics
        }
        self.bar.set_postfix(postfix, refresh=False)
        self.bar.update(1)

    def shutdown(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _int(text: Any) -> int | None:
    try:
        return int(float(text))
    except (TypeError, ValueError, OverflowError):
        return None


def _trim_scalar_files(folder: Path, epoch: int) -> None:
    """Drop the ``step,value`` lines after ``epoch`` (all of them at epoch 0), once per step."""
    if not folder.is_dir():
        return
    for path in sorted(folder.rglob("*.csv")):
        if epoch == 0:
            path.unlink()
            continue
        kept: dict[int, str] = {}
        for line in path.read_text().splitlines():
            step = _int(line.split(",", 1)[0])
            if step is not None and step <= epoch:
                kept[step] = line
        write_text_atomic(path, "".join(kept[k] + "\n" for k in sorted(kept)))


def _finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _format(value: Any) -> Any:
    if isinstance(value, float):
        return repr(value)
    return value
