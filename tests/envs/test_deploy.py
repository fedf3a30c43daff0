"""The deployed mode (deploy="local"): one policy copy per inverter on its nearest three-phase
node's measurements, against the feeder graph and the central env's physics."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import check_env_specs

from derbench import make_env
from derbench.algos.config import paper_config
from derbench.algos.run import feeder_env_factory, make_trainer
from derbench.errors import DerbenchError
from derbench.evaluation import evaluate
from derbench.grid.feeder import Feeder, FeederError, load_feeder
from derbench.grid.manifest import load_manifest
from derbench.grid.topology import nearest_nodes

SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20)

# IEEE 37 (the PyCIGAR variant) is three-phase everywhere: checked by hand on the feeder's
# one-line diagram, every load bus is a three-phase bus, so each inverter's node is its own bus.
IEEE37_NODES = {
    "s701a": "701", "s701b": "701", "s701c": "701", "s712c": "712", "s713c": "713",
    "s714a": "714", "s714b": "714", "s718a": "718", "s720c": "720", "s722b": "722",
    "s722c": "722", "s724b": "724", "s725b": "725", "s727c": "727", "s728": "728",
    "s729a": "729", "s730c": "730", "s731b": "731", "s732c": "732", "s733a": "733",
    "s734c": "734", "s735c": "735", "s736b": "736", "s737a": "737", "s738a": "738",
    "s740c": "740", "s741c": "741", "s742a": "742", "s742b": "742", "s744a": "744",
}
# IEEE 13, checked by hand: 611 (phase c) and 652 (phase a) hang off 684 (phases a, c only),
# whose three-phase neighbour is 671; 646 -> 645 (phases b, c) -> 632.
IEEE13_NODES = {
    "671": "671", "634a": "634", "634b": "634", "634c": "634", "645": "632", "646": "632",
    "692": "692", "675a": "675", "675b": "675", "675c": "675", "611": "671", "652": "671",
    "670a": "670", "670b": "670", "670c": "670",
}


@pytest.mark.parametrize("name, expected", [("ieee37", IEEE37_NODES), ("ieee13", IEEE13_NODES)])
def test_nearest_three_phase_node_against_a_hand_checked_list(name, expected):
    f = load_feeder(name)
    assert dict(zip(f.manifest.loads, f.inverter_node, strict=True)) == expected
    assert [i.node for i in f.manifest.inverters] == f.inverter_node  # the manifest names them


def test_ieee123_laterals_map_to_where_they_leave_the_trunk():
    f = load_feeder("ieee123")
    node = dict(zip(f.manifest.loads, f.inverter_node, strict=True))
    # 31 (phase c) <- 26 (phases a, c) <- 25; 34 (phase c) <- 13; 2 (phase b) <- 1
    assert (node["s31c"], node["s34c"], node["s2b"]) == ("25", "13", "1")
    assert set(f.inverter_node) <= set(f.imbalance_buses)


def test_nearest_nodes_breaks_ties_towards_the_substation():
    edges = [("s", "a"), ("a", "x"), ("x", "b")]  # x is one branch from a and from b
    assert nearest_nodes(edges, ["b", "a"], ["x", "a"], root="s") == ["a", "a"]
    with pytest.raises(ValueError, match="not connected"):
        nearest_nodes(edges, ["a"], ["island"], root="s")


def test_a_manifest_naming_a_wrong_node_fails_clearly():
    m = load_manifest("ieee13")
    bad = dataclasses.replace(m, inverters=(dataclasses.replace(m.inverters[4], node="671"), *m.inverters[5:]))
    with pytest.raises(FeederError, match="graph gives '632'"):
        Feeder(bad)


@pytest.mark.parametrize("batch_size", [(), (3,)])
def test_check_env_specs_in_the_deployed_mode(batch_size):
    env = make_env("ieee13", "imbalance", batch_size=batch_size, seed=0, backend="torch", deploy="local", **SHORT)
    check_env_specs(env)
    n = env.feeder.n_inverters
    assert env.observation_spec["observation"].shape == (*batch_size, n, 9)
    assert env.action_spec.shape == (*batch_size, n, 3)
    assert env.reward_spec.shape == (*batch_size, 1)


def _trace(result):
    keys = ("vo_worst", "vi_worst", "v", "p_def", "q_def", "offsets")
    return {k: result.rollout.trace[k] for k in keys}


def test_a_zero_deployed_policy_is_no_defence():
    """OpenDSS: the deployed env with every inverter at offset 0 is the undefended feeder."""
    common = dict(feeder="ieee37", task="oscillation", episodes=2, seed=3, **SHORT)
    central, local = evaluate(None, **common), evaluate(None, deploy="local", **common)
    assert local.config["deploy"] == "local"
    for k, v in _trace(central).items():
        assert torch.equal(v, _trace(local)[k]), k
    assert [e["reward"] for e in local.episodes] == [e["reward"] for e in central.episodes]


class Broadcast(torch.nn.Module):
    """The same per-phase offsets for every inverter, from the central observation's seed."""

    def __init__(self, actions):
        super().__init__()
        self.actions, self.k = actions, 0

    def __call__(self, td):
        a = self.actions[self.k]
        self.k += 1
        obs = td["observation"]
        return td.set("action", a.view(obs.shape[0], *([1] * (obs.dim() - 2)), 3).expand(*obs.shape[:-1], 3))


