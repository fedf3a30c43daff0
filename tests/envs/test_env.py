"""The TorchRL and Gymnasium contracts of FeederEnv."""

import warnings

import gymnasium
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs import check_env_specs

import derbench
from derbench import make_env

SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20)  # shorter episodes where length is not the point


def actions(steps, batch=(), seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(steps, *batch, 3, generator=g) * 0.2 - 0.1)


def run(env, seeds, acts):
    td = env.reset(TensorDict({"scenario_seed": seeds}, batch_size=env.batch_size))
    out = [td["observation"].clone()]
    rewards = []
    for a in acts:
        td = env.step(td.set("action", a))["next"]
        out.append(td["observation"].clone())
        rewards.append(td["reward"].clone())
    return torch.stack(out), torch.stack(rewards)


@pytest.mark.parametrize("batch_size", [(), (1,), (4,)])
def test_check_env_specs(batch_size):
    env = make_env(feeder="ieee37", task="imbalance", batch_size=batch_size, seed=0, **SHORT)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (*batch_size, 9)
    assert env.action_spec.shape == (*batch_size, 3)
    assert float(env.action_spec.space.high.max()) == pytest.approx(0.1)


@pytest.mark.parametrize("batch_size", [(), (3,)])
def test_check_env_specs_with_the_per_second_record(batch_size):
    env = make_env(feeder="ieee37", task="imbalance", batch_size=batch_size, seed=0, record_seconds=True, **SHORT)
    check_env_specs(env)
    spec = env.observation_spec["seconds"]
    assert spec.shape == (*batch_size, env.cfg.step_s)
    assert spec["inv_p"].shape == (*batch_size, env.cfg.step_s, 2, env.feeder.n_inverters)
    # the 150 s episode: four full steps and one of 30 s; a reset simulates no controlled second
    td = env.rollout(5)
    solved = td["next", "seconds", "solved"].reshape(-1, 5 * env.cfg.step_s)
    assert bool(solved.all()) and not bool(td["seconds", "solved"][..., 0, :].any())
    t = td["next", "seconds", "sim_time"].reshape(-1, 5 * env.cfg.step_s)
    assert torch.equal(t, torch.arange(150).expand_as(t))
    assert "seconds" not in make_env(feeder="ieee37", task="imbalance", **SHORT).observation_spec.keys()


@pytest.mark.filterwarnings("ignore:.*Box observation space .* infinity:UserWarning")
def test_gymnasium_registration_passes_the_env_checker():
    env = gymnasium.make("derbench/IEEE37-Oscillation-v0", **SHORT)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (9,) and "vo_worst" in info
    assert "derbench/IEEE123-Imbalance-v0" in gymnasium.registry


def test_an_episode_is_700_s_in_30_s_decisions():
    env = make_env(feeder="ieee37", task="oscillation", batch_size=(2,), seed=0)
    td = env.rollout(100, break_when_any_done=True)
    assert td.shape == (2, 24)  # ceil(700 / 30)
    assert td["next", "info", "sim_time"][:, -1].tolist() == [700, 700]
    assert td["next", "truncated"][:, -1].all() and not td["next", "terminated"].any()
    assert td["next", "info", "attack_active"][:, 7].all() and not td["next", "info", "attack_active"][:, 5].any()


def test_same_seed_same_rollout_other_seed_other_scenario():
    a = make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=7, **SHORT)
    b = make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=7, **SHORT)
    c = make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=8, **SHORT)
    acts = actions(3, (2,))
    ta, tb = a.rollout(3, lambda td: td.set("action", acts[0])), b.rollout(3, lambda td: td.set("action", acts[0]))
    assert torch.equal(ta["next", "observation"], tb["next", "observation"])
    assert torch.equal(ta["next", "reward"], tb["next", "reward"])
    c.reset()
    assert c.sim.scenarios != a.sim.scenarios


def test_batched_env_equals_unbatched_runs_with_the_same_scenario_seeds():
    seeds = torch.tensor([11, 12, 13, 14])
    acts = actions(4, (4,))  # non-zero offsets: exercises the per-inverter switching delays
    batched = make_env(feeder="ieee37", task="imbalance", batch_size=(4,), seed=0, **SHORT)
    obs_b, rew_b = run(batched, seeds, acts)
    single = make_env(feeder="ieee37", task="imbalance", batch_size=(), seed=0, **SHORT)
    for i in range(4):
        obs_1, rew_1 = run(single, seeds[i], acts[:, i])
        assert torch.allclose(obs_b[:, i], obs_1, atol=1e-6), f"row {i}"
        assert torch.allclose(rew_b[:, i], rew_1, atol=1e-5)


def test_partial_reset_restarts_only_the_masked_rows():
    env = make_env(feeder="ieee37", task="oscillation", batch_size=(3,), seed=0, **SHORT)
    td = env.reset()
    for _ in range(2):
        td = env.step(td.set("action", torch.zeros(3, 3)))["next"]
    mask = torch.tensor([[False], [True], [False]])
    before = env.sim.t.clone()
    env.reset(TensorDict({"_reset": mask}, batch_size=[3]))
    assert env.sim.t.tolist() == [before[0].item(), 0, before[2].item()]


