"""Trainer hooks: the normaliser, the epoch's metrics, evaluation, logging, checkpoints, progress.

Each hook is a :class:`torchrl.trainers.TrainerHookBase` registered on an
:class:`~derbench.algos.trainer.EpochTrainer` (a TorchRL ``Trainer``) at TorchRL's own stages,
so TorchRL's hooks and these mix freely. :func:`derbench.algos.run.make_trainer` registers
them in this order: the algorithm's (normaliser or GAE + replay buffer, train and loss
metrics), then evaluation, logging, checkpoint and progress bar.

Metric names: ``train/reward``, ``eval/reward``, ``eval/vo_max``, ``eval/vi_max``,
``time/epoch_s`` (wall time of collection and update), ``time/env_steps`` (cumulative env
transitions, rows x steps: the trainer's collected frames), plus algorithm-specific extras.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.record.loggers import CSVLogger, Logger
from torchrl.trainers import TrainerHookBase

from derbench.algos.checkpoint import save_checkpoint, save_policy
from derbench.algos.metricsfile import keep_rows_up_to, repair_metrics, trim_scalar_files
from derbench.algos.normalizer import RunningNorm
from derbench.algos.trainer import EpochTrainer
from derbench.files import writing
from derbench.interrupts import held
from derbench.manifest import RUN_MANIFEST, write_manifest

__all__ = [
    "CheckpointHook",
    "EvaluationHook",
    "LogHook",
    "LossMetricsHook",
    "METRIC_COLUMNS",
    "MetricsCSV",
    "NoiseHook",
    "NormalizerHook",
    "ProgressHook",
    "TrainMetricsHook",
]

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
    """A stateless hook; ``register`` puts :meth:`post_steps_log` at that stage."""

    trainer: EpochTrainer

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass

    def register(self, trainer: EpochTrainer, name: str | None = None) -> None:
        self.trainer = trainer
        trainer.register_op("post_steps_log", self.post_steps_log)
        trainer.register_module(name or type(self).__name__, self)

    def post_steps_log(self, batch: TensorDictBase) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class NormalizerHook(TrainerHookBase):
    """ARS-V2: merge the batch's per-row state statistics (``"states"``: count, mean, m2, in row
    order) into the running normaliser (``batch_process``).

    The statistics apply from the next batch on; the update of this batch does not read them.
    """

    def __init__(self, normalizer: RunningNorm) -> None:
        self.normalizer = normalizer

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        states = batch["states"]
        self.normalizer.merge_rows(states["count"], states["mean"], states["m2"])
        self.normalizer.sync()
        return batch

    def state_dict(self) -> dict[str, Any]:
        return {}  # the statistics are buffers of the policy, saved with the objective

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass

    def register(self, trainer: EpochTrainer, name: str = "normalizer") -> None:
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)


class NoiseHook(_Hook):
    """Adapt ARS's exploration noise ``nu`` after each iteration (``post_steps_log``, after the
    optimiser step and before evaluation, logging and the checkpoint): the collector's
    ``noise`` becomes :func:`~derbench.algos.noise.snes_noise_update` of the batch's
    ``r_plus`` / ``r_minus`` / ``deltas``, used by the next iteration's population (also on
    Ray: :class:`~derbench.cluster.population.RayPopulationCollector` sends ``noise`` with
    every call).

    Logs ``train/noise`` (the nu of this iteration's population), ``train/noise_grad`` (``G``;
    nan when a reward was not finite) and ``train/noise_skipped`` (1 when nu was kept for a
    non-finite reward). Its state is the current nu, so a resumed run continues bitwise.
    """

    def __init__(self, collector, *, lr: float | None, noise_min: float, noise_max: float) -> None:
        self.collector = collector
        self.lr = lr
        self.noise_min = float(noise_min)
        self.noise_max = float(noise_max)

    def post_steps_log(self, batch: TensorDictBase) -> None:
        from derbench.algos.noise import snes_noise_update

        used = float(self.collector.noise)
        new, info = snes_noise_update(
            used, batch["r_plus"], batch["r_minus"], batch["deltas"], lr=self.lr,
            noise_min=self.noise_min, noise_max=self.noise_max,
        )
        self.collector.noise = new
        self.trainer.metrics.update({"train/noise": used, "train/noise_grad": info["grad"],
                                     "train/noise_skipped": info["skipped"]})

    def state_dict(self) -> dict[str, Any]:
        return {"noise": float(self.collector.noise)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.collector.noise = float(state_dict["noise"])

    def register(self, trainer: EpochTrainer, name: str | None = None) -> None:
        super().register(trainer, name or "noise")


class TrainMetricsHook(_Hook):
    """Start the epoch's metrics from the collected batch (``pre_steps_log``):
    ``{"epoch": e, **metrics_fn(batch)}``."""

    def __init__(self, metrics_fn: Callable[[TensorDictBase], dict[str, float]]) -> None:
        self.metrics_fn = metrics_fn

    def register(self, trainer: EpochTrainer, name: str | None = None) -> None:
        self.trainer = trainer
        trainer.register_op("pre_steps_log", self.pre_steps_log)
        trainer.register_module(name or "train_metrics", self)

    def pre_steps_log(self, batch: TensorDictBase) -> None:
        self.trainer.metrics = {"epoch": self.trainer.epoch, **self.metrics_fn(batch)}


class LossMetricsHook(_Hook):
    """Add the objective's outputs averaged over the epoch's optimisation steps
    (``post_optim_complete_log``), renamed by ``names`` (objective key -> metric)."""

    def __init__(self, names: dict[str, str]) -> None:
        self.names = dict(names)

    def register(self, trainer: EpochTrainer, name: str | None = None) -> None:
        self.trainer = trainer
        trainer.register_op("post_optim_complete_log", self.post_optim_complete_log)
        trainer.register_module(name or "loss_metrics", self)

    def post_optim_complete_log(self, optim_steps: int, losses: TensorDictBase | None) -> None:
        if losses is None:
            return
        for key, metric in self.names.items():
            self.trainer.metrics[metric] = float(losses[key].detach())


class EvaluationHook(_Hook):
    """Every ``every`` epochs (and after the last), add ``evaluate_fn(policy)`` to the metrics.

    ``evaluate_fn`` receives the deterministic policy module and returns ``{"eval/...": value}``
    (:func:`derbench.rollout.evaluate_policy` bound to an evaluation env, typically).
    """

    def __init__(
        self, evaluate_fn: Callable[[TensorDictModule], dict[str, float]], *, every: int = 1
    ) -> None:
        self.evaluate_fn = evaluate_fn
        self.every = int(every)

    def post_steps_log(self, batch: TensorDictBase) -> None:
        if self.trainer.due(self.every):
            self.trainer.metrics.update(self.evaluate_fn(self.trainer.policy_module()))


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
        self.csv = MetricsCSV(csv_path) if csv_path is not None else None
        self.rows: list[list[str]] = []  # the file's rows so far, cells as written
        self._restored = False  # rows came from a checkpoint

    def register(self, trainer: EpochTrainer, name: str | None = None) -> None:
        super().register(trainer, name)
        trainer.register_op("setup", self.setup)

    def state_dict(self) -> dict[str, Any]:
        """The metrics rows so far, as the file holds them: the checkpoint carries them."""
        if self.csv is None:
            return {}
        return {"metrics_columns": list(self.csv.columns or []), "metrics_rows": [list(r) for r in self.rows]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if "metrics_rows" in state_dict and self.csv is not None:
            self.csv.columns = list(state_dict["metrics_columns"]) or None
            self.rows = [list(r) for r in state_dict["metrics_rows"]]
            self._restored = True

    def setup(self) -> None:
        """Keep the rows of epochs already done (a resumed run), drop any later ones; a file
        that is not the checkpoint's rows is rebuilt from them (:mod:`~derbench.algos.metricsfile`)."""
        epoch = self.trainer.epoch
        if isinstance(self.logger, CSVLogger):  # before it opens its files (it appends)
            trim_scalar_files(Path(self.logger.experiment.log_dir) / "scalars", epoch)
        if self.csv is None:
            return
        if epoch == 0:
            self.rows = []
            self.csv.path.unlink(missing_ok=True)
            return
        if self._restored:
            repair_metrics(self.csv.path, self.csv.columns or [], self.rows)
            return
        if self.csv.path.exists():  # a checkpoint of an older derbench: it carries no rows
            columns, self.rows = keep_rows_up_to(self.csv.path, epoch)
            self.csv.columns = columns or None

    def post_steps_log(self, batch: TensorDictBase) -> None:
        metrics = self.trainer.metrics
        epoch = int(metrics["epoch"])
        if self.logger is not None:
            for key, value in metrics.items():
                if key != "epoch" and _finite_number(value):
                    self.logger.log_scalar(key, float(value), step=epoch)
        if self.csv is not None:
            self.rows.append(self.csv.write(metrics))


