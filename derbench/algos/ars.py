"""Augmented Random Search (Mania et al. 2018) and Adam-ARS (the paper's Algorithm 2): the update.

One iteration ``j``:

1. draw ``N`` directions ``delta_k`` (i.i.d. standard normal, one seeded
   :class:`torch.Generator` per direction, addressed by ``(seed, j * N + k)``);
2. evaluate the ``2N`` policies ``theta +- nu * delta_k`` as *one* batched environment of
   ``2N * S`` rows; the ``+`` and ``-`` policy of a direction see the same ``S`` scenarios
   (common random numbers). Steps 1-2 are the trainer's data source,
   :class:`~derbench.algos.population.PopulationCollector`;
3. keep the top ``b`` directions by ``max(r+, r-)`` and form
   ``g = 1 / (b * sigma_R) * sum_k (r+_k - r-_k) delta_k``, ``sigma_R`` the std of the ``2b``
   rewards used (:func:`ars_gradient`);
4. ascend: :class:`ARSLoss` is the surrogate ``-g . theta`` (``g`` held constant), whose
   gradient is exactly ``-g``; a minimising ``torch.optim.SGD`` (lr ``alpha``) then does
   ARS's ``theta += alpha * g`` and ``torch.optim.Adam`` (lr ``alpha``) is Adam-ARS, next to
   :class:`torchrl.objectives.ClipPPOLoss` in the same :class:`torchrl.trainers.Trainer`;
5. ARS-V2: fold every state of the ``2N`` training rollouts into the running normaliser
   (:class:`~derbench.algos.hooks.NormalizerHook`), which applies the new statistics from
   iteration ``j + 1`` on (the update of step 4 does not read them).

The paper writes ``g_j`` with the factor ``alpha`` and then calls ``ADAM(theta, g_j, alpha)``.
Adam's step is invariant to the scale of its gradient (up to ``eps``), so feeding ``g`` without
``alpha`` and using ``alpha`` as Adam's step size is the same update.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torch.nn.utils import parameters_to_vector
from torchrl.objectives import LossModule

from derbench.algos.policies import DeterministicPolicy

__all__ = ["ARSLoss", "ars_gradient", "direction_seed", "sample_directions", "top_directions"]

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
    out = torch.empty(len(indices), dim, dtype=dtype, device="cpu")
    gen = torch.Generator()  # a CPU generator: the same directions whichever device trains
    for row, index in enumerate(indices):
        gen.manual_seed(direction_seed(seed, int(index)))
        out[row] = torch.randn(dim, generator=gen, dtype=dtype, device="cpu")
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


class ARSLoss(LossModule):
    """ARS's update as a TorchRL objective: ``loss_ars = -(g . theta)`` with ``g`` a constant.

    Reads a :class:`~derbench.algos.population.PopulationCollector` batch (``r_plus``,
    ``r_minus``, ``deltas``); ``loss_ars.backward()`` leaves ``.grad = -g`` on the policy's
    parameters bit for bit, so any minimising optimiser ascends the reward along ``g``.
    Also returns ``sigma_r`` and ``g_norm`` (``|g|``) for logging.

    Args:
        policy: the central policy ``theta`` (its ``net`` parameters are optimised).
        top_directions: ``b``, the directions used in ``g``.
    """

    def __init__(self, policy: DeterministicPolicy, *, top_directions: int) -> None:
        super().__init__()
        self.policy = policy
        self.top_directions = int(top_directions)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        g, info = ars_gradient(
            tensordict["r_plus"], tensordict["r_minus"], tensordict["deltas"], self.top_directions
        )
        theta = parameters_to_vector(self.policy.net.parameters())
        return TensorDict(
            {
                "loss_ars": -(g.to(theta.dtype) * theta).sum(),
                "sigma_r": torch.tensor(info["sigma_r"], device=theta.device),
                "g_norm": g.norm().detach(),
            },
            batch_size=[],
        )
