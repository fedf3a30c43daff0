"""The primary score of a task and its secondary KPIs, from per-episode values
(:func:`derbench.protocol.runner.episode_values`) of a policy and of no defence on the same
split.

Primary score (docs/protocol.md, "The score"), a ratio of sums over the split's episodes:

    S = max(-1, 1 - sum_e Q_e(policy) / sum_e Q_e(no defence))

with ``Q_e`` the integral over the scoring window (:mod:`derbench.protocol.window`) of the
task's per-second quantity: oscillation, the feeder's worst VO ``vo_worst``; imbalance, the
worst VI above the 1 % target, ``max(vi_worst - 0.01, 0)``. S = 0 is no defence, 1 nothing
left above the limit, and negative worse than no defence (floored at -1). A ratio of sums
weighs every episode by how much there was to defend, so the attack-free episodes (where
no defence's Q is small) cannot dominate it, while anything a policy adds there still
counts. A policy episode whose power flow failed makes the score -1 (a collapse is worse
than any voltage the other episodes show; its ``failed`` count says why).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from derbench.errors import DerbenchError

__all__ = ["FLOOR", "episode_bootstrap_ci", "kpis", "primary_score", "score_from_values"]

FLOOR = -1.0


def primary_score(policy_q: Sequence[float], none_q: Sequence[float]) -> float:
    """``max(-1, 1 - sum(policy_q) / sum(none_q))`` (see the module docstring)."""
    p, n = np.asarray(policy_q, dtype=np.float64), np.asarray(none_q, dtype=np.float64)
    if p.shape != n.shape or p.ndim != 1 or len(p) == 0:
        raise DerbenchError(f"need equal, non-empty episode lists, got {p.shape} and {n.shape}")
    if not (np.isfinite(p).all() and np.isfinite(n).all()) or (p < 0).any() or (n < 0).any():
        raise DerbenchError("episode quantities must be finite and >= 0")
    total = float(n.sum())
    if total <= 0.0:
        raise DerbenchError("no defence's quantity is 0 on these episodes: the score is undefined")
    return max(FLOOR, 1.0 - float(p.sum()) / total)


def score_from_values(policy: Sequence[dict], none: Sequence[dict]) -> dict:
    """The score of one run: ``{"score", "failed", "per_episode"}`` from the per-episode
    values of the policy and of no defence (same entries, same order)."""
    if [e["id"] for e in policy] != [e["id"] for e in none]:
        raise DerbenchError("the policy's and no defence's episodes differ")
    bad = [e["id"] for e in none if not e["converged"]]
    if bad:
        raise DerbenchError(f"no defence's power flow failed on {', '.join(bad)}: this split does not "
                            "hold on this engine")
    failed = sum(not e["converged"] for e in policy)
    pq, nq = [e["quantity"] for e in policy], [e["quantity"] for e in none]
    value = FLOOR if failed else primary_score(pq, nq)
    per = [{"id": p["id"], "group": p["group"], "policy": p["quantity"], "none": n["quantity"],
            "converged": p["converged"]} for p, n in zip(policy, none, strict=True)]
    return {"score": value, "failed": failed, "per_episode": per}


def episode_bootstrap_ci(policy_q, none_q, *, reps: int = 2000, seed: int = 0, size: float = 0.95):
    """A percentile bootstrap CI of the primary score over the episodes (resampled with
    replacement, both quantities together): the uncertainty from the split's finite size."""
    p, n = np.asarray(policy_q, dtype=np.float64), np.asarray(none_q, dtype=np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(p), size=(reps, len(p)))
    ns = n[idx].sum(-1)
    ratio = np.where(ns > 0, p[idx].sum(-1) / np.where(ns > 0, ns, 1.0), np.nan)
    s = np.maximum(FLOOR, 1.0 - ratio)
    s = s[np.isfinite(s)]
    alpha = (1.0 - size) / 2.0
    return [float(np.percentile(s, 100 * alpha)), float(np.percentile(s, 100 * (1 - alpha)))]


def _mean(vals) -> float | None:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def kpis(values: Sequence[dict], none: Sequence[dict] | None = None) -> dict:
    """The secondary KPIs of one run's per-episode values (``none``: no defence's on the same
    episodes, for the differences on the attack-free ones)."""
    attacked = [e for e in values if e["attack"] != "none"]
    free = [e for e in values if e["attack"] == "none"]
    out = {
        "vo_attack_mean": _mean(e["vo_attack_mean"] for e in attacked),
        "vo_attack_max": _mean(e["vo_attack_max"] for e in attacked),
        "vi_attack_mean": _mean(e["vi_attack_mean"] for e in attacked),
        "vi_attack_max": _mean(e["vi_attack_max"] for e in attacked),
        "safety_node_s": int(sum(e["safety_node_s"] for e in values)),
        "curtailed_kwh": float(sum(e["curtailed_kwh"] for e in values)),
        "attack_free_episodes": len(free),
        "attack_free_mean_abs_offset": _mean(e["mean_abs_offset"] for e in free),
        "attack_free_curtailed_kwh": float(sum(e["curtailed_kwh"] for e in free)),
        "failed": int(sum(not e["converged"] for e in values)),
    }
    if none is not None:
        free_none = [e for e in none if e["attack"] == "none"]
        out["attack_free_extra_curtailed_kwh"] = out["attack_free_curtailed_kwh"] - float(
            sum(e["curtailed_kwh"] for e in free_none))
        out["safety_node_s_vs_none"] = out["safety_node_s"] - int(sum(e["safety_node_s"] for e in none))
    return out
