"""Volt-VAR / Volt-Watt curves: every breakpoint, the segments between them, precedence, no sun."""

import pytest
import torch

from derbench.der.curves import volt_var_volt_watt

ETA = torch.tensor([0.98, 1.01, 1.02, 1.05, 1.07], dtype=torch.float64)
P, S = 80.0, 88.0  # kW available, kVA rating
Q_AVAIL = (S**2 - P**2) ** 0.5


def curve(v, p_avail=P):
    v = torch.tensor(v, dtype=torch.float64)
    p, q = volt_var_volt_watt(v, ETA, torch.tensor(p_avail, dtype=torch.float64), torch.tensor(S, dtype=torch.float64))
    return float(p), float(q)


@pytest.mark.parametrize(
    "v, p, q",
    [
        (0.90, -P, -Q_AVAIL),  # far below eta1: inject all available VARs
        (0.98, -P, -Q_AVAIL),  # at eta1
        (0.995, -P, -Q_AVAIL / 2),  # halfway eta1 -> eta2
        (1.01, -P, 0.0),  # at eta2
        (1.015, -P, 0.0),  # dead band
        (1.02, -P, 0.0),  # at eta3
        (1.035, -P, Q_AVAIL / 2),  # halfway eta3 -> eta4: absorb
        (1.05, -P, Q_AVAIL),  # at eta4
    ],
)
def test_volt_var_region(v, p, q):
    got = curve(v)
    assert got == pytest.approx((p, q), abs=1e-9)


def test_volt_watt_has_precedence_over_vars():
    # halfway eta4 -> eta5: half the PV is curtailed, VARs take what is left of the rating
    p, q = curve(1.06)
    assert p == pytest.approx(-P / 2)
    assert q == pytest.approx((S**2 - (P / 2) ** 2) ** 0.5)
    assert q > Q_AVAIL  # curtailment frees capacity for reactive power
    p, q = curve(1.07)  # at eta5: all active power curtailed, full rating absorbed
    assert (p, q) == pytest.approx((0.0, S))
    assert curve(1.2) == pytest.approx((0.0, S))


def test_no_sun_means_no_output():
    assert curve(0.95, p_avail=0.0) == (0.0, 0.0)
    assert curve(1.06, p_avail=1e-6) == (0.0, 0.0)


def test_curves_are_vectorised_and_monotone():
    v = torch.linspace(0.9, 1.1, 401, dtype=torch.float64)
    eta = ETA.expand(401, 5)
    p, q = volt_var_volt_watt(v, eta, torch.full_like(v, P), torch.full_like(v, S))
    assert p.shape == q.shape == v.shape
    assert torch.all(torch.diff(q) >= -1e-9)  # reactive consumption never decreases with voltage
    assert torch.all(torch.diff(p) >= -1e-9)  # injected active power (p < 0) never grows with voltage
