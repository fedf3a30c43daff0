"""Each reward term against a hand computation on the real IEEE 37 feeder (issue 8, item 3).

One term at a time: every other weight is set to 0, so the step reward is that term alone.
PyCIGAR's terms (``reward_wrappers.CentralGlobalRewardWrapper``) are device means; an offset
moves all 5 breakpoints of the defending inverters of its phase, the three-phase inverter
(S728) gets none.
"""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from derbench import make_env

ZERO = dict(s_u=0.0, s_y=0.0, s_a=0.0, s_0=0.0, s_p=0.0)


def _env(task="imbalance", record_seconds=False, **weights):
    return make_env(feeder="ieee37", task=task, batch_size=(1,), seed=0, scenarios="eval",
                    attack_share=0.3, record_seconds=record_seconds, **{**ZERO, **weights})


def _steps(env, actions):
    """Rewards of the episode's first steps under ``actions``, and (with ``record_seconds``)
    the row's seconds, ``[steps * step_s]``."""
    td = env.reset(TensorDict({"scenario_seed": torch.tensor([2])}, batch_size=[1]))
    rewards, seconds = [], []
    for a in actions:
        td = env.step(td.set("action", torch.tensor([a], dtype=torch.float32)))
        rewards.append(float(td["next", "reward"]))
        if env.record_seconds:
            seconds.append(td["next", "seconds"][0])
        td = td["next"]
    return rewards, (torch.cat(seconds) if seconds else None)


def _phase_weights(env) -> np.ndarray:
    phase = env.feeder.inverter_phase
    return np.array([(phase == k).sum() for k in range(3)]) / len(phase)


def test_phase_weights_count_the_inverters_of_each_phase():
    w = _phase_weights(_env())
    assert w.sum() == pytest.approx(29 / 30)  # S728 is three-phase: no offset reaches it
    assert torch.allclose(_env().sim.phase_weight, torch.as_tensor(w))


def test_action_change_term_is_the_l1_size_of_the_breakpoint_change():
    env = _env(s_a=0.5)
    a1, a2 = [0.02, -0.05, 0.0], [0.02, 0.01, -0.03]
    rewards, _ = _steps(env, [a1, a1, a2])
    w = _phase_weights(env)
    expected = [0.5 * 5 * (w * np.abs(np.subtract(x, y))).sum() for x, y in ((a1, [0, 0, 0]), (a1, a1), (a2, a1))]
    assert rewards == pytest.approx([-e for e in expected], rel=1e-6, abs=1e-7)
    assert rewards[1] == 0.0


def test_distance_term_is_the_l2_distance_of_the_curve_from_its_default():
    env = _env(s_0=1.0)
    a = [0.04, -0.1, 0.06]
    rewards, _ = _steps(env, [a])
    w = _phase_weights(env)
    # ||eta - eta0||_2 over 5 breakpoints shifted by a_phi = sqrt(5) |a_phi|
    assert rewards[0] == pytest.approx(-math.sqrt(5) * (w * np.abs(a)).sum(), rel=1e-6)


def test_curtailment_term_is_one_minus_the_mean_setpoint_ratio_squared():
    # (1 - |mean over the step's seconds and sunny defenders of p_set / p_max|)^2, computed
    # here from the recorded setpoints; offsets down by 0.1 pu make Volt-Watt curtail.
    env = _env(s_p=1.0, record_seconds=True)
    rewards, rec = _steps(env, [[-0.1, -0.1, -0.1]] * 3)
    share_def = 1.0 - env.sim.share[0]
    ratios = []
    for r in rec:
        p_max = r["p_avail"] * share_def
        sun = p_max > 1e-6
        ratios.append(float((r["inv_p_set"][0][sun] / p_max[sun]).mean()))
    per_step = np.array(ratios).reshape(3, env.cfg.step_s).mean(-1)
    assert per_step.min() < 0.9  # Volt-Watt curtails
    np.testing.assert_allclose(rewards, -((1 - np.abs(per_step)) ** 2), rtol=1e-6)


def test_vo_term_is_the_mean_over_devices_and_seconds():
    env = _env(task="oscillation", s_y=300.0, record_seconds=True)
    rewards, rec = _steps(env, [[0.0] * 3] * 10)
    y = rec["vo_mean"]  # per second, the device mean
    per_step = y.view(10, env.cfg.step_s).mean(-1)
    assert float(per_step.max()) > 1e-3  # the attack (at 200 s) is on in the last steps
    np.testing.assert_allclose(rewards, (-300.0 * per_step).numpy(), rtol=1e-5, atol=1e-6)
    # the per-device VO itself is recorded each second; its mean is vo_mean
    torch.testing.assert_close(rec[-1]["vo"].mean(), rec[-1]["vo_mean"])


def test_vi_term_is_the_worst_imbalance_at_the_steps_last_second():
    env = _env(s_u=300.0, record_seconds=True)
    rewards, rec = _steps(env, [[0.0] * 3] * 9)
    vi = rec["vi_worst"].view(9, env.cfg.step_s)[:, -1]
    assert float(vi[-1]) > 0.02  # attacked by then
    np.testing.assert_allclose(rewards, (-300.0 * vi).numpy(), rtol=1e-5)


def test_indicator_variant_is_the_papers_equation_read_literally():
    env = _env(s_a=0.5, s_0=1.0, reward_terms="indicator")
    a1, a2 = [0.02, -0.05, 0.0], [0.02, 0.01, -0.03]
    rewards, _ = _steps(env, [a1, a2])
    assert rewards[0] == pytest.approx(-(0.5 * 2 + 0.07), rel=1e-5)  # two phases changed
    assert rewards[1] == pytest.approx(-(0.5 * 2 + 0.06), rel=1e-5)
