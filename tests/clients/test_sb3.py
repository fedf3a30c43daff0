"""Stable-Baselines3 on the registered Gymnasium ids, as a user would call it."""

import warnings

import gymnasium
import numpy as np
import pytest
import torch

import derbench  # noqa: F401  (registers the ids)
from derbench.envs.gym import to_offsets

sb3 = pytest.importorskip("stable_baselines3", reason="stable-baselines3 is in the dev extra")
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402

ID = "derbench/IEEE37-Oscillation-v0"
SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20)  # 5 decisions per episode


def _sb3_warnings(**kwargs) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gymnasium.make(ID, **SHORT, **kwargs).unwrapped)
    return [str(w.message) for w in caught]


def test_sb3_env_checker_accepts_the_default_action_box():
    assert not any("action space" in m for m in _sb3_warnings())
    # the physical [-0.1, 0.1] box is what SB3 warns about
    assert any("normalized Box action space" in m for m in _sb3_warnings(normalize_actions=False))


def test_ppo_trains_through_make_vec_env():
    # the README's form: "derbench:" imports derbench wherever the env is made
    venv = make_vec_env(f"derbench:{ID}", n_envs=2, seed=0, env_kwargs=SHORT)  # SB3 passes render_mode="rgb_array"
    model = sb3.PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=256)
    assert model.num_timesteps == 256
    scenarios = [e.unwrapped._env.sim.scenarios[0] for e in venv.envs]
    assert None not in scenarios and scenarios[0] != scenarios[1]  # seed + rank: they differ
    lengths = [ep["l"] for ep in model.ep_info_buffer]
    assert len(lengths) >= 40 and set(lengths) == {5}  # the env's own truncation ends episodes
    after = list(model.policy.parameters())
    assert all(torch.isfinite(p).all() for p in after)
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (2, 3) and np.isfinite(action).all()
    offsets = to_offsets(action[0])  # the README's helper: the unit box -> pu
    assert offsets.shape == (3,) and (np.abs(offsets) <= 0.1 + 1e-7).all()
    frames = venv.render()  # the rgb_array mode SB3 asked for: both envs' figures, tiled
    assert frames.dtype == np.uint8 and frames.ndim == 3
