"""Bilinear filters against their analytic discrete step responses."""

import pytest
import torch

from derbench.der.filters import highpass, lowpass


def _step(filter_fn, w, n=60):
    x_prev, y = torch.tensor(0.0, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64)
    out = []
    for _ in range(n):
        x = torch.tensor(1.0, dtype=torch.float64)
        y = filter_fn(x, x_prev, y, w)
        x_prev = x
        out.append(float(y))
    return torch.tensor(out, dtype=torch.float64)


@pytest.mark.parametrize("w", [0.1, 1.0, 1.2])
def test_lowpass_step_response_is_the_discrete_first_order_response(w):
    # Tustin: pole z = (2 - Tw) / (2 + Tw), first sample Tw / (2 + Tw), final value 1.
    k = torch.arange(60, dtype=torch.float64)
    z = (2 - w) / (2 + w)
    expected = 1.0 - 2.0 / (2.0 + w) * z**k
    assert torch.allclose(_step(lowpass, w), expected, atol=1e-12)


@pytest.mark.parametrize("h", [0.5, 1.0])
def test_highpass_step_response_decays_geometrically(h):
    k = torch.arange(60, dtype=torch.float64)
    z = (1 - h / 2) / (1 + h / 2)
    expected = z**k / (1 + h / 2)
    assert torch.allclose(_step(highpass, h), expected, atol=1e-12)


def test_lowpass_passes_dc_and_highpass_blocks_it():
    x = torch.ones(5, dtype=torch.float64)
    assert torch.allclose(lowpass(x, x, x, 0.1), x)
    assert torch.allclose(highpass(x, x, torch.zeros(5, dtype=torch.float64), 1.0), torch.zeros(5, dtype=torch.float64))
