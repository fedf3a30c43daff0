"""Oscillation and imbalance observers."""

import math
from collections import deque

import numpy as np
import scipy.signal as sps
import torch

from derbench.der.observers import DeviceOscillationObserver, OscillationObserver, imbalance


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


# -- PyCIGAR's per-device observer (issue 8, item 2) ------------------------------------------
def pycigar_vo(signal: np.ndarray) -> np.ndarray:
    """PyCIGAR's per-device VO, written out as its ``update`` does it (numpy / scipy), on one
    device's voltage ``signal[k]``; the window starts full of ``signal[0]`` (derbench starts
    the observer at rest)."""
    step = np.hstack((np.ones(11), np.linspace(1, -1, 7), -np.ones(11)))[None, :]
    x = deque([signal[0]] * 15, maxlen=15)
    psi = eps = y1 = 0.0
    out = []
    for vk in signal:
        x.append(vk)
        w = np.array(x)[None, :]
        mask1 = w[:, 4:-4].max(1) - w[:, 4:-4].min(1) > 0.004
        with np.errstate(invalid="ignore", divide="ignore"):
            norm = -1 + 2 * (w - w.min(1)[:, None]) / (w.max(1) - w.min(1))[:, None]
        mask2 = np.max(np.abs(sps.fftconvolve(norm, step, mode="valid", axes=1)), axis=1) > 10
        data = np.where(mask1 & mask2, np.ones_like(w), w)[:, 4:-4]
        psi_k = (data[0, -1] - data[0, -2] - (1 * 1 / 2 - 1) * psi) / (1 + 1 * 1 / 2)
        eps_k = 1e5 * psi_k**2
        y1 = (0.1 * (eps_k + eps) - (0.1 - 2) * y1) / (2 + 0.1)
        psi, eps = psi_k, eps_k
        out.append(0.04 * y1)
    return np.array(out)


def _run(obs, signals: np.ndarray) -> np.ndarray:
    v = torch.as_tensor(signals, dtype=torch.float64)  # [devices, T]
    obs.reset(torch.arange(1), v[:, 0].unsqueeze(0))
    return torch.stack([obs.step(v[:, k].unsqueeze(0))[0] for k in range(v.shape[1])], dim=-1).numpy()


def test_device_observer_equals_pycigars_update_written_out():
    rng = np.random.default_rng(0)
    k = np.arange(400)
    signals = np.stack([
        1.0 + 0.004 * np.sin(2 * np.pi * k / 12),  # small oscillation: never masked
        1.0 + 0.01 * np.sin(2 * np.pi * k / 9) * (k > 100),  # large oscillation from 100 s
        1.0 + 0.02 * (k >= 150) - 0.015 * (k >= 300),  # two steps
        1.0 + np.cumsum(rng.normal(0, 2e-3, k.size)),  # a random walk (steps and wiggles)
    ])
    got = _run(DeviceOscillationObserver(1, len(signals)), signals)
    for d, sig in enumerate(signals):
        np.testing.assert_allclose(got[d], pycigar_vo(sig), rtol=1e-9, atol=1e-15)


def test_device_observer_rejects_a_step_that_the_channel_observer_counts():
    k = np.arange(120)
    v = (1.0 + 0.02 * (k >= 40))[None, :]
    device = _run(DeviceOscillationObserver(1, 1), v)[0]
    channel = OscillationObserver(1, 1)
    channel.reset(torch.arange(1), torch.ones(1, 1, dtype=torch.float64))
    chan = np.array([float(channel.step(torch.tensor([[x]], dtype=torch.float64))) for x in v[0]])
    assert chan.max() > 0.05  # a 2 % step is a large "oscillation" without the mask
    assert device.max() == 0.0  # the step never reaches the high-pass


def test_device_observer_sees_the_signal_four_seconds_late():
    # Below the mask's 0.004 pu range, the device observer is the plain chain on v(k - 4).
    k = np.arange(300)
    v = 1.0 + 0.0015 * np.sin(2 * np.pi * k / 10)
    device = _run(DeviceOscillationObserver(1, 1), v[None, :])[0]
    late = np.concatenate([np.full(4, v[0]), v[:-4]])
    channel = OscillationObserver(1, 1)
    channel.reset(torch.arange(1), torch.full((1, 1), v[0], dtype=torch.float64))
    chan = np.array([float(channel.step(torch.tensor([[x]], dtype=torch.float64))) for x in late])
    np.testing.assert_allclose(device, chan, rtol=1e-10, atol=1e-16)
    assert device[-50:].mean() > 0
