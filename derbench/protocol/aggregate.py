"""Scorecards of one agent over several tasks -> one aggregate (IQM and its 95 % stratified
bootstrap CI over runs, strata = tasks), and two agents compared (probability of improvement,
performance profiles); :mod:`derbench.protocol.stats` computes, this module only gathers.

    from derbench.protocol.aggregate import aggregate, compare
    aggregate(["osc.json", "imb.json"])           # paths or loaded scorecards
    compare(["a_osc.json", "a_imb.json"], ["b_osc.json", "b_imb.json"])
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from derbench.errors import DerbenchError
from derbench.protocol.scorecard import load_scorecard
from derbench.protocol.stats import (
    iqm,
    performance_profile,
    probability_of_improvement,
    stratified_bootstrap_ci,
)

__all__ = ["aggregate", "compare", "score_matrix"]


def _cards(cards: Sequence[dict | str | os.PathLike]) -> list[dict]:
    return [c if isinstance(c, dict) else load_scorecard(c) for c in cards]


def score_matrix(cards: Sequence[dict | str | os.PathLike]) -> tuple[np.ndarray, list[str]]:
    """``([runs, tasks] scores, task ids)`` of one agent's scorecards, one per task, each with
    the same number of runs."""
    cards = _cards(cards)
    ids = [c["task"]["id"] for c in cards]
    if not cards or len(set(ids)) != len(ids):
        raise DerbenchError(f"need one scorecard per task, got tasks {ids}")
    runs = {len(c["score"]["runs"]) for c in cards}
    if len(runs) != 1:
        raise DerbenchError(f"every task needs the same number of runs, got {sorted(runs)}")
    return np.array([c["score"]["runs"] for c in cards], dtype=np.float64).T, ids


def aggregate(cards, *, reps: int = 2000, seed: int = 0) -> dict:
    """``{"tasks", "runs", "iqm", "ci"}`` over every (run, task) score of one agent."""
    x, ids = score_matrix(cards)
    ci = list(stratified_bootstrap_ci(x, iqm, reps=reps, seed=seed)) if x.shape[0] > 1 else None
    return {"tasks": ids, "runs": int(x.shape[0]), "iqm": iqm(x), "ci": ci}


def compare(cards_x, cards_y, *, taus: Sequence[float] | None = None, reps: int = 2000, seed: int = 0) -> dict:
    """``P(X > Y)`` averaged over the tasks both agents were scored on, and both agents'
    performance profiles at ``taus`` (default -1, -0.9, ..., 1)."""
    x, ids_x = score_matrix(cards_x)
    y, ids_y = score_matrix(cards_y)
    common = [t for t in ids_x if t in ids_y]
    if not common:
        raise DerbenchError(f"no task in common: {ids_x} and {ids_y}")
    x, y = x[:, [ids_x.index(t) for t in common]], y[:, [ids_y.index(t) for t in common]]
    taus = np.round(np.linspace(-1, 1, 21), 10) if taus is None else np.asarray(taus)
    return {"tasks": common, "probability_of_improvement": probability_of_improvement(x, y),
            "taus": [float(t) for t in taus],
            "profiles": performance_profile({"x": x, "y": y}, taus, reps=reps, seed=seed)}
