"""The aggregate statistics against hand-computed values and rliable's formulas."""

import numpy as np
import pytest
import scipy.stats

from derbench.protocol.stats import (
    iqm,
    performance_profile,
    probability_of_improvement,
    stratified_bootstrap_ci,
)


def test_iqm_is_the_25_percent_trimmed_mean_over_runs_and_tasks():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5  # the middle half: 3, 4, 5, 6
    x = np.array([[1.0, 100.0], [2.0, -50.0], [3.0, 4.0], [0.5, 7.0]])  # [runs, tasks]
    assert iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25, axis=None))  # rliable's aggregate_iqm
    assert iqm(x) == pytest.approx(np.mean([1.0, 2.0, 3.0, 4.0]))  # sorted 8 values, the middle 4


def test_probability_of_improvement_counts_ties_as_half():
    x, y = np.array([[1.0], [2.0], [3.0]]), np.array([[0.0], [2.0], [5.0]])
    # pairs x > y: (1,0) (2,0) (3,0) (3,2); the tie (2,2) counts 1/2: 4.5 of 9
    assert probability_of_improvement(x, y) == pytest.approx(0.5)
    assert probability_of_improvement(x + 10, y) == 1.0
    assert probability_of_improvement(y, y) == 0.5
    two = probability_of_improvement(np.hstack([x + 10, x]), np.hstack([y, y]))
    assert two == pytest.approx((1.0 + 0.5) / 2)  # averaged over tasks


def test_the_bootstrap_is_seeded_and_stratified_by_task():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10, 3))
    a = stratified_bootstrap_ci(x, seed=7, reps=500)
    assert a == stratified_bootstrap_ci(x, seed=7, reps=500)
    assert a != stratified_bootstrap_ci(x, seed=8, reps=500)
    assert a[0] < iqm(x) < a[1]
    # every task constant over runs: resampling runs within a task changes nothing, so the CI
    # is a point (an unstratified bootstrap over every entry would not be)
    const = np.tile([0.1, 0.5, 0.9], (6, 1))
    assert stratified_bootstrap_ci(const, np.mean, seed=0, reps=200) == pytest.approx((0.5, 0.5))


def test_performance_profile_is_the_score_distribution():
    x = np.array([[0.1, 0.6], [0.3, 0.9]])
    out = performance_profile({"a": x}, [0.0, 0.2, 0.5, 0.95], reps=100)["a"]
    assert out["profile"] == [1.0, 0.75, 0.5, 0.0]  # fraction of (run, task) scores above tau
    for (lo, hi), p in zip(out["ci"], out["profile"], strict=True):
        assert lo <= p <= hi or lo == hi


def test_against_rliable_when_installed():
    rly_metrics = pytest.importorskip("rliable.metrics")
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(7, 4)), rng.normal(0.3, size=(5, 4))
    assert iqm(x) == pytest.approx(rly_metrics.aggregate_iqm(x))
    assert probability_of_improvement(x, y) == pytest.approx(rly_metrics.probability_of_improvement(x, y))
    from rliable import library as rly

    np.random.seed(0)  # rliable's stratified bootstrap draws from numpy's global RNG
    _, ci = rly.get_interval_estimates({"x": x}, lambda s: np.array([rly_metrics.aggregate_iqm(s)]), reps=4000)
    ours = stratified_bootstrap_ci(x, reps=4000)
    assert ours == pytest.approx(tuple(ci["x"][:, 0]), abs=0.05)


def test_matches_values_rliable_computed():
    """rliable 1.2.0 (arch 7.2, pandas 2.3, numpy.random.seed(0)) on this input gave the IQM CI
    [-0.2732, 0.2891] (4000 reps) and the score-distribution profile below with its CIs (2000
    reps); a bootstrap differs by its draws only, so the CIs agree to within their noise."""
    x = np.random.default_rng(1).normal(size=(7, 4))
    lo, hi = stratified_bootstrap_ci(x, reps=4000)
    assert lo == pytest.approx(-0.2732, abs=0.02) and hi == pytest.approx(0.2891, abs=0.02)
    taus = np.linspace(-1, 1, 5)
    out = performance_profile({"x": x}, taus)["x"]
    assert out["profile"] == pytest.approx([0.89285714, 0.78571429, 0.53571429, 0.25, 0.07142857])
    rl_lo, rl_hi = [0.75, 0.642857, 0.357143, 0.107143, 0.0], [1.0, 0.928571, 0.714286, 0.392857, 0.178571]
    for (a, b), c, d in zip(out["ci"], rl_lo, rl_hi, strict=True):
        assert a == pytest.approx(c, abs=0.04) and b == pytest.approx(d, abs=0.04)


def test_aggregate_and_compare_scorecards():
    from derbench.errors import DerbenchError
    from derbench.protocol.aggregate import aggregate, compare

    def card(task, runs):
        return {"task": {"id": task}, "score": {"runs": runs}}

    a = [card("ieee37-oscillation-v1", [0.8, 0.6, 0.7]), card("ieee37-imbalance-v1", [0.2, 0.4, 0.3])]
    b = [card("ieee37-imbalance-v1", [0.1, 0.1, 0.5]), card("ieee37-oscillation-v1", [0.5, 0.5, 0.5])]
    agg = aggregate(a, reps=200)
    assert agg["runs"] == 3 and agg["iqm"] == pytest.approx(iqm([[0.8, 0.2], [0.6, 0.4], [0.7, 0.3]]))
    assert agg["ci"][0] <= agg["iqm"] <= agg["ci"][1]
    out = compare(a, b, reps=100)
    assert out["tasks"] == ["ieee37-oscillation-v1", "ieee37-imbalance-v1"]  # matched by id
    assert out["probability_of_improvement"] == pytest.approx((1.0 + 6 / 9) / 2)
    with pytest.raises(DerbenchError, match="same number of runs"):
        aggregate([a[0], card("ieee37-imbalance-v1", [0.1])])
