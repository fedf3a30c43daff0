"""Augmented Random Search (Mania et al. 2018) and Adam-ARS (the paper's Algorithm 2).

One iteration ``j``:

1. draw ``N`` directions ``delta_k`` (i.i.d. standard normal, one seeded
   :class:`torch.Generator` per direction, addressed by ``(seed, j * N + k)``);
2. evaluate the ``2N`` policies ``theta +- nu * delta_k`` as *one* batched environment of
   ``2N * S`` rows (:class:`~derbench.algos.policies.PopulationPolicy`); the ``+`` and ``-``
   policy of a direction see the same ``S`` scenarios (common random numbers);
3. keep the top ``b`` directions by ``max(r+, r-)`` and form
   ``g = 1 / (b * sigma_R) * sum_k (r+_k - r-_k) delta_k``, ``sigma_R`` the std of the ``2b``
   rewards used;
4. ascend: ARS does ``theta += alpha * g`` (``torch.optim.SGD``); Adam-ARS feeds ``g`` to
   ``torch.optim.Adam`` (``lr = alpha``). Both set ``.grad = -g`` and call ``step()``, so the
   minimising optimiser ascends the reward with no hidden double negation;
5. ARS-V2: fold every state of the ``2N`` training rollouts into the running normaliser, which
   applies the new statistics from iteration ``j + 1`` on.

The paper writes ``g_j`` with the factor ``alpha`` and then calls ``ADAM(theta, g_j, alpha)``.
Adam's step is invariant to the scale of its gradient (up to ``eps``), so feeding ``g`` without
``alpha`` and using ``alpha`` as Adam's step size is the same update.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.nn.utils import parameters_to_vector
from torchrl.envs import EnvBase

from derbench.algos.policies import DeterministicPolicy, PopulationPolicy, to_module
from derbench.rollout import run_episodes

__all__ = ["ARS", "ars_gradient", "direction_seed", "sample_directions", "top_directions"]

_SEED_MAX = 2**63 - 1


def direction_seed(seed: int, index: int) -> int:
    """A well-mixed 63-bit generator seed for direction ``index`` of a run seeded ``seed``."""
    if index < 0:
        raise ValueError(f"direction index must be >= 0, got {index}")
    state = np.random.SeedSequence(
        [int(seed) & 0xFFFFFFFF, int(seed) >> 32 & 0xFFFFFFFF, int(index)]
    )
    return int(state.generate_state(1, np.uint64)[0]) & _SEED_MAX


def sample_directions(
    seed: int, indices: Sequence[int], dim: int, *, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Directions ``delta_i`` (standard normal, ``[len(indices), dim]``), each from its own seed.

    Direction ``i`` depends only on ``(seed, i, dim)``: it can be rebuilt anywhere, so there is no
    shared noise table.
    """
    out = torch.empty(len(indices), dim, dtype=dtype)
    gen = torch.Generator()
    for row, index in enumerate(indices):
        gen.manual_seed(direction_seed(seed, int(index)))
        out[row] = torch.randn(dim, generator=gen, dtype=dtype)
    return out


def top_directions(r_plus: Tensor, r_minus: Tensor, b: int) -> Tensor:
    """Indices of the ``b`` directions with the largest ``max(r+, r-)``, best first."""
    n = r_plus.numel()
    if not 1 <= b <= n:
        raise ValueError(f"top_directions needs 1 <= b <= N, got b={b}, N={n}")
    return torch.topk(torch.maximum(r_plus, r_minus), b, sorted=True).indices


