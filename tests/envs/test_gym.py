"""The Gymnasium adapter: render modes, normalised actions, the registered time limit."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import derbench  # noqa: F401  (registers the ids)
from derbench.envs import EnvConfig
from derbench.envs.gym import FeederGymEnv

ID = "derbench/IEEE37-Oscillation-v0"
SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20)  # 5 decisions per episode


@pytest.mark.filterwarnings("ignore:.*Box observation space m:UserWarning")  # unbounded by design
def test_rgb_array_rendering_passes_the_env_checker():
    env = gymnasium.make(ID, render_mode="rgb_array", **SHORT)
    check_env(env.unwrapped)  # render check included: it remakes the env per declared mode
    assert env.unwrapped.metadata["render_modes"] == ["rgb_array"]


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
    obs, *_ = env.step(np.array([1.0, -0.5, 2.0], dtype=np.float32))
    # observation[3:6] are the offsets in force (pu); 2.0 lies outside the box and is clipped
    np.testing.assert_allclose(obs[3:6], [0.1, -0.05, 0.1], rtol=1e-6)


def test_physical_actions_on_request():
    env = gymnasium.make(ID, normalize_actions=False, **SHORT)
    assert env.action_space.high.tolist() == pytest.approx([0.1] * 3)
    env.reset(seed=0)
    obs, *_ = env.step(np.array([0.05, -0.02, 0.0], dtype=np.float32))
    np.testing.assert_allclose(obs[3:6], [0.05, -0.02, 0.0], rtol=1e-6)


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
