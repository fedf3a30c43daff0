"""The Gymnasium adapter: render modes, normalised actions, bounds, the registered time limit."""

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import derbench  # noqa: F401  (registers the ids)
from derbench.envs import EnvConfig
from derbench.envs.gym import FeederGymEnv, observation_bounds, to_offsets

ID = "derbench/IEEE37-Oscillation-v0"
SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20)  # 5 decisions per episode


def test_the_env_checker_passes_without_a_warning_render_check_included():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning (an unbounded box, a missing key) fails
        env = gymnasium.make(ID, render_mode="rgb_array", **SHORT)
        check_env(env.unwrapped)  # render check included: it remakes the env per declared mode
    meta = env.unwrapped.metadata
    assert meta["render_modes"] == ["rgb_array"] and meta["autoreset_mode"] is AutoresetMode.NEXT_STEP
    box = env.observation_space
    assert box.dtype == np.float32 and np.isfinite(box.low).all() and np.isfinite(box.high).all()


def test_the_module_form_makes_an_env_from_a_fresh_interpreter():
    code = ("import sys, gymnasium; env = gymnasium.make('derbench:derbench/IEEE13-Imbalance-v0', "
            "episode_s=60, attack_start_s=30, warmup_s=10); obs, _ = env.reset(seed=0); "
            "print(obs.shape, 'derbench' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(9,)", "True"]


def test_observations_stay_inside_the_bounds_under_both_attacks():
    for task in ("oscillation", "imbalance"):
        env = FeederGymEnv(task=task, **SHORT)
        low, high = env.observation_space.low, env.observation_space.high
        obs, _ = env.reset(seed=4)
        seen = [obs]
        for k in range(5):
            obs, *_ = env.step(np.full(3, (-1.0) ** k, dtype=np.float32))
            seen.append(obs)
        seen = np.stack(seen)
        assert (seen >= low).all() and (seen <= high).all() and env.observation_space.contains(seen[-1])
        assert seen[:, 3:6].max() == pytest.approx(0.1) and seen[:, 3:6].min() == pytest.approx(-0.1)


def test_observation_bounds_follow_the_config():
    cfg = EnvConfig.from_overrides(action_max=0.05, vo_gain=0.08)
    low, high = observation_bounds(cfg, 500.0)
    assert low.dtype == high.dtype == np.float32 and (low < high).all()
    assert high[0] == pytest.approx(2 * observation_bounds(EnvConfig(), 500.0)[1][0])  # VO scales with g
    assert high[3:6].tolist() == pytest.approx([0.05] * 3) and low[3:6].tolist() == pytest.approx([-0.05] * 3)
    assert low[[0, 1, 2]].tolist() == [0.0] * 3  # VO, VI and q_avail are non-negative


def test_to_offsets_maps_the_unit_box_to_pu():
    np.testing.assert_allclose(to_offsets([1.0, -0.5, 2.0]), [0.1, -0.05, 0.1], rtol=1e-6)
    np.testing.assert_allclose(to_offsets(np.array([[0.5, 0.5, -3.0]]), 0.2), [0.1, 0.1, -0.2], rtol=1e-6)
    assert to_offsets(np.zeros(3)).dtype == np.float32
    with pytest.raises(ValueError, match="3 offsets"):
        to_offsets([0.0, 0.0])


def test_rgb_array_draws_the_episode_so_far():
    env = gymnasium.make(ID, render_mode="rgb_array", **SHORT)
    env.reset(seed=3)
    first = env.render()
    assert first.dtype == np.uint8 and first.shape == (800, 640, 3)
    env.step(np.ones(3, dtype=np.float32))
    env.step(-np.ones(3, dtype=np.float32))
    later = env.render()
    assert later.shape == first.shape and (later != first).any(axis=-1).mean() > 0.005
    env.reset(seed=3)  # a reset starts a new figure: same scenario, same first frame
    assert np.array_equal(env.render(), first)


def test_no_render_mode_renders_nothing_and_unknown_modes_are_refused():
    env = FeederGymEnv(**SHORT)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert env.render_mode is None and env.render() is None
    with pytest.raises(ValueError, match=r"render_mode 'human'.*\['rgb_array'\]"):
        FeederGymEnv(render_mode="human", **SHORT)
    with pytest.raises(ValueError, match="render_mode 'ansi'"), pytest.warns(UserWarning, match="ansi"):
        gymnasium.make(ID, render_mode="ansi", **SHORT)


def test_normalised_actions_are_scaled_to_the_physical_offsets():
    env = FeederGymEnv(**SHORT)  # default: normalize_actions=True
    assert env.action_space.low.tolist() == [-1.0] * 3 and env.action_space.high.tolist() == [1.0] * 3
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the unit box's edge scales to the physical box's: no warning
        obs, *_ = env.step(np.array([1.0, -1.0, 1.0], dtype=np.float32))
    with pytest.warns(UserWarning, match=r"outside the action space \[-1, 1\]\^3 are clipped") as rec:
        obs, *_ = env.step(np.array([1.0, -0.5, 2.0], dtype=np.float32))
        # observation[3:6] are the offsets in force (pu); 2.0 lies outside the box and is clipped
        np.testing.assert_allclose(obs[3:6], [0.1, -0.05, 0.1], rtol=1e-6)
        env.step(np.array([-3.0, 0.0, 0.0], dtype=np.float32))  # one warning per env
    assert len(rec) == 1


def test_physical_actions_on_request():
    env = gymnasium.make(ID, normalize_actions=False, **SHORT)
    assert env.action_space.high.tolist() == pytest.approx([0.1] * 3)
    env.reset(seed=0)
    obs, *_ = env.step(np.array([0.05, -0.02, 0.0], dtype=np.float32))
    np.testing.assert_allclose(obs[3:6], [0.05, -0.02, 0.0], rtol=1e-6)
    with pytest.warns(UserWarning, match=r"outside \[-0.1, 0.1\] pu are clipped"):
        obs, *_ = env.step(np.array([0.5, -0.02, 0.0], dtype=np.float32))
    np.testing.assert_allclose(obs[3:6], [0.1, -0.02, 0.0], rtol=1e-6)


def test_bad_actions_and_options_are_clear_errors():
    env = FeederGymEnv(**SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="3 offsets"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="normalize_actions must be True or False"):
        FeederGymEnv(normalize_actions="yes", **SHORT)


def test_registration_limits_an_episode_to_its_decisions():
    assert gymnasium.spec(ID).max_episode_steps == EnvConfig().n_steps == 24
    env = gymnasium.make(ID)  # the full 700 s episode
    env.reset(seed=1)
    steps, truncated = 0, False
    while not truncated:
        *_, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
        steps += 1
        assert not terminated and steps <= 24
    assert steps == 24 and info["sim_time"] == 700
