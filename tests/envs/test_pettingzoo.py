"""The PettingZoo face of the deployed mode: PettingZoo's API test, and the agents' view
against FeederEnv(deploy="local") itself."""

import importlib
import sys
import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("pettingzoo")  # the marl extra (in dev)
from pettingzoo.test import parallel_api_test  # noqa: E402

from derbench import make_env  # noqa: E402
from derbench.envs.pettingzoo import parallel_env  # noqa: E402

SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20, backend="torch")  # 5 decisions


def test_parallel_api_test_passes_without_a_warning():
    env = parallel_env(feeder="ieee13", task="oscillation", **SHORT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo's test reports its findings as warnings
        parallel_api_test(env, num_cycles=50)
    assert env.agents == []  # the episode ran to its end inside the test
    assert len(env.possible_agents) == 15 and env.possible_agents[:2] == ["inv_671", "inv_634a"]


def test_each_agent_sees_its_local_observation_and_sets_its_own_offsets():
    env = parallel_env(feeder="ieee13", task="imbalance", **SHORT)
    ref = make_env(feeder="ieee13", task="imbalance", deploy="local", **SHORT)
    obs, infos = env.reset(seed=3)
    ref.set_seed(3)
    td = ref.reset()
    n = len(env.possible_agents)
    want = td["observation"].numpy()
    assert set(obs) == set(env.possible_agents) == set(infos)
    for k, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[agent], want[k])
        assert env.observation_space(agent).contains(obs[agent])
    rng = np.random.default_rng(0)
    unit = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    for _ in range(2):
        obs, rew, term, trunc, infos = env.step(dict(zip(env.possible_agents, unit, strict=True)))
        td = ref.step(td.set("action", torch.as_tensor(unit) * 0.1))["next"]
        got = np.stack([obs[a] for a in env.possible_agents])
        np.testing.assert_allclose(got, td["observation"].numpy(), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(got[:, 3:6], unit * 0.1, rtol=1e-6)  # agent k's own offsets
        assert len(set(rew.values())) == 1  # cooperative: the feeder's reward for every agent
        assert rew["inv_671"] == pytest.approx(td["reward"].item(), rel=1e-6)
        assert not any(term.values()) and not any(trunc.values())
        assert infos["inv_671"]["cost"] == pytest.approx(td["cost"].item())
        td = td.exclude("reward")
    np.testing.assert_array_equal(env.state(), got)


def test_actions_outside_the_box_warn_once_and_bad_calls_are_clear():
    env = parallel_env(feeder="ieee13", task="oscillation", **SHORT)
    env.reset(seed=0)
    big = dict.fromkeys(env.possible_agents, np.array([3.0, 0.0, -0.5], dtype=np.float32))
    with pytest.warns(UserWarning, match=r"outside the action space \[-1, 1\]\^3 are clipped") as rec:
        obs, *_ = env.step(big)
        env.step(big)
    assert len(rec) == 1
    np.testing.assert_allclose(obs["inv_671"][3:6], [0.1, 0.0, -0.05], rtol=1e-6)
    with pytest.raises(ValueError, match="no action for 1 live agents, e.g. 'inv_671'"):
        env.step({a: np.zeros(3) for a in env.possible_agents[1:]})
    with pytest.raises(KeyError, match="unknown agent 'inv_9'"):
        env.action_space("inv_9")
    with pytest.raises(ValueError, match="deployed mode"):
        parallel_env(feeder="ieee13", deploy="central")
    for _ in range(3):  # to the episode's end (5 decisions)
        env.step(dict.fromkeys(env.agents, np.zeros(3, dtype=np.float32)))
    assert env.agents == []
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({})


def test_without_pettingzoo_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pettingzoo", None)  # an import of it now fails
    monkeypatch.delitem(sys.modules, "derbench.envs.pettingzoo")
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'derbench\[marl\]'"):
        importlib.import_module("derbench.envs.pettingzoo")
    monkeypatch.undo()
    importlib.import_module("derbench.envs.pettingzoo")

