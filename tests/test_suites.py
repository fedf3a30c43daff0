"""The named generalisation suite (issue 13): each member differs from the in-distribution
evaluation set in the stated way, its scenarios and metrics are deterministic per seed, a
zero policy cuts nothing, and ``derbench evaluate --suite`` (real physics, short episodes)."""

import json

import pytest
import torch

from derbench.cli import main
from derbench.envs.config import EnvConfig
from derbench.errors import DerbenchError
from derbench.rollout import zero_policy
from derbench.suites import (
    MEMBERS,
    OFF_GRID_SHARES,
    Part,
    compare,
    part_scenarios,
    run_suite,
    suite_members,
    summaries,
)

# short episodes: the attack starts at 30 s, the start member's at 15 / 52 s
SHORT = dict(episode_s=60, attack_start_s=30, warmup_s=5)
SOME = ("start", "feeders")  # the members the determinism runs cover (every one: the scenario test)


def _nudge(td):
    """A constant non-zero action: the inverters' switching delays (drawn per seed) matter."""
    obs = td.get("observation")
    return td.set("action", torch.full((*obs.shape[:-1], 3), 0.02, dtype=obs.dtype))


@pytest.fixture(scope="module")
def runs():
    common = dict(feeder="ieee37", task="oscillation", backend="torch", env=SHORT)
    return {
        "none": run_suite(None, seed=3, **common),
        "zero": run_suite(zero_policy, seed=3, **common),
        "nudge": run_suite(_nudge, seed=3, members=SOME, **common),
        "nudge again": run_suite(_nudge, seed=3, members=SOME, **common),
        "nudge seed 4": run_suite(_nudge, seed=4, members=SOME, **common),
    }


@pytest.fixture(scope="module")
def part_envs():
    """Each member's parts with an env of each part's config (training feeder IEEE 37)."""
    members = suite_members("generalisation", feeder="ieee37", task="oscillation", env=SHORT)
    return {m.name: [(part, part_scenarios(part, "oscillation", seed=5)[1]) for part in m.parts]
            for m in members}


def test_each_member_differs_from_the_evaluation_set_in_the_stated_way(part_envs):
    cfg = EnvConfig()
    members = {m.name: m for m in suite_members("generalisation", feeder="ieee37", task="oscillation")}
    assert tuple(members) == MEMBERS and all(m.episodes <= 8 for m in members.values())
    seen = {name: [(part, [env.sampler(5 * part.episodes + k) for k in range(part.episodes)], env)
                   for part, env in parts] for name, parts in part_envs.items()}
    ref_scen, ref_env = part_scenarios(Part("ieee37", 8, {"scenarios": "eval", **SHORT}), "oscillation", seed=5)
    train_starts = set(ref_env.sampler.train_starts.tolist())
    eval_starts = {s.profile_start for s in ref_scen}
    assert eval_starts <= train_starts  # PyCIGAR evaluates on two training windows

    def all_scen(name):
        return [s for _part, scen, _env in seen[name] for s in scen]

    # shares off the training grid, at the evaluation windows
    shares = {s.share for s in all_scen("shares")}
    assert shares == set(OFF_GRID_SHARES) and not shares & set(cfg.train_shares)
    assert {s.profile_start for s in all_scen("shares")} == eval_starts
    # windows no training draw uses
    assert not {s.profile_start for s in all_scen("windows")} & train_starts
    assert {s.share for s in all_scen("windows")} == set(cfg.eval_shares)
    # load and PV scaling outside the training ranges
    for s in all_scen("scaling"):
        assert not cfg.load_scale[0] <= s.load_scale <= cfg.load_scale[1]
        assert not cfg.pv_scale[0] <= s.pv_scale <= cfg.pv_scale[1]
    assert {(s.load_scale, s.pv_scale) for s in all_scen("scaling")} == {(0.8, 1.2), (1.2, 0.8)}
    # every other member at nominal scaling; re-arming only in 'rearm'
    for name in MEMBERS:
        envs = [env for _p, _s, env in seen[name]]
        assert all(env.cfg.rearm == (name == "rearm") for env in envs)
        if name != "scaling":
            assert {(s.load_scale, s.pv_scale) for s in all_scen(name)} == {(1.0, 1.0)}
    assert {env.cfg.attack_start_s for _p, _s, env in seen["start"]} == {15, 52}  # 0.5 / 1.75 x 30 s
    assert all(env.cfg.attack_start_s == 30 for n in MEMBERS if n != "start" for _p, _s, env in seen[n])
    starts = {m.description for m in members.values() if m.name == "start"}
    assert starts == {"attack start 100 / 350 s (training: 200 s)"}  # the default 700 s episode
    # the other feeders, each on its own default regulator, the 9-dim observation
    feeders = [(env.feeder.name, env.feeder.manifest.regulator) for _p, _s, env in seen["feeders"]]
    assert feeders == [("ieee13", "fixed"), ("ieee123", "fixed")]
    assert all(env.observation_spec["observation"].shape[-1] == 9 for _p, _s, env in seen["feeders"])
    # the training config's regulator applies on the training feeder, never on the others
    env_members = suite_members("generalisation", feeder="ieee37", task="imbalance", env={"regulator": "fixed"})
    parts = {m.name: m.parts for m in env_members}
    assert parts["shares"][0].overrides["regulator"] == "fixed"
    assert all("regulator" not in p.overrides for p in parts["feeders"])
    assert [p.feeder for p in suite_members("generalisation", feeder="ieee13", task="imbalance")[-1].parts] == [
        "ieee37", "ieee123"]


