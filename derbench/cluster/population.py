"""ARS's population rollout on ``K`` Ray actors, bitwise the same as in one process.

The ``2N`` members of an iteration are split into ``K`` contiguous shares (sizes differing by
at most one); worker ``k`` holds a batched env of its ``members_k * S`` rows for the whole run.
Per iteration the learner sends each worker the policy's state (``theta`` and the applied
normaliser: a few hundred floats), the iteration index, its member range and its rows'
scenario seeds; the worker rebuilds its directions from ``(seed, index)``
(:func:`~derbench.algos.population.member_directions`), rolls its rows out and returns per row
the return, the step count, the alive mask and the normaliser's partial statistics (count,
mean, m2). The learner concatenates the rows in member order, which is the single-process row
order, and merges the statistics row by row.

Why the bits agree: every function a row goes through computes that row on its own
(:mod:`derbench.rowwise` in the simulator, an elementwise ``theta +- nu delta``, one batched
matmul per member in :class:`~derbench.algos.policies.PopulationPolicy`, a fixed-length
rollout, per-row reductions), and an episode depends only on its scenario seed, never on what
its worker solved before. Workers and learner must run the same CPU kernels (one machine, or
nodes with the same CPU and libraries).

Faults: a worker is an actor Ray restarts when its process dies (``max_restarts``) and whose
calls it re-runs (``max_task_retries``); a call depends only on its arguments, so the re-run
returns the same rows.
"""

from __future__ import annotations

import os
import pickle
import time
from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor
from torch.nn.utils import parameters_to_vector

from derbench.algos.policies import DeterministicPolicy, PopulationPolicy, make_policy, to_module
from derbench.algos.population import (
    PopulationCollector,
    member_directions,
    member_parameters,
    rollout_rows,
)
from derbench.errors import DerbenchError

__all__ = ["PopulationWorker", "RayPopulationCollector", "member_shares"]

#: Restarts of a dead worker, and re-runs of the call it was serving, before the epoch fails.
RETRIES = 3


def member_shares(members: int, workers: int) -> list[range]:
    """``workers`` contiguous ranges covering ``0 .. members - 1``, sizes within one."""
    if not 1 <= workers <= members:
        raise DerbenchError(
            f"{workers} workers for {members} population members: each worker needs at least "
            f"one member (its S rows), so use 1 <= --workers <= {members}"
        )
    q, extra = divmod(members, workers)
    bounds = [0]
    for k in range(workers):
        bounds.append(bounds[-1] + q + (k < extra))
    return [range(a, b) for a, b in zip(bounds, bounds[1:])]


class PopulationWorker:
    """A Ray actor's share of the population: a batched env of ``rows`` rows and a policy of
    architecture ``arch``, for the whole run (used through ``ray.remote``)."""

    def __init__(self, env_factory, arch: dict[str, Any], *, rows: int, seed: int) -> None:
        torch.set_num_threads(1)  # Ray reserved one CPU; the tensors are small
        self.env = env_factory((rows,), seed=seed)
        self.policy: DeterministicPolicy = make_policy(arch, zero_init=True)
        self.population = PopulationPolicy(self.policy)
        self.module = to_module(self.population)

    def ready(self) -> int:
        """The worker's process id, once its env is built."""
        return os.getpid()

    def rollout(
        self,
        state: dict[str, Tensor],
        *,
        seed: int,
        iteration: int,
        directions: int,
        noise: float,
        members: tuple[int, int],
        scenario_seeds: Tensor,
        max_steps: int,
    ) -> TensorDict:
        """This worker's rows of ``iteration`` (:func:`~derbench.algos.population.rollout_rows`)
        and the seconds it spent on them."""
        start = time.perf_counter()
        self.policy.load_state_dict(state)
        deltas, signs = member_directions(seed, iteration, directions, range(*members),
                                          self.population.num_params)
        theta = parameters_to_vector(self.policy.net.parameters()).detach()
        self.population.set_population(member_parameters(theta, deltas, signs, noise))
        rows = rollout_rows(self.env, self.module, max_steps=max_steps,
                            scenario_seeds=scenario_seeds)
        return rows, time.perf_counter() - start


class RayPopulationCollector(PopulationCollector):
    """:class:`~derbench.algos.population.PopulationCollector` whose rollout runs on ``workers``
    Ray actors (Ray must be connected, :func:`derbench.cluster.connect`).

    Args:
        env_factory: builds each worker's env, ``env_factory((rows,), seed=seed)``; it is sent
            to the workers, so it must pickle (closures over configs do).
        workers: ``K``, at most ``2N``.
        worker_cpus: CPUs Ray reserves per worker.
        **kwargs: :class:`~derbench.algos.population.PopulationCollector`'s arguments but ``env``.

    ``bytes_sent`` / ``bytes_received`` count the pickled arguments and results of the last
    iteration's calls (what crosses the network); ``worker_s`` is each worker's own time on
    them (the rest of the epoch's wall time is Ray and communication).
    """

    def __init__(self, *, env_factory, workers: int, worker_cpus: float = 1.0, **kwargs: Any) -> None:
        import ray

        policy = kwargs["policy"]
        members = 2 * kwargs["directions"]
        self.shares = member_shares(members, workers)
        rows_per = kwargs.get("scenarios_per_direction", 1)
        super().__init__(env=None, **kwargs)
        actor = ray.remote(PopulationWorker).options(
            num_cpus=worker_cpus, max_restarts=RETRIES, max_task_retries=RETRIES
        )
        self.workers = [
            actor.remote(env_factory, policy.arch, rows=len(share) * rows_per, seed=self.seed)
            for share in self.shares
        ]
        self.bytes_sent = self.bytes_received = 0
        self.worker_s: list[float] = []
        self.pids = ray.get([w.ready.remote() for w in self.workers])  # env errors surface here

    def _check_env(self, env) -> None:
        """No local env: the workers hold the rows."""

    def rollout(self, deltas: Tensor, scenario_seeds: Tensor) -> TensorDict:
        import ray

        state = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
        s = self.scenarios
        calls = [
            dict(state=state, seed=self.seed, iteration=self.iteration, directions=self.directions,
                 noise=self.noise, members=(share.start, share.stop),
                 scenario_seeds=scenario_seeds[share.start * s:share.stop * s].clone(),
                 max_steps=self.max_steps)
            for share in self.shares
        ]
        results = ray.get([w.rollout.remote(**call) for w, call in zip(self.workers, calls)])
        parts = [rows for rows, _ in results]
        self.worker_s = [seconds for _, seconds in results]
        self.bytes_sent = sum(len(pickle.dumps(call)) for call in calls)
        self.bytes_received = sum(len(pickle.dumps(result)) for result in results)
        return torch.cat(parts, 0)

    def shutdown(self) -> None:
        """Stop the workers (the cluster stays up)."""
        import ray

        for worker in self.workers:
            ray.kill(worker)
        self.workers = []
