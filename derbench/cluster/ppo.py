"""PPO's data source on Ray: TorchRL's own :class:`~torchrl.collectors.distributed.RayCollector`.

:class:`RayEpisodeCollector` is a drop-in for :class:`derbench.algos.ppo.EpisodeCollector`
(the same iterable of one batch per epoch, counters, ``state_dict`` and ``shutdown``): an
epoch is still ``E`` whole episodes, one per env row, every row starting at a reset, yielded
as one ``[E, T]`` TensorDict with the keys the in-process collector yields, but the rows are
stepped by ``K`` remote Ray actors.

* Rows: the ``E`` rows are split into ``K`` contiguous parts as equal as possible
  (:func:`split_rows`: the first ``E mod K`` workers hold one row more); worker ``k`` holds
  rows ``sum(parts[:k]) ..`` of the batch, in one env built by the env factory.
* Collection: a ``RayCollector(sync=True, reset_at_each_iter=True)`` over ``K`` remote
  :class:`torchrl.collectors.Collector` s (``collector_class`` :class:`_EpisodeWorker`, which
  only fixes each worker's frames to its own ``rows * episode_steps`` and pads its batch to the
  largest part so that RayCollector can stack unequal parts; the padding is dropped here).
  Each remote worker reserves ``worker_cpus`` CPUs (Ray's ``num_cpus``).
* Weights: before every epoch's collection :meth:`RayEpisodeCollector.__iter__` calls
  ``RayCollector.update_policy_weights_()``, TorchRL's own weight sync (its default
  ``RayWeightSyncScheme``), which sends the learner actor's current parameters to every worker
  and returns once they are applied; the learner calls nothing extra.
* Seeds: worker ``k``'s env is built with ``seed + 1000 * k``; that seed only decides the draws
  of the reset made when the worker starts, which ``reset_at_each_iter`` discards. Before epoch
  ``i`` (0-based) worker ``k`` re-seeds its env's scenario generator and its process's torch
  generator (the action noise) from ``numpy.random.SeedSequence(seed, spawn_key=(k, i))``
  (:func:`worker_seeds`). An epoch's scenarios and action noise are therefore a function of
  ``(seed, K, i)`` and the weights only: a resumed run (new workers, ``iteration`` restored
  from the checkpoint) collects the same batches as the uninterrupted one, although no remote
  RNG state is checkpointed. They differ from the in-process collector's draws (which come
  from the learner env's generator) and depend on ``K``.

Ray is an optional extra: nothing here imports it (or ``torchrl.collectors.distributed``)
at import time, and the caller owns the Ray runtime (``ray.init`` before, ``ray.shutdown``
after); :meth:`RayEpisodeCollector.shutdown` releases only the workers.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase

from derbench.algos.ppo import PPO

__all__ = ["RayEpisodeCollector", "ray_ppo_collector", "split_rows", "worker_seeds"]

_TRAJ_IDS = ("collector", "traj_ids")


def split_rows(rows: int, workers: int) -> list[int]:
    """``rows`` split into ``workers`` contiguous parts as equal as possible (the first
    ``rows % workers`` parts one larger)."""
    if not 1 <= workers <= rows:
        raise ValueError(
            f"workers must be between 1 and the {rows} env rows (each worker holds one row at "
            f"least), got {workers}"
        )
    q, r = divmod(rows, workers)
    return [q + 1] * r + [q] * (workers - r)


def worker_seeds(seed: int, worker: int, epoch: int) -> tuple[int, int]:
    """``(env_seed, torch_seed)`` of ``worker`` for ``epoch`` (0-based): two words of
    ``numpy.random.SeedSequence(seed, spawn_key=(worker, epoch))``, independent streams for
    every (worker, epoch)."""
    words = np.random.SeedSequence(int(seed) % 2**64, spawn_key=(worker, epoch)).generate_state(2)
    return int(words[0]), int(words[1])


def _worker_env(env_factory: Callable[..., EnvBase], rows: int, seed: int) -> EnvBase:
    """Worker-side env constructor (a module-level function, so it pickles by reference)."""
    return env_factory((rows,), seed=seed)


class _EpisodeWorker(Collector):
    """The remote collector: a :class:`torchrl.collectors.Collector` whose batch is its own
    rows' whole episodes (``episode_frames``), whatever even split RayCollector passes as
    ``frames_per_batch``, padded with copies of its last row up to ``pad_rows`` more rows so
    that the workers' batches stack; and a :meth:`reseed` for the per-epoch seeds."""

    def __init__(self, create_env_fn, policy=None, *, episode_frames: int, pad_rows: int = 0,
                 **kwargs) -> None:
        kwargs["frames_per_batch"] = int(episode_frames)
        super().__init__(create_env_fn, policy, **kwargs)
        self._pad_rows = int(pad_rows)

    def __repr__(self) -> str:  # Ray prefixes the worker's log lines with it
        return f"{type(self).__name__}(worker={self.worker_idx})"

    def reseed(self, env_seed: int, torch_seed: int) -> None:
        """Seed the env's scenario draws and this process's torch generator (action noise)."""
        torch.manual_seed(torch_seed)
        self.env.set_seed(env_seed, static_seed=True)

    def iterator(self):
        for batch in super().iterator():
            if self._pad_rows:
                batch = torch.cat([batch, *[batch[-1:]] * self._pad_rows], 0)
            yield batch