class MetricsCSV:
    """The wide per-epoch ``metrics.csv``, one :meth:`write` per epoch: columns
    :data:`METRIC_COLUMNS` then the first row's other keys sorted (or an existing file's
    columns, set by the caller), floats written with ``repr``. Used by :class:`LogHook` and the
    recipes, so both write the same file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.columns: list[str] | None = None

    def write(self, row: dict[str, Any]) -> list[str]:
        """Append ``row``; returns its cells as written."""
        if self.columns is None:
            self.columns = [*METRIC_COLUMNS, *sorted(k for k in row if k not in METRIC_COLUMNS)]
        new = not self.path.exists()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with writing(self.path), self.path.open("a", newline="") as f:  # (signals wait)
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow({k: _format(v) for k, v in row.items()})
        return ["" if row.get(c) is None else str(_format(row[c])) for c in self.columns]


class CheckpointHook(_Hook):
    """Every ``every`` epochs (0: only after the last), write ``checkpoint.pt`` and ``policy.pt``.

    Both are written atomically and sealed with a digest (:mod:`derbench.algos.checkpoint`),
    then the folder's ``manifest.json`` (:mod:`derbench.manifest`);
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

    def register(self, trainer: EpochTrainer, name: str | None = None) -> None:
        super().register(trainer, name)
        trainer.register_op("setup", self.setup)

    def setup(self) -> None:
        """A resumed run: list the folder as it now is (its config may have grown, its metrics
        been rebuilt), not yet complete."""
        if self.trainer.epoch > 0:
            write_manifest(self.directory, RUN_MANIFEST, complete=False)

    def post_steps_log(self, batch: TensorDictBase) -> None:
        if not (self.trainer.due(self.every) or self.trainer.is_last_epoch):
            return
        with held():  # a signal waits for all three files: they describe one epoch
            save_checkpoint(self.checkpoint_path, self.trainer.state_dict(), identity=self.identity)
            meta = {**self.metadata, "epoch": self.trainer.epoch}
            save_policy(self.policy_path, self.trainer.policy, meta)
            write_manifest(self.directory, RUN_MANIFEST, complete=self.trainer.is_last_epoch)


class ProgressHook(_Hook):
    """A tqdm progress bar over epochs showing the latest rewards."""

    def __init__(self, *, desc: str | None = None, disable: bool = False) -> None:
        self.desc = desc
        self.disable = disable
        self.bar = None

    def register(self, trainer: EpochTrainer, name: str | None = None) -> None:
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

    def post_steps_log(self, batch: TensorDictBase) -> None:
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


def _finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _format(value: Any) -> Any:
    if isinstance(value, float):
        return repr(value)
    return value
