"""An epoch loop with registered hooks, shared by ARS, Adam-ARS and PPO.

It follows :class:`torchrl.trainers.Trainer`'s design at the scale this project needs: the
algorithm owns collection and optimisation (``algorithm.step()`` = one epoch, returning its
metrics), and everything else (evaluation, logging, checkpoints, the progress bar) is a hook
registered with :meth:`Trainer.register_op` at a stage, or a
:class:`torchrl.trainers.TrainerHookBase` whose ``register`` does that
(:mod:`derbench.algos.hooks`). Hooks run in the order they were registered.

A training algorithm provides::

    name: str                       # "ars", "adam-ars", "ppo"
    env: EnvBase                    # its training env
    policy: DeterministicPolicy     # the policy saved to policy.pt
    step() -> dict[str, float]      # one epoch; metrics such as "train/reward"
    policy_module() -> TensorDictModule   # deterministic, for evaluation
    state_dict() / load_state_dict()
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase

from derbench.algos.policies import DeterministicPolicy

__all__ = ["STAGES", "Algorithm", "Trainer"]

#: Hook stages: ``setup`` and ``shutdown`` run once; ``pre_epoch`` / ``post_epoch`` every epoch.
STAGES = ("setup", "pre_epoch", "post_epoch", "shutdown")


class Algorithm(Protocol):
    name: str
    env: EnvBase
    policy: DeterministicPolicy

    def step(self) -> dict[str, float]: ...

    def policy_module(self) -> TensorDictModule: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class Trainer:
    """Run ``algorithm.step()`` until ``epochs`` epochs are done, calling hooks around it.

    After each step ``trainer.metrics`` holds ``{"epoch": e, **step_metrics, "time/epoch_s": s}``;
    ``post_epoch`` hooks read it and may add to it (evaluation does) before later hooks log it.

    Args:
        algorithm: see the module docstring.
        epochs: total number of epochs (a resumed run continues up to it).

    Examples:
        >>> trainer = Trainer(algo, epochs=10)            # doctest: +SKIP
        >>> trainer.register_op("post_epoch", lambda: print(trainer.metrics["train/reward"]))
        >>> trainer.train()
    """

    def __init__(self, algorithm: Algorithm, *, epochs: int) -> None:
        if epochs <= 0:
            raise ValueError(f"epochs must be positive, got {epochs}")
        self.algorithm = algorithm
        self.epochs = int(epochs)
        self.epoch = 0
        self.metrics: dict[str, float] = {}
        self._ops: dict[str, list[Callable[[], None]]] = {stage: [] for stage in STAGES}
        self._modules: dict[str, Any] = {}

    # ------------------------------------------------------------------- hooks
    def register_op(self, dest: str, op: Callable[[], None]) -> None:
        """Call ``op()`` at stage ``dest`` (one of :data:`STAGES`)."""
        if dest not in self._ops:
            raise ValueError(f"unknown hook stage {dest!r}: expected one of {STAGES}")
        self._ops[dest].append(op)

    def register_module(self, name: str, module: Any) -> None:
        """Include ``module.state_dict()`` in the trainer's checkpoints under ``name``."""
        if name in self._modules:
            raise ValueError(f"a hook named {name!r} is already registered")
        self._modules[name] = module

    def _run(self, stage: str) -> None:
        for op in self._ops[stage]:
            op()

    @property
    def is_last_epoch(self) -> bool:
        return self.epoch >= self.epochs

    def due(self, every: int) -> bool:
        """Whether a periodic hook with period ``every`` (0: never) fires at this epoch."""
        return every > 0 and (self.epoch % every == 0 or self.is_last_epoch)

    # -------------------------------------------------------------------- loop
    def train(self) -> dict[str, float]:
        """Train up to ``epochs`` epochs; returns the last epoch's metrics."""
        self._run("setup")
        try:
            while self.epoch < self.epochs:
                self._run("pre_epoch")
                start = time.perf_counter()
                step_metrics = self.algorithm.step()
                elapsed = time.perf_counter() - start
                self.epoch += 1
                self.metrics = {"epoch": self.epoch, **step_metrics, "time/epoch_s": elapsed}
                self._run("post_epoch")
        finally:
            self._run("shutdown")
        return self.metrics

    # ------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs: epoch, algorithm, hooks and the RNG states."""
        rng: dict[str, Any] = {"torch": torch.get_rng_state()}
        env_rng = getattr(self.algorithm.env, "rng", None)
        if isinstance(env_rng, torch.Generator):
            rng["env"] = env_rng.get_state()
        return {
            "epoch": self.epoch,
            "algorithm": self.algorithm.state_dict(),
            "hooks": {name: module.state_dict() for name, module in self._modules.items()},
            "rng": rng,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.epoch = int(state["epoch"])
        self.algorithm.load_state_dict(state["algorithm"])
        for name, module_state in state.get("hooks", {}).items():
            if name in self._modules:
                self._modules[name].load_state_dict(module_state)
        torch.set_rng_state(state["rng"]["torch"])
        env_rng = getattr(self.algorithm.env, "rng", None)
        if "env" in state["rng"] and isinstance(env_rng, torch.Generator):
            env_rng.set_state(state["rng"]["env"])