def test_offsets_out_of_bounds_are_clipped_with_one_warning():
    env = make_env(feeder="ieee37", task="imbalance", batch_size=(), seed=0, **SHORT)
    td = env.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the box's own float32 edge is inside it
        td = env.step(td.set("action", env.action_spec.high.clone()))["next"]
    with pytest.warns(UserWarning, match=r"outside \[-0.1, 0.1\] pu are clipped") as rec:
        td = env.step(td.set("action", torch.tensor([0.5, -0.3, 0.05])))["next"]
        assert torch.allclose(td["observation"][3:6], torch.tensor([0.1, -0.1, 0.05]))
        td = env.step(td.set("action", torch.tensor([-0.7, 0.0, 0.0])))["next"]  # no second warning
        assert torch.allclose(td["observation"][3:6], torch.tensor([-0.1, 0.0, 0.0]))
    assert len(rec) == 1


def test_nan_action_is_refused():
    env = make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=0, **SHORT)
    td = env.reset()
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td.set("action", torch.tensor([[0.0, float("nan"), 0.0], [0.0, 0.0, 0.0]])))


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(feeder="ieee99"), ValueError, "unknown feeder 'ieee99'"),
        (dict(task="blackout"), ValueError, "unknown task 'blackout'"),
        (dict(attack_share=0.7), ValueError, r"attack share must be in \[0, 0.5\]"),
        (dict(attack_share=-0.1), ValueError, r"attack share must be in \[0, 0.5\]"),
        (dict(step_sz=30), ValueError, "unknown environment option 'step_sz'; did you mean 'step_s'"),
        (dict(step_s="30"), ValueError, "field 'step_s' expects int"),
        (dict(load_scale=(0.9, 1.0, 1.1)), ValueError, "field 'load_scale' expects"),
        (dict(backend="matlab"), ValueError, "unknown engine 'matlab'; choose from auto, opendss, torch, compiled"),
    ],
)
def test_bad_input_names_the_problem(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_env(**{"feeder": "ieee37", "task": "imbalance", **kwargs})


def test_non_convergence_truncates_with_the_flag_set():
    env = make_env(feeder="ieee37", task="none", batch_size=(2,), seed=0, backend="opendss", **SHORT)
    td = env.reset()
    # Row 0's solver gets an iteration budget it cannot meet: a real OpenDSS non-convergence.
    sol = env.sim.backend._contexts[0].solution
    sol.MaxIterations, sol.Tolerance = 1, 1e-15
    td = env.step(td.set("action", torch.zeros(2, 3)))["next"]
    assert td["info", "converged"].tolist() == [False, True]
    assert td["truncated"].squeeze(-1).tolist() == [True, False]
    assert torch.isfinite(td["observation"]).all() and torch.isfinite(td["reward"]).all()
    assert td["reward"][0] < td["reward"][1] - 400  # failing is never cheaper than acting


def test_public_names():
    assert derbench.make_env is make_env
    assert derbench.EnvConfig().n_steps == 24


def test_evaluation_reports_a_scenario_whose_first_power_flow_fails():
    from derbench.evaluation import evaluate

    r = evaluate(None, feeder="ieee37", task="none", episodes=1, max_iterations=1, tolerance=1e-15, **SHORT)
    assert r.summary["converged"] is False
    # Issue 9, item 4: a failed reset costs the failure penalty and its metrics are null
    # (strict JSON), no longer a free 0.0 and NaN.
    assert r.episodes[0]["reward"] == -r.config.get("failure_penalty", 500.0)
    assert r.episodes[0]["vo_attack_max"] is None


def test_scenarios_draw_the_regulator_variant_reproducibly():
    ctl = make_env(feeder="ieee37", task="imbalance", seed=0)
    fixed = make_env(feeder="ieee37", task="imbalance", seed=0, regulator="fixed")
    draws = [ctl.sampler(s) for s in range(60)]
    assert draws == [ctl.sampler(s) for s in range(60)]
    # PyCIGAR draws one of its three regulator circuits per training scenario
    assert {d.regulator_phase for d in draws} == {0, 1, 2} and {d.taps for d in draws} == {(16,)}
    # fixed taps: one phase moved by up to tap_range steps, the sensed phase unused
    moved = {d.taps for d in (fixed.sampler(s) for s in range(60))}
    assert len(moved) > 3 and all(abs(a) <= 2 and abs(c) <= 2 for a, c in moved)
    assert {fixed.sampler(s).regulator_phase for s in range(60)} == {0}
    # the evaluation set senses phase a, PyCIGAR's evaluation circuit
    assert {s.regulator_phase for s in ctl.sampler.evaluation_set()} == {0}
    # the other draws are the same in both variants
    f0 = fixed.sampler(5)
    assert (draws[5].share, draws[5].profile_start, draws[5].load_scale) == (f0.share, f0.profile_start, f0.load_scale)