@pytest.mark.parametrize("task", ["oscillation", "imbalance"])
def test_deployed_inverters_acting_alike_are_the_central_agent(task):
    g = torch.Generator().manual_seed(0)
    acts = torch.rand(5, 2, 3, generator=g) * 0.2 - 0.1
    common = dict(feeder="ieee37", task=task, episodes=2, seed=1, backend="torch", **SHORT)
    central = evaluate(Broadcast(acts), **common)
    local = evaluate(Broadcast(acts), deploy="local", **common)
    for k in ("vo_worst", "vi_worst", "v", "p_def", "q_def"):  # the physics, bit for bit
        assert torch.equal(_trace(central)[k], _trace(local)[k]), k
    assert torch.allclose(_trace(central)["offsets"], _trace(local)["offsets"], atol=1e-15)
    for c, d in zip(central.episodes, local.episodes, strict=True):
        assert d["reward"] == pytest.approx(c["reward"], rel=1e-12)


def test_each_inverter_observes_its_own_node():
    env = make_env("ieee13", "imbalance", batch_size=(2,), seed=0, backend="torch", deploy="local",
                   record_seconds=True, **SHORT)
    td = env.reset(TensorDict({"scenario_seed": torch.tensor([5, 6])}, batch_size=[2]))
    n = env.feeder.n_inverters
    g = torch.Generator().manual_seed(2)
    act = torch.rand(2, n, 3, generator=g) * 0.2 - 0.1
    out = env.step(td.set("action", act))["next"]
    obs = out["observation"]  # [2, N, 9]
    v_last = out["seconds", "v"][:, -1]  # [2, channels], the step's last second
    lay = env.sim.layout
    for k, bus in enumerate(env.feeder.inverter_node):
        rows = lay.imbalance_index[lay.imbalance_buses.index(bus)]
        v = v_last[:, rows]
        assert torch.allclose(obs[:, k, 6:], ((v - 1) * 20).float(), atol=1e-5)
        mean = v.mean(-1, keepdim=True)
        vi = ((v - mean).abs().amax(-1) / mean.squeeze(-1))
        assert torch.allclose(obs[:, k, 1], (vi / 0.1).float(), atol=1e-5)
        assert torch.equal(obs[:, k, 3:6], act[:, k])  # its own offsets in force
    same = [k for k, b in enumerate(env.feeder.inverter_node) if b == env.feeder.inverter_node[4]]
    assert len(same) == 2 and torch.equal(obs[:, same[0], 0], obs[:, same[1], 0])  # 645, 646: one node VO
    assert bool((obs[:, :, 0] > 0).any()) and torch.isfinite(obs).all()


def test_adam_ars_trains_a_shared_policy_on_local_observations():
    cfg = paper_config("adam-ars", "oscillation", directions=2, top_directions=1, backend="torch",
                       env={"episode_s": 60, "deploy": "local", "warmup_s": 20})
    algo = make_trainer(cfg, feeder_env_factory(cfg))
    n = algo.env.feeder.n_inverters
    assert algo.env.observation_spec["observation"].shape[-2:] == (n, 9)
    assert algo.policy.net[0].weight.shape == (3, 9)  # one copy per inverter, shared parameters
    metrics = algo.step()
    assert metrics["train/reward"] < 0 and metrics["time/env_steps"] == 4 * 2
    assert algo.policy.normalizer.count.item() == 4 * 2 * n  # every inverter's states


def test_ppo_refuses_the_deployed_mode():
    with pytest.raises(DerbenchError, match="ARS / Adam-ARS"):
        paper_config("ppo", "oscillation", env={"deploy": "local"})
