"""Oscillation and imbalance observers."""

import math

import torch

from derbench.der.observers import OscillationObserver, imbalance


def test_imbalance_is_max_deviation_over_mean():
    v = torch.tensor([[1.00, 0.97, 1.03], [1.0, 1.0, 1.0]], dtype=torch.float64)
    vi = imbalance(v)
    assert torch.allclose(vi, torch.tensor([0.03, 0.0], dtype=torch.float64))


def test_vo_is_zero_for_constant_voltage_and_grows_with_amplitude():
    obs = OscillationObserver(3, 1)
    obs.reset(torch.arange(3), torch.ones(3, 1, dtype=torch.float64))
    amps = torch.tensor([[0.0], [0.005], [0.01]], dtype=torch.float64)
    w = 2 * math.pi / 10  # a 10 s oscillation
    for k in range(300):
        vo = obs.step(1.0 + amps * math.sin(w * k))
    vo = vo.squeeze(-1)
    assert vo[0] == 0.0
    assert vo[1] > 0.0
    # energy observer: doubling the amplitude quadruples VO (to within the low-pass ripple)
    assert 3.5 < float(vo[2] / vo[1]) < 4.5


def test_vo_matches_the_steady_state_gain_of_the_chain():
    # for v = 1 + A sin(wk), psi ~ |H_hp(e^jw)| A sin(.), VO -> gain * c * |H_hp|^2 A^2 / 2
    a, w, h, c, g = 0.01, 2 * math.pi / 10, 1.0, 1e5, 0.04
    obs = OscillationObserver(1, 1, h=h, c=c, gain=g)
    obs.reset(torch.arange(1), torch.ones(1, 1, dtype=torch.float64))
    vals = []
    for k in range(2000):
        vals.append(float(obs.step(1.0 + a * torch.tensor([[math.sin(w * k)]], dtype=torch.float64))))
    z = complex(math.cos(w), math.sin(w))
    hp = abs((1 - 1 / z) / ((1 + h / 2) + (h / 2 - 1) / z))  # bilinear high-pass frequency response
    expected = g * c * hp**2 * a**2 / 2
    assert abs(sum(vals[-500:]) / 500 - expected) / expected < 0.02
