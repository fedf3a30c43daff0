"""Adaptive exploration noise for ARS / Adam-ARS: separable-NES step-size updates of ``nu``.

ARS (:mod:`derbench.algos.ars`) perturbs ``theta`` by ``nu * delta_k`` with a fixed ``nu``.
With ``noise_adapt = "snes"`` the step size is instead adapted once per iteration by the
scale update of separable natural evolution strategies (SNES, Schaul, Glasmachers &
Schmidhuber 2011, "High dimensions and heavy tails for natural evolution strategies", GECCO),
with the one ``sigma`` shared by every coordinate (``nu``), fitness shaping by rank-based
utilities (Wierstra et al. 2014, "Natural Evolution Strategies", JMLR 15, eq. in section 3.1)
and ARS's mirrored (antithetic) samples (Brockhoff et al. 2010, "Mirrored sampling and
sequential selection for evolution strategies", PPSN):

* the ``lambda = 2N`` members are ``theta + nu s_i`` with ``s_{2k} = delta_k``,
  ``s_{2k+1} = -delta_k`` (so ``|s|^2`` is the same for a ``+/-`` pair);
* rank their rewards, best first (rank 1), and give rank ``k`` the utility
  ``u_k = max(0, ln(lambda/2 + 1) - ln k) / sum_j max(0, ln(lambda/2 + 1) - ln j) - 1/lambda``
  (the utilities sum to 0); tied rewards share the mean utility of their ranks, so equal
  rewards carry no signal (all equal: ``G = 0``);
* ``G = sum_i u_i (|s_i|^2 / d - 1)``: SNES's per-coordinate log-sigma gradient
  ``sum_i u_i (s_ij^2 - 1)`` averaged over the ``d`` coordinates;
* ``nu <- clamp(nu * exp(eta / 2 * G), noise_min, noise_max)``, ``eta`` SNES's default
  learning rate for sigma ``(3 + ln d) / (5 sqrt d)`` unless ``noise_lr`` sets it.

``G > 0`` when the better members are those that went farther from ``theta`` (nu grows),
``G < 0`` when the nearer ones did better (nu shrinks). A non-finite reward (or ``G``) keeps
``nu`` and is reported as ``skipped = 1`` (logged ``train/noise_skipped``).

:func:`snes_noise_update` is the pure rule; :class:`~derbench.algos.hooks.NoiseHook` applies it
to the collector's ``noise`` after each iteration and checkpoints it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["snes_default_lr", "snes_noise_gradient", "snes_noise_update", "snes_utilities"]


def snes_default_lr(dim: int) -> float:
    """SNES's learning rate for sigma, ``(3 + ln d) / (5 sqrt d)`` (Schaul et al. 2011)."""
    if dim < 1:
        raise ValueError(f"dim must be >= 1, got {dim}")
    return (3.0 + math.log(dim)) / (5.0 * math.sqrt(dim))


def snes_utilities(n: int, *, dtype: torch.dtype = torch.float64) -> Tensor:
    """``[n]`` rank-based utilities of ranks ``1..n`` (best first), summing to 0 (Wierstra et
    al. 2014): ``max(0, ln(n/2 + 1) - ln k) / sum_j max(0, ln(n/2 + 1) - ln j) - 1/n``."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    ranks = torch.arange(1, n + 1, dtype=dtype, device="cpu")
    raw = (math.log(n / 2 + 1) - ranks.log()).clamp(min=0)
    return raw / raw.sum() - 1.0 / n


def _member_utilities(rewards: Tensor) -> Tensor:
    """Utility of each reward (``[n]``, any order): its rank's, tied rewards sharing the mean
    of their ranks' utilities."""
    n = rewards.numel()
    table = snes_utilities(n)
    if bool((rewards == rewards[0]).all()):
        return torch.zeros(n, dtype=table.dtype, device="cpu")  # no order at all (exactly 0, not a rounded mean)
    order = torch.argsort(rewards, descending=True, stable=True)
    sorted_r = rewards[order]
    util_sorted = table.clone()
    start = 0
    while start < n:  # runs of equal rewards share their mean utility
        stop = start + 1
        while stop < n and sorted_r[stop] == sorted_r[start]:
            stop += 1
        util_sorted[start:stop] = table[start:stop].mean()
        start = stop
    out = torch.empty(n, dtype=table.dtype, device="cpu")
    out[order] = util_sorted
    return out


def snes_noise_gradient(r_plus: Tensor, r_minus: Tensor, deltas: Tensor) -> float:
    """``G = sum_i u_i (|s_i|^2 / d - 1)`` over the ``2N`` mirrored members; NaN when a reward
    is not finite.

    Args:
        r_plus, r_minus: ``[N]`` rewards of ``theta + nu delta_k`` and ``theta - nu delta_k``.
        deltas: ``[N, d]`` the standard-normal directions ``delta_k``.
    """
    if r_plus.shape != r_minus.shape or r_plus.ndim != 1 or deltas.ndim != 2 \
            or deltas.shape[0] != r_plus.shape[0]:
        raise ValueError(
            f"shape mismatch: r_plus {tuple(r_plus.shape)}, r_minus {tuple(r_minus.shape)}, "
            f"deltas {tuple(deltas.shape)}"
        )
    # a few scalars: computed on the CPU, the same bits whichever device rolled them out
    rewards = torch.stack([r_plus, r_minus], 1).reshape(-1).to("cpu", torch.float64)  # +, - per pair
    if not bool(torch.isfinite(rewards).all()):
        return math.nan
    d = deltas.shape[1]
    sq = (deltas.to("cpu", torch.float64) ** 2).sum(1) / d - 1.0  # [N], the same for + and -
    return float(_member_utilities(rewards) @ sq.repeat_interleave(2))


def snes_noise_update(
    noise: float,
    r_plus: Tensor,
    r_minus: Tensor,
    deltas: Tensor,
    *,
    lr: float | None = None,
    noise_min: float,
    noise_max: float,
) -> tuple[float, dict[str, float]]:
    """The next ``nu``: ``clamp(nu * exp(lr / 2 * G), noise_min, noise_max)``.

    ``lr`` ``None`` is :func:`snes_default_lr` of ``d = deltas.shape[1]``. When a reward or
    ``G`` is not finite (or the product overflows), ``nu`` is kept (clamped into the bounds)
    and ``info["skipped"]`` is 1. The result is always finite and in
    ``[noise_min, noise_max]`` (both positive and finite).

    Returns:
        ``(new_noise, {"grad": G, "skipped": 0.0 or 1.0})``.
    """
    if not (0 < noise_min <= noise_max < math.inf):
        raise ValueError(f"need 0 < noise_min <= noise_max < inf, got {noise_min}, {noise_max}")
    eta = snes_default_lr(deltas.shape[1]) if lr is None else float(lr)
    g = snes_noise_gradient(r_plus, r_minus, deltas)
    new = math.nan
    if math.isfinite(g) and math.isfinite(noise) and noise > 0:
        try:
            new = noise * math.exp(eta / 2.0 * g)
        except OverflowError:
            new = math.nan
    skipped = not math.isfinite(new)
    if skipped:
        new = noise if math.isfinite(noise) and noise > 0 else noise_min
    return min(max(new, noise_min), noise_max), {"grad": g, "skipped": float(skipped)}