def ars_gradient(
    r_plus: Tensor, r_minus: Tensor, deltas: Tensor, b: int
) -> tuple[Tensor, dict[str, float]]:
    """ARS's ascent direction ``1/(b sigma_R) sum_top-b (r+ - r-) delta`` and its statistics.

    Args:
        r_plus, r_minus: ``[N]`` rewards of ``theta + nu delta_k`` and ``theta - nu delta_k``.
        deltas: ``[N, n_params]`` directions.
        b: number of top directions used.

    Returns:
        ``(g, info)`` with ``g`` shaped ``[n_params]`` and ``info`` holding ``sigma_r`` (the std
        of the ``2b`` rewards used; population std as ``np.std`` in the reference code).
        When those ``2b`` rewards are all equal, ``sigma_r`` is 0 and ``g`` is 0.
    """
    if r_plus.shape != r_minus.shape or r_plus.ndim != 1 or deltas.shape[0] != r_plus.shape[0]:
        raise ValueError(
            f"shape mismatch: r_plus {tuple(r_plus.shape)}, r_minus {tuple(r_minus.shape)}, "
            f"deltas {tuple(deltas.shape)}"
        )
    idx = top_directions(r_plus, r_minus, b)
    rp, rm = r_plus[idx].to(deltas.dtype), r_minus[idx].to(deltas.dtype)
    sigma_r = torch.cat([rp, rm]).std(correction=0)
    weighted = (rp - rm) @ deltas[idx]
    if sigma_r > 0:
        g = weighted / (b * sigma_r)
    else:
        g = torch.zeros_like(weighted)
    return g, {"sigma_r": float(sigma_r)}


