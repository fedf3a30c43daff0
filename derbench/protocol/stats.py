"""Aggregate statistics over runs, after Agarwal et al., "Deep Reinforcement Learning at the
Edge of the Statistical Precipice" (NeurIPS 2021), with the formulas of its library rliable
(``rliable/metrics.py``, ``rliable/library.py``):

* :func:`iqm`: the interquartile mean, the 25 % trimmed mean over every run and task
  (``scipy.stats.trim_mean(x, 0.25, axis=None)``, rliable's ``aggregate_iqm``);
* :func:`stratified_bootstrap_ci`: a percentile bootstrap CI where each task's runs are
  resampled with replacement within that task (strata = tasks; rliable's
  ``StratifiedBootstrap``, ``method="percentile"``);
* :func:`probability_of_improvement`: ``P(X > Y)`` per task as the Mann-Whitney U statistic
  over ``m n`` (ties count 1/2), averaged over tasks (rliable's
  ``probability_of_improvement``);
* :func:`performance_profile`: the fraction of runs (over every task) whose score exceeds
  each threshold tau, with bootstrap CIs (rliable's score distributions).

Score matrices are ``[runs, tasks]``. Every bootstrap draws from ``numpy.random.default_rng
(seed)``, so a result is a pure function of its inputs and seed. (rliable is not a
dependency: it pulls arch, statsmodels and seaborn, and its stratified bootstrap draws from
numpy's global RNG whatever ``random_state`` it is given.)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import scipy.stats

__all__ = [
    "iqm",
    "performance_profile",
    "probability_of_improvement",
    "stratified_bootstrap_ci",
    "stratified_resample_indices",
]


def _matrix(scores) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]  # one task
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1 or not np.isfinite(x).all():
        raise ValueError(f"scores must be a finite [runs, tasks] matrix, got shape {x.shape}")
    return x


def iqm(scores) -> float:
    """Interquartile mean over every entry of ``scores`` (``[runs, tasks]`` or a list)."""
    return float(scipy.stats.trim_mean(_matrix(scores), proportiontocut=0.25, axis=None))


def stratified_resample_indices(rng: np.random.Generator, runs: int, tasks: int) -> np.ndarray:
    """``[runs, tasks]`` run indices: each task's column drawn with replacement on its own."""
    return rng.integers(0, runs, size=(runs, tasks))


def stratified_bootstrap_ci(
    scores,
    func: Callable[[np.ndarray], float] = iqm,
    *,
    reps: int = 2000,
    size: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """``[low, high]`` percentile bootstrap CI of ``func(scores)``, runs resampled within each
    task (strata = tasks)."""
    x = _matrix(scores)
    runs, tasks = x.shape
    rng = np.random.default_rng(seed)
    cols = np.arange(tasks)[None, :]
    stats = np.empty(reps)
    for r in range(reps):
        stats[r] = func(x[stratified_resample_indices(rng, runs, tasks), cols])
    alpha = 100.0 * (1.0 - size) / 2.0
    return float(np.percentile(stats, alpha)), float(np.percentile(stats, 100.0 - alpha))


def probability_of_improvement(scores_x, scores_y) -> float:
    """``P(X > Y)`` averaged over tasks (``[runs_x, tasks]``, ``[runs_y, tasks]``)."""
    x, y = _matrix(scores_x), _matrix(scores_y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"X and Y need the same tasks, got {x.shape[1]} and {y.shape[1]}")
    probs = []
    for m in range(x.shape[1]):
        if np.array_equal(x[:, m], y[:, m]):
            probs.append(0.5)
            continue
        u = scipy.stats.mannwhitneyu(x[:, m], y[:, m], alternative="greater").statistic
        probs.append(float(u) / (len(x) * len(y)))
    return float(np.mean(probs))


def performance_profile(
    score_dict: Mapping[str, Sequence],
    taus: Sequence[float],
    *,
    reps: int = 2000,
    size: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, list]]:
    """Per agent, the fraction of its (run, task) scores above each tau (rliable's score
    distribution) and its stratified bootstrap CI: ``{"profile": [...], "ci": [[lo, hi], ...]}``."""
    taus = np.asarray(taus, dtype=np.float64)
    out = {}
    for k, (name, scores) in enumerate(score_dict.items()):
        x = _matrix(scores)
        runs, tasks = x.shape
        profile = (x[None, :, :] > taus[:, None, None]).mean(axis=(1, 2))
        rng = np.random.default_rng([seed, k])
        cols = np.arange(tasks)[None, :]
        boot = np.empty((reps, len(taus)))
        for r in range(reps):
            xb = x[stratified_resample_indices(rng, runs, tasks), cols]
            boot[r] = (xb[None, :, :] > taus[:, None, None]).mean(axis=(1, 2))
        alpha = 100.0 * (1.0 - size) / 2.0
        lo, hi = np.percentile(boot, alpha, axis=0), np.percentile(boot, 100.0 - alpha, axis=0)
        out[name] = {"profile": profile.tolist(), "ci": [[float(a), float(b)] for a, b in zip(lo, hi, strict=True)]}
    return out