class RayEpisodeCollector:
    """PPO's data source on ``workers`` Ray actors (see the module docstring): one batch of
    ``rows`` whole episodes of ``episode_steps`` steps per epoch, shape ``[rows, episode_steps]``.

    Args:
        env_factory: ``env_factory(batch_size, *, seed, scenarios=None) -> EnvBase``; it is
            pickled to the workers (cloudpickle) and called there once per worker.
        actor: the learner's stochastic actor (``PPO.actor``); its weights are sent to the
            workers before every epoch.
        rows: ``E``, the episodes per epoch (the learner env's batch rows).
        workers: ``K``, ``1 <= K <= E``.
        seed: the run's seed (worker envs and per-epoch seeds derive from it).
        episode_steps: ``T``.
        iterations: epochs to yield (the trainer sets it).
        worker_cpus: Ray ``num_cpus`` reserved by each worker.

    The workers start on the first iteration and stay up across epochs; :meth:`shutdown`
    (which TorchRL's trainer calls at the end of ``train()``) stops them, and a later
    iteration starts fresh ones (with the same per-epoch seeds, so nothing changes but the
    start-up time). Ray must be initialised by the caller (``RuntimeError`` otherwise).
    """

    init_random_frames = 0  # read by torchrl's Trainer

    def __init__(
        self,
        env_factory: Callable[..., EnvBase],
        actor,
        *,
        rows: int,
        workers: int,
        seed: int,
        episode_steps: int,
        iterations: int = 1,
        worker_cpus: float = 1.0,
    ) -> None:
        self.splits = split_rows(int(rows), int(workers))
        if not worker_cpus > 0:
            raise ValueError(f"worker_cpus must be positive, got {worker_cpus}")
        if episode_steps <= 0:
            raise ValueError(f"episode_steps must be positive, got {episode_steps}")
        _require_ray()
        self.env_factory = env_factory
        self.actor = actor
        self.rows, self.workers = int(rows), int(workers)
        self.seed = int(seed)
        self.episode_steps = int(episode_steps)
        self.frames_per_batch = self.rows * self.episode_steps
        self.worker_cpus = float(worker_cpus)
        self.iterations = int(iterations)
        self.iteration = 0
        self.started_at: float | None = None
        self._collector = None  # the RayCollector, while the workers are up
        self._batches = None  # its (endless) iterator

    def worker_build_seed(self, worker: int) -> int:
        """The seed worker ``worker``'s env is built with: ``seed + 1000 * worker``."""
        return self.seed + 1000 * worker

    def _start(self):
        if self._collector is not None:
            return self._collector
        ray = _require_ray()
        need = self.workers * self.worker_cpus
        have = float(ray.cluster_resources().get("CPU", 0.0))
        if need > have:
            raise RuntimeError(
                f"{self.workers} PPO workers of {self.worker_cpus:g} CPUs need {need:g} CPUs; "
                f"the Ray cluster has {have:g} (the actors would wait forever)"
            )
        from torchrl.collectors.distributed import RayCollector

        largest = max(self.splits)
        self._collector = RayCollector(
            [
                partial(_worker_env, self.env_factory, n, self.worker_build_seed(k))
                for k, n in enumerate(self.splits)
            ],
            self.actor,
            # RayCollector splits this evenly; each _EpisodeWorker replaces its share by its
            # own rows' episodes
            frames_per_batch=self.workers * largest * self.episode_steps,
            total_frames=sys.maxsize,  # epochs are counted here
            sync=True,
            reset_at_each_iter=True,
            collector_class=_EpisodeWorker,
            collector_kwargs=[
                {
                    "episode_frames": n * self.episode_steps,
                    "pad_rows": largest - n,
                    "auto_register_policy_transforms": False,  # as EpisodeCollector
                }
                for n in self.splits
            ],
            remote_configs={"num_cpus": self.worker_cpus},
        )
        self._batches = iter(self._collector)
        return self._collector

    def __iter__(self):
        while self.iteration < self.iterations:
            self.started_at = time.perf_counter()
            try:
                collector = self._start()
                collector.update_policy_weights_()  # the learner's current weights
                collector.map_fn(
                    "reseed",
                    [worker_seeds(self.seed, k, self.iteration) for k in range(self.workers)],
                )
                stacked = next(self._batches)
            except BaseException:
                self.shutdown()
                raise
            self.iteration += 1
            yield self._gather(stacked)

    def _gather(self, stacked: TensorDictBase) -> TensorDictBase:
        """``[K, largest, T]`` (padded parts) -> ``[E, T]`` in row order, with
        ``("collector", "traj_ids")`` renumbered ``0, 1, ..`` over the workers (so each row's
        first episode is its row index, as in the in-process collector)."""
        parts = [stacked[k, :n] for k, n in enumerate(self.splits)]
        batch = torch.cat(parts, 0) if len(parts) > 1 else parts[0].clone()
        if _TRAJ_IDS in batch.keys(include_nested=True):
            ids = [part.get(_TRAJ_IDS) for part in parts]
            span = max(int(i.max()) for i in ids) + 1
            unique = torch.cat([i + k * span for k, i in enumerate(ids)], 0)
            dense = torch.unique(unique, return_inverse=True)[1]
            batch.set(_TRAJ_IDS, dense.reshape(unique.shape))
        return batch

    def state_dict(self) -> dict[str, Any]:
        return {"iteration": self.iteration}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])

    def shutdown(self) -> None:
        """Stop the workers (the Ray runtime stays up: it is the caller's)."""
        collector, self._collector, self._batches = self._collector, None, None
        if collector is not None:
            collector.shutdown(shutdown_ray=False)