class ARS:
    """ARS / Adam-ARS on a natively batched TorchRL env of batch size ``[2 * N * S]``.

    Args:
        env: the training env, batch size ``[2 * directions * scenarios_per_direction]``; its
            reset reads ``"scenario_seed"`` (int64 ``[B]``).
        policy: the deterministic policy trained in place (normaliser inside).
        directions: ``N``, directions sampled per iteration.
        top_directions: ``b`` (``1 <= b <= N``); ``None`` uses all ``N``.
        noise: ``nu``, the exploration noise.
        step_size: ``alpha``.
        optimizer: ``"adam"`` (Adam-ARS) or ``"sgd"`` (ARS's plain ascent).
        betas, eps: Adam's parameters.
        normalize_states: ARS-V2 (``True``) or V1 (``False``: the normaliser stays the identity).
        scenarios_per_direction: ``S``, scenarios each +/- pair is evaluated on (mean reward).
        shared_scenarios: every direction of an iteration sees the same ``S`` scenarios, not
            only the two policies of a pair, so the top-``b`` ranking by ``max(r+, r-)``
            compares directions rather than how hard their scenarios were.
        max_steps: rollout horizon (env steps); the episode ends earlier at ``done``.
        reward_shift: subtracted from every step's reward in training (the reference's
            ``--shift``); evaluation is unshifted.
        seed: seeds the directions and the scenario draws.
    """

    name = "ars"

    def __init__(
        self,
        *,
        env: EnvBase,
        policy: DeterministicPolicy,
        directions: int,
        top_directions: int | None = None,
        noise: float,
        step_size: float,
        optimizer: str = "sgd",
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        normalize_states: bool = True,
        scenarios_per_direction: int = 1,
        shared_scenarios: bool = False,
        max_steps: int,
        reward_shift: float = 0.0,
        seed: int = 0,
    ) -> None:
        if directions <= 0:
            raise ValueError(f"directions must be a positive integer, got {directions}")
        b = directions if top_directions is None else top_directions
        if not 1 <= b <= directions:
            raise ValueError(f"top_directions must be in 1..directions={directions}, got {b}")
        if scenarios_per_direction <= 0:
            raise ValueError(
                f"scenarios_per_direction must be positive, got {scenarios_per_direction}"
            )
        if noise <= 0 or step_size <= 0:
            raise ValueError(f"noise and step_size must be positive, got {noise} and {step_size}")
        if max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        rows = 2 * directions * scenarios_per_direction
        if tuple(env.batch_size) != (rows,):
            raise ValueError(
                f"ARS with {directions} directions x {scenarios_per_direction} scenarios needs an env "
                f"of batch size [{rows}], got {list(env.batch_size)}"
            )
        self.env = env
        self.policy = policy
        self.directions = int(directions)
        self.b = int(b)
        self.noise = float(noise)
        self.scenarios = int(scenarios_per_direction)
        self.shared_scenarios = bool(shared_scenarios)
        self.normalize_states = bool(normalize_states)
        self.max_steps = int(max_steps)
        self.reward_shift = float(reward_shift)
        self.seed = int(seed)
        params = list(policy.net.parameters())
        if optimizer == "adam":
            self.optimizer: torch.optim.Optimizer = torch.optim.Adam(
                params, lr=step_size, betas=betas, eps=eps
            )
        elif optimizer == "sgd":
            self.optimizer = torch.optim.SGD(params, lr=step_size)
        else:
            raise ValueError(f"unknown optimizer {optimizer!r}: expected 'adam' or 'sgd'")
        self.name = "adam-ars" if optimizer == "adam" else "ars"
        self.population = PopulationPolicy(policy)
        self._population_module = to_module(self.population)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.iteration = 0
        self.env_steps = 0

    # --------------------------------------------------------------------- one step
    def population_parameters(self, deltas: Tensor) -> Tensor:
        """``[2N, n]``: rows ``2k`` and ``2k + 1`` are ``theta + nu delta_k`` and ``theta - nu delta_k``."""
        theta = parameters_to_vector(self.policy.net.parameters()).detach()
        signs = torch.tensor([1.0, -1.0], dtype=theta.dtype).view(1, 2, 1)
        return (theta + self.noise * signs * deltas.unsqueeze(1)).reshape(-1, theta.numel())

    def scenario_seeds(self) -> Tensor:
        """``[2N * S]`` int64 seeds: fresh per iteration, shared by the two rows of a +/- pair
        (and by every direction with ``shared_scenarios``)."""
        seeds = torch.randint(
            0,
            2**31 - 1,
            (1 if self.shared_scenarios else self.directions, 1, self.scenarios),
            generator=self.generator,
            dtype=torch.int64,
        )
        return seeds.expand(self.directions, 2, -1).reshape(-1)

    def step(self) -> dict[str, float]:
        """Run one ARS iteration; return its training metrics."""
        n = self.directions
        indices = range(self.iteration * n, (self.iteration + 1) * n)
        deltas = sample_directions(self.seed, indices, self.population.num_params)
        self.population.set_population(self.population_parameters(deltas))
        batch = run_episodes(
            self.env,
            self._population_module,
            max_steps=self.max_steps,
            scenario_seeds=self.scenario_seeds(),
        )
        # Per member: mean over its S scenarios; members are interleaved (+, -) per direction.
        returns = batch.returns.reshape(2 * n, self.scenarios)
        shifted = (
            (batch.returns - self.reward_shift * batch.steps).reshape(2 * n, self.scenarios).mean(1)
        )
        g, info = ars_gradient(shifted[0::2], shifted[1::2], deltas, self.b)
        self.apply_ascent(g)
        if self.normalize_states:
            self.policy.normalizer.update(batch.observations())
            self.policy.normalizer.sync()
        self.iteration += 1
        self.env_steps += batch.frames
        return {
            "train/reward": float(returns.mean()),
            "train/reward_max": float(returns.mean(1).max()),
            "train/sigma_r": info["sigma_r"],
            "train/grad_norm": float(g.norm()),
            "time/env_steps": float(self.env_steps),
        }

    def apply_ascent(self, g: Tensor) -> None:
        """One optimiser step that *increases* the reward along ``g``: ``.grad = -g``, ``step()``."""
        offset = 0
        for p in self.policy.net.parameters():
            k = p.numel()
            p.grad = -g[offset : offset + k].view_as(p).to(p.dtype)
            offset += k
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)

    # ------------------------------------------------------------------ interfaces
    def policy_module(self):
        """The current (central) deterministic policy as a TensorDictModule."""
        return to_module(self.policy)

    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "iteration": self.iteration,
            "env_steps": self.env_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])
