"""TorchRL's :class:`~torchrl.trainers.Trainer`, counted in epochs, for ARS, Adam-ARS and PPO.

Every algorithm is the same four pieces in TorchRL's own trainer: a data source (``collector``:
:class:`~derbench.algos.population.PopulationCollector` for ARS, one
:class:`torchrl.collectors.Collector` batch per epoch for PPO), an objective (``loss_module``:
:class:`~derbench.algos.ars.ARSLoss` or :class:`torchrl.objectives.ClipPPOLoss`), an optimiser,
and hooks registered at TorchRL's stages (:mod:`derbench.algos.hooks`; TorchRL's own hooks
register the same way). One epoch is one collected batch:

    batch_process (normaliser / GAE + replay buffer) -> pre_steps_log (train metrics)
    -> optimisation steps (torchrl's DefaultOptimizationStepper) -> post_optim_complete_log
    (loss metrics) -> post_steps (epoch time, env steps) -> post_steps_log (evaluation,
    metrics.csv, checkpoint, progress bar)

:class:`EpochTrainer` adds what a run folder needs on top: the epoch counter (the data
source's iteration), the epoch's metrics, the deterministic policy saved to ``policy.pt``, and
checkpoints that also hold the RNG states, so a resumed run is bitwise the uninterrupted one.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from derbench.algos.policies import DeterministicPolicy, to_module

__all__ = ["EpochTrainer"]


class EpochTrainer(Trainer):
    """A :class:`torchrl.trainers.Trainer` that runs ``epochs`` batches of its ``collector``.

    Args:
        name: algorithm name (``"ars"``, ``"adam-ars"``, ``"ppo"``).
        collector: iterable of batches with ``iteration`` / ``iterations`` counters and
            ``state_dict``; it stops after ``epochs`` batches.
        loss_module, optimizer: TorchRL's objective and the optimiser of its parameters.
        policy: the deterministic policy evaluated and saved to ``policy.pt``.
        env: the training env (its generator is checkpointed).
        epochs: total epochs (a resumed run continues up to it).
        optim_steps_per_batch, num_epochs: optimisation steps per pass, passes per batch
            (``None`` steps: until the ``process_optim_batch`` hook raises StopIteration).
        clip_norm: gradient-norm clip (``None``: none).

    After each epoch ``trainer.metrics`` holds ``{"epoch": e, ...}``; hooks add to it.
    """

    def __init__(
        self,
        *,
        name: str,
        collector,
        loss_module: nn.Module,
        optimizer: torch.optim.Optimizer,
        policy: DeterministicPolicy,
        env: EnvBase,
        epochs: int,
        optim_steps_per_batch: int | None = 1,
        num_epochs: int = 1,
        clip_norm: float | None = None,
    ) -> None:
        if epochs <= 0:
            raise ValueError(f"epochs must be positive, got {epochs}")
        super().__init__(
            collector=collector,
            total_frames=sys.maxsize,  # the collector stops after `epochs` batches
            frame_skip=1,
            optim_steps_per_batch=optim_steps_per_batch,
            num_epochs=num_epochs,
            loss_module=loss_module,
            optimizer=optimizer,
            optimization_stepper=DefaultOptimizationStepper(),
            clip_grad_norm=True,
            clip_norm=clip_norm,
            progress_bar=False,  # derbench.algos.hooks.ProgressHook counts epochs
            auto_log_optim_steps=False,  # metrics go through the epoch's metrics dict
        )
        self.name = name
        self.policy = policy
        self.env = env
        self.epochs = int(epochs)
        collector.iterations = self.epochs
        self.metrics: dict[str, float] = {}
        self.register_op("post_steps", self._clock)

    def _clock(self) -> None:
        """``time/epoch_s`` (since the data source began the batch) and ``time/env_steps``
        (the collected frames: env transitions) once the update is done."""
        self.metrics["time/epoch_s"] = time.perf_counter() - self.collector.started_at
        self.metrics["time/env_steps"] = float(self.collected_frames)

    @property
    def epoch(self) -> int:
        """Epochs done so far."""
        return self.collector.iteration

    @property
    def is_last_epoch(self) -> bool:
        return self.epoch >= self.epochs

    def due(self, every: int) -> bool:
        """Whether a periodic hook with period ``every`` (0: never) fires at this epoch."""
        return every > 0 and (self.epoch % every == 0 or self.is_last_epoch)

    def policy_module(self) -> TensorDictModule:
        """The current deterministic policy as a TensorDictModule (for evaluation)."""
        return to_module(self.policy)

    def train(self) -> dict[str, float]:
        """Train up to ``epochs`` epochs; returns the last epoch's metrics."""
        if self.epoch < self.epochs:
            super().train()
        return self.metrics

    def step(self) -> dict[str, float]:
        """Train one more epoch (raising ``epochs``); its metrics. For benchmarks and tests."""
        self.epochs = self.collector.iterations = self.epoch + 1
        return self.train()

    # ------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """TorchRL's trainer state (collector, objective, optimiser, hooks, counters), the
        epoch, and the RNG states."""
        rng: dict[str, Any] = {"torch": torch.get_rng_state()}
        env_rng = getattr(self.env, "rng", None)
        if isinstance(env_rng, torch.Generator):
            rng["env"] = env_rng.get_state()
        return {"epoch": self.epoch, "algorithm": self.name, "trainer": super().state_dict(), "rng": rng}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("algorithm") != self.name:
            raise ValueError(f"the checkpoint is for {state.get('algorithm')!r}, not {self.name!r}")
        super().load_state_dict(state["trainer"])
        torch.set_rng_state(state["rng"]["torch"])
        env_rng = getattr(self.env, "rng", None)
        if "env" in state["rng"] and isinstance(env_rng, torch.Generator):
            env_rng.set_state(state["rng"]["env"])
