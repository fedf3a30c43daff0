"""Evaluation when power flows fail: the failed row keeps its scenario, its metrics cover its
valid seconds, a failed reset costs the failure penalty, and the JSON is strict (no NaN).

Failures are real OpenDSS non-convergence: the row's context is left one iteration at a
tolerance it cannot reach (as in tests/grid/test_opendss_backend.py).
"""

import json

import pytest

from derbench import make_env
from derbench.evaluation import evaluate, format_table
from derbench.rollout import zero_policy

SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20, scenarios="eval")
DSS = dict(backend="opendss")  # the tests that break a row's OpenDSS solver


def _break(env, row):
    sol = env.sim.backend._contexts[row].solution
    sol.MaxIterations, sol.Tolerance = 1, 1e-15


def _strict(result, path):
    result.save(path)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    return json.loads(text)


def test_a_mid_episode_failure_keeps_its_scenario_and_its_valid_seconds(tmp_path):
    env = make_env(feeder="ieee37", task="imbalance", batch_size=(3,), seed=0, record_seconds=True, **DSS, **SHORT)
    calls = []

    def policy(td):  # the power flow of row 1 fails from the third decision (second 60) on
        calls.append(1)
        if len(calls) == 3:
            _break(env, 1)
        return zero_policy(td)

    result = evaluate(policy, env=env, episodes=3)
    bad, good = result.episodes[1], result.episodes[0]
    assert bad["failed"] and bad["failed_at_s"] == 60 and not bad["converged"]
    assert not good["failed"] and good["failed_at_s"] is None
    # Its own scenario (no auto-reset to a new one) and only its own seconds.
    assert {k: bad[k] for k in ("seed", "share", "profile_start")} == {
        k: getattr(env.sampler(1), k) for k in ("seed", "share", "profile_start")}
    t, active = result.rollout.trace["sim_time"][1], result.rollout.trace["active"][1]
    assert int(t[active].max()) == 59 and int(active.sum()) == 60
    assert bad["pre_s"] == 60 and bad["attack_s"] == 0 and good["attack_s"] == 90
    assert bad["vo_attack_max"] is None and bad["vi_pre_max"] is not None
    assert bad["reward"] < -env.cfg.failure_penalty
    data = _strict(result, tmp_path / "r.json")
    assert data["episodes"][1]["failed_at_s"] == 60 and data["summary"]["failed"] == 1
    # The attack-window summary averages the episodes that have one.
    assert result.summary["vo_attack_max"] == (good["vo_attack_max"] + result.episodes[2]["vo_attack_max"]) / 2


def test_a_failed_reset_costs_the_failure_penalty_and_writes_no_nan(tmp_path):
    env = make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=0, record_seconds=True, **DSS, **SHORT)
    _break(env, 0)
    result = evaluate(None, env=env, episodes=2)
    bad = result.episodes[0]
    assert bad["failed"] and bad["failed_at_s"] == -env.cfg.warmup_s
    assert bad["reward"] == -env.cfg.failure_penalty  # not a free 0.0
    assert bad["pre_s"] == 0 and bad["vo_pre_max"] is None and bad["vi_attack_mean"] is None
    assert not result.episodes[1]["failed"]
    data = _strict(result, tmp_path / "r.json")
    assert data["episodes"][0]["vo_pre_max"] is None and data["summary"]["failed"] == 1
    assert "reward" in format_table([("none", result.summary)])


def test_every_row_failing_at_reset_still_gives_strict_json(tmp_path):
    env = make_env(feeder="ieee37", task="imbalance", batch_size=(1,), seed=0, record_seconds=True, **DSS, **SHORT)
    _break(env, 0)
    result = evaluate(None, env=env, episodes=1)
    assert result.summary["vo_pre_max"] is None and result.summary["reward"] == -env.cfg.failure_penalty
    data = _strict(result, tmp_path / "r.json")
    assert data["summary"]["vo_pre_max"] is None
    assert "n/a" in format_table([("none", result.summary)])


def test_evaluation_seed_must_keep_scenario_seeds_in_int64():
    from derbench.errors import DerbenchError
    from derbench.evaluation import evaluate

    with pytest.raises(DerbenchError, match="int64"):
        evaluate(None, episodes=8, seed=2**62)
    with pytest.raises(DerbenchError, match="seed must be >= 0"):
        evaluate(None, episodes=1, seed=-1)
