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
* ``returns`` ``[2N, S]`` (unshifted);
* ``("states", "count" | "mean" | "m2")`` ``[2N S, ...]``: each row's statistics of the states
  it acted on, for the normaliser (merged in row order, so they are the same bits however the
  rows were split);
* ``("collector", "mask")`` ``[2N S, T]``: the steps that belong to an episode, so the trainer
  counts env transitions as its frames.

The rollout itself (:meth:`PopulationCollector.rollout`) depends only on the iteration, the
members, ``theta`` and the scenario seeds (:func:`member_directions`, :func:`member_parameters`,
:func:`rollout_rows`): :class:`~derbench.cluster.population.RayPopulationCollector` runs the
same functions on ``K`` Ray actors, each for its share of the members.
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
from derbench.algos.normalizer import row_statistics
from derbench.algos.policies import DeterministicPolicy, PopulationPolicy, to_module
from derbench.rollout import run_episodes

__all__ = ["PopulationCollector", "member_directions", "member_parameters", "rollout_rows"]


def member_directions(
    seed: int, iteration: int, directions: int, members: range, dim: int
) -> tuple[Tensor, Tensor]:
    """``(deltas [M, dim], signs [M])`` of population members ``members`` (of ``2N``) in
    iteration ``iteration``: member ``2k`` is ``theta + nu delta_k``, ``2k + 1`` is
    ``theta - nu delta_k``, ``delta_k`` addressed by ``(seed, iteration * N + k)``."""
    if not 0 <= members.start <= members.stop <= 2 * directions:
        raise ValueError(f"members {members} outside 0..{2 * directions}")
    indices = [iteration * directions + m // 2 for m in members]
    signs = torch.tensor([1.0 - 2.0 * (m % 2) for m in members], device="cpu")
    return sample_directions(seed, indices, dim), signs


def member_parameters(theta: Tensor, deltas: Tensor, signs: Tensor, noise: float) -> Tensor:
    """``[M, n]``: ``theta + nu * sign_m * delta_m``, elementwise (a member's bits do not depend
    on the others)."""
    return theta + (noise * signs.to(theta.device)).unsqueeze(1) * deltas.to(theta.device)


@torch.no_grad()
def rollout_rows(env: EnvBase, module, *, max_steps: int, scenario_seeds: Tensor) -> TensorDict:
    """One episode per row of ``env`` from ``scenario_seeds``; per row (batch ``[R]``):
    ``returns``, ``steps``, ``("collector", "mask")`` ``[R, max_steps]`` and the ``"states"``
    statistics. Always ``max_steps`` steps, so the rows of several calls line up."""
    batch = run_episodes(env, module, max_steps=max_steps, scenario_seeds=scenario_seeds,
                         break_when_all_done=False)
    count, mean, m2 = row_statistics(batch.rollout["observation"], batch.alive)
    return TensorDict(
        {
            "returns": batch.returns,
            "steps": batch.steps,
            ("collector", "mask"): batch.alive,
            "states": {"count": count, "mean": mean, "m2": m2},
        },
        batch_size=batch.returns.shape,
    )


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
        self.env = env
        self.policy = policy
        self.directions = int(directions)
        self.noise = float(noise)
        self.scenarios = int(scenarios_per_direction)
        self._check_env(env)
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

    def _check_env(self, env: EnvBase) -> None:
        rows = 2 * self.directions * self.scenarios
        if tuple(env.batch_size) != (rows,):
            raise ValueError(
                f"ARS with {self.directions} directions x {self.scenarios} scenarios needs an env "
                f"of batch size [{rows}], got {list(env.batch_size)}"
            )

    def __iter__(self):
        while self.iteration < self.iterations:
            yield self.next_batch()

    def population_parameters(self, deltas: Tensor) -> Tensor:
        """``[2N, n]``: rows ``2k`` and ``2k + 1`` are ``theta + nu delta_k`` and ``theta - nu delta_k``."""
        theta = parameters_to_vector(self.policy.net.parameters()).detach()
        signs = torch.tensor([1.0, -1.0], device="cpu").repeat(self.directions)
        return member_parameters(theta, deltas.repeat_interleave(2, 0), signs, self.noise)

    def _device(self) -> torch.device:
        return next(self.policy.net.parameters()).device

    def scenario_seeds(self) -> Tensor:
        """``[2N * S]`` int64 seeds: fresh per iteration, shared by the two rows of a +/- pair
        (and by every direction with ``shared_scenarios``)."""
        seeds = torch.randint(
            0, 2**31 - 1, (1 if self.shared_scenarios else self.directions, 1, self.scenarios),
            generator=self.generator, dtype=torch.int64, device="cpu",
        )
        return seeds.expand(self.directions, 2, -1).reshape(-1)

    def next_batch(self) -> TensorDict:
        """Roll out iteration ``self.iteration``'s population; see the module docstring."""
        self.started_at = time.perf_counter()
        n = self.directions
        indices = range(self.iteration * n, (self.iteration + 1) * n)
        # drawn on the CPU (the same bits on every device), used where theta lives
        deltas = sample_directions(self.seed, indices, self.population.num_params).to(self._device())
        rows = self.rollout(deltas, self.scenario_seeds())
        # Members are interleaved (+, -) per direction; a member's reward is its S-scenario mean.
        shifted = (rows["returns"] - self.reward_shift * rows["steps"]).reshape(2 * n, self.scenarios).mean(1)
        self.iteration += 1
        return TensorDict(
            {
                "deltas": deltas,
                "r_plus": shifted[0::2],
                "r_minus": shifted[1::2],
                "returns": rows["returns"].reshape(2 * n, self.scenarios),
                "states": rows["states"],
                ("collector", "mask"): rows["collector", "mask"],
            },
            batch_size=[],
        )

    def rollout(self, deltas: Tensor, scenario_seeds: Tensor) -> TensorDict:
        """The ``2N S`` rows of this iteration (:func:`rollout_rows`), here in ``self.env``."""
        self.population.set_population(self.population_parameters(deltas))
        return rollout_rows(self.env, self._module, max_steps=self.max_steps,
                            scenario_seeds=scenario_seeds)

    # ---------------------------------------------------------- collector interface
    def state_dict(self) -> dict[str, Any]:
        return {"iteration": self.iteration, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])
        self.generator.set_state(state["generator"])

    def shutdown(self) -> None:
        """Nothing to release: the env belongs to the caller."""