def test_the_suite_scenarios_are_deterministic_per_seed(part_envs):
    for parts in part_envs.values():
        for part, env in parts:
            a, _ = part_scenarios(part, "oscillation", seed=3)  # a fresh env
            b = [env.sampler(3 * part.episodes + k) for k in range(part.episodes)]
            c = [env.sampler(4 * part.episodes + k) for k in range(part.episodes)]
            assert a == b
            # another seed: the same fixed scenarios, other in-episode randomness (the delays)
            strip = [{**s.__dict__, "seed": None} for s in a]
            assert strip == [{**s.__dict__, "seed": None} for s in c]
            assert {s.seed for s in a}.isdisjoint({s.seed for s in c})


@pytest.mark.slow  # ~25 s of suite episodes; the suites' scenarios: the tests above
def test_the_suite_metrics_are_deterministic_and_a_zero_policy_cuts_nothing(runs):
    assert summaries(runs["nudge"]) == summaries(runs["nudge again"])
    assert summaries(runs["nudge"]) != summaries(runs["nudge seed 4"])  # its delays differ
    assert tuple(runs["nudge"]["members"]) == SOME
    for run in (runs["none"], runs["zero"]):
        assert tuple(run["members"]) == MEMBERS
        assert all(m["summary"]["converged"] and m["episodes"] == 8 for m in run["members"].values())
    zero = compare(summaries(runs["zero"]), summaries(runs["none"]), "oscillation")
    assert zero["score_pct"] == 0.0 and all(m["cut_pct"] == 0.0 for m in zero["members"].values())
    # the attack made oscillations on every member (the cut has a denominator)
    assert all(m["none"] > 0.02 for m in zero["members"].values())
    nudge = compare(summaries(runs["nudge"]), summaries(runs["none"]), "oscillation")
    assert all(m["cut_pct"] != 0.0 for m in nudge["members"].values())
    with pytest.raises(DerbenchError, match="unknown generalisation suite members"):
        run_suite(None, members=["bogus"])


def test_unknown_suites_and_tasks_are_clear_errors():
    with pytest.raises(DerbenchError, match="known suites: generalisation"):
        suite_members("nope", feeder="ieee37", task="oscillation")
    with pytest.raises(DerbenchError, match="attack task"):
        suite_members("generalisation", feeder="ieee37", task="none")


@pytest.mark.parametrize(
    "args, match",
    [
        (["--suite", "bogus"], "unknown suite 'bogus'; known suites: generalisation"),
        (["--suite", "generalisation", "--task", "none"], "needs an attack task"),
        (["--suite", "generalisation", "--attack", "0.3"], "drop --attack"),
        (["--suite", "generalisation", "--episodes", "4", "--scenarios", "heldout"],
         "drop --scenarios, --episodes"),
        (["--suite", "generalisation", "--policy", "/no/such/run"], "does not exist"),
    ],
)
def test_evaluate_suite_bad_input_is_one_clear_line(args, match, capsys):
    assert main(["evaluate", *args]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err


def test_evaluate_suite_prints_each_member_and_writes_strict_json(tmp_path, capsys, monkeypatch):
    """The command end to end on short episodes (``derbench.suites.run_suite`` with SHORT)."""
    import derbench.cli.suite as cli_suite

    real = cli_suite.run_suite
    monkeypatch.setattr(cli_suite, "run_suite", lambda *a, env, **kw: real(*a, env={**env, **SHORT}, **kw))
    out = tmp_path / "suite.json"
    assert main(["evaluate", "--suite", "generalisation", "--task", "oscillation", "--backend", "torch",
                 "--seed", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for name in MEMBERS:
        assert f"== {name}:" in text
    assert "generalisation suite score (mean vo_attack_mean cut over 6 members): 0.0 %" in text

    def refuse(name):
        raise AssertionError(f"the suite JSON holds {name}")

    data = json.loads(out.read_text(), parse_constant=refuse)
    assert data["suite"] == "generalisation" and data["score_pct"] == 0.0 and data["seed"] == 2
    assert set(data["members"]) == set(MEMBERS)
    assert data["members"]["feeders"]["policy_summary"]["episodes"] == 8