def ray_ppo_collector(
    ppo: PPO,
    env_factory: Callable[..., EnvBase],
    *,
    workers: int,
    seed: int,
    episode_steps: int,
    iterations: int,
    worker_cpus: float = 1.0,
) -> RayEpisodeCollector:
    """The :class:`RayEpisodeCollector` for ``ppo`` (its actor, its env's ``E`` rows), to use
    as the trainer's collector in place of ``ppo.collector``."""
    rows = int(ppo.env.batch_size.numel())
    if rows * int(episode_steps) != ppo.frames_per_batch:
        raise ValueError(
            f"episode_steps {episode_steps} does not match PPO's {ppo.frames_per_batch} frames "
            f"per epoch over {rows} rows"
        )
    return RayEpisodeCollector(
        env_factory, ppo.actor, rows=rows, workers=workers, seed=seed,
        episode_steps=episode_steps, iterations=iterations, worker_cpus=worker_cpus,
    )


def _require_ray():
    """The ``ray`` module, initialised by the caller (``RuntimeError`` otherwise)."""
    try:
        import ray
    except ImportError:
        raise ImportError(
            "PPO on Ray needs Ray, an optional extra of derbench: pip install 'derbench[ray]'"
        ) from None
    if not ray.is_initialized():
        raise RuntimeError(
            "PPO's Ray collector needs a running Ray runtime: call ray.init(...) (or join a "
            "cluster) before building it; derbench does not start one here"
        )
    return ray
