"""ARS's data source: one batch is one iteration's population rollout.

Iteration ``j`` draws ``N`` directions, addressed by ``(seed, j * N + k)``
(:func:`~derbench.algos.ars.sample_directions`), sets the ``2N`` policies
``theta +- nu delta_k`` on a :class:`~derbench.algos.policies.PopulationPolicy`, and rolls them
out as ONE batched env of ``2N * S`` rows: the ``+`` and ``-`` policy of a direction see the same
``S`` scenarios (common random numbers; every direction does with ``shared_scenarios``).

It is iterable like a TorchRL collector, so :class:`torchrl.trainers.Trainer` takes it as its
``collector``. Each batch is a TensorDict (batch size ``[]``) holding

* ``deltas`` ``[N, n_params]``, ``r_plus`` / ``r_minus`` ``[N]``: the (shifted) mean return of
  each member over its ``S`` scenarios, what :class:`~derbench.algos.ars.ARSLoss` reads;
* ``returns`` ``[2N, S]`` (unshifted), ``observations`` ``[frames, obs_dim]`` (the states the
  population acted on, for the normaliser);
* ``("collector", "mask")`` ``[2N S, T]``: the steps that belong to an episode, so the trainer
  counts env transitions as its frames.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor
from torch.nn.utils import parameters_to_vector
from torchrl.envs import EnvBase

from derbench.algos.ars import sample_directions
from derbench.algos.policies import DeterministicPolicy, PopulationPolicy, to_module
from derbench.rollout import run_episodes

__all__ = ["PopulationCollector"]


class PopulationCollector:
    """Yield one population rollout per ARS iteration, ``iterations`` in all.

    Args:
        env: batched env of batch size ``[2 * directions * scenarios_per_direction]``; its
            reset reads ``"scenario_seed"`` (int64 ``[B]``).
        policy: the central policy ``theta`` (read, never changed here).
        directions: ``N``.
        noise: ``nu``.
        scenarios_per_direction: ``S``.
        shared_scenarios: every direction sees the same ``S`` scenarios.
        max_steps: rollout horizon (env steps).
        reward_shift: subtracted from every step's reward in ``r_plus`` / ``r_minus``.
        seed: seeds the directions and the scenario draws.
        iterations: batches to yield in all (a resumed collector yields the rest).
    """

    init_random_frames = 0  # read by torchrl's Trainer

    def __init__(
        self,
        *,
        env: EnvBase,
        policy: DeterministicPolicy,
        directions: int,
        noise: float,
        scenarios_per_direction: int = 1,
        shared_scenarios: bool = False,
        max_steps: int,
        reward_shift: float = 0.0,
        seed: int = 0,
        iterations: int,
    ) -> None:
        rows = 2 * directions * scenarios_per_direction
        if tuple(env.batch_size) != (rows,):
            raise ValueError(
                f"ARS with {directions} directions x {scenarios_per_direction} scenarios needs an env "
                f"of batch size [{rows}], got {list(env.batch_size)}"
            )
        self.env = env
        self.policy = policy
        self.directions = int(directions)
        self.noise = float(noise)
        self.scenarios = int(scenarios_per_direction)
        self.shared_scenarios = bool(shared_scenarios)
        self.max_steps = int(max_steps)
        self.reward_shift = float(reward_shift)
        self.seed = int(seed)
        self.iterations = int(iterations)
        self.population = PopulationPolicy(policy)
        self._module = to_module(self.population)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.iteration = 0
        self.started_at: float | None = None  # perf_counter() when the last batch began

    def __iter__(self):
        while self.iteration < self.iterations:
            yield self.next_batch()

    def population_parameters(self, deltas: Tensor) -> Tensor:
        """``[2N, n]``: rows ``2k`` and ``2k + 1`` are ``theta + nu delta_k`` and ``theta - nu delta_k``."""
        theta = parameters_to_vector(self.policy.net.parameters()).detach()
        signs = torch.tensor([1.0, -1.0], dtype=theta.dtype).view(1, 2, 1)
        return (theta + self.noise * signs * deltas.unsqueeze(1)).reshape(-1, theta.numel())

    def scenario_seeds(self) -> Tensor:
        """``[2N * S]`` int64 seeds: fresh per iteration, shared by the two rows of a +/- pair
        (and by every direction with ``shared_scenarios``)."""
        seeds = torch.randint(
            0, 2**31 - 1, (1 if self.shared_scenarios else self.directions, 1, self.scenarios),
            generator=self.generator, dtype=torch.int64,
        )
        return seeds.expand(self.directions, 2, -1).reshape(-1)

    def next_batch(self) -> TensorDict:
        """Roll out iteration ``self.iteration``'s population; see the module docstring."""
        self.started_at = time.perf_counter()
        n = self.directions
        indices = range(self.iteration * n, (self.iteration + 1) * n)
        deltas = sample_directions(self.seed, indices, self.population.num_params)
        self.population.set_population(self.population_parameters(deltas))
        batch = run_episodes(
            self.env, self._module, max_steps=self.max_steps, scenario_seeds=self.scenario_seeds()
        )
        # Members are interleaved (+, -) per direction; a member's reward is its S-scenario mean.
        shifted = (batch.returns - self.reward_shift * batch.steps).reshape(2 * n, self.scenarios).mean(1)
        self.iteration += 1
        return TensorDict(
            {
                "deltas": deltas,
                "r_plus": shifted[0::2],
                "r_minus": shifted[1::2],
                "returns": batch.returns.reshape(2 * n, self.scenarios),
                "observations": batch.observations(),
                ("collector", "mask"): batch.alive,
            },
            batch_size=[],
        )

    # ---------------------------------------------------------- collector interface
    def state_dict(self) -> dict[str, Any]:
        return {"iteration": self.iteration, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])
        self.generator.set_state(state["generator"])

    def shutdown(self) -> None:
        """Nothing to release: the env belongs to the caller."""
