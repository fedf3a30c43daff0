"""Inverter bank dynamics over [batch, part, inverter]."""

import torch

from derbench.der.curves import volt_var_volt_watt
from derbench.der.inverter import ATTACK, DEFEND, InverterBank

ETA = torch.tensor([0.98, 1.01, 1.01, 1.04, 1.07], dtype=torch.float64)


def make_bank(share=0.3, n=2, n_inv=4):
    bank = InverterBank(n, n_inv)
    rows = torch.arange(n)
    v = torch.ones(n, n_inv, dtype=torch.float64)
    p_avail = torch.full((n, n_inv), 50.0, dtype=torch.float64)
    s = torch.full((n, n_inv), 55.0, dtype=torch.float64)
    bank.reset(rows, attacked_share=torch.full((n,), share), eta=ETA.expand(n, 2, n_inv, 5), v=v, p_avail=p_avail, s_rated=s)
    return bank, v, p_avail, s


def test_parts_split_the_capacity():
    bank, v, p_avail, s = make_bank(share=0.3)
    p, q = volt_var_volt_watt(v, ETA, p_avail, s)
    assert torch.allclose(bank.p[:, DEFEND], 0.7 * p)
    assert torch.allclose(bank.p[:, ATTACK], 0.3 * p)
    assert torch.allclose(bank.total_q, q)


def test_outputs_follow_a_voltage_step_through_the_output_filter():
    bank, v, p_avail, s = make_bank(share=0.0)
    v2 = torch.full_like(v, 0.95)  # below eta1: full VAR injection
    target_p, target_q = volt_var_volt_watt(v2, ETA, p_avail, s)
    q0 = bank.total_q.clone()
    qs = []
    for _ in range(120):
        bank.step(v2, p_avail, s)
        qs.append(bank.total_q[0, 0].item())
    assert abs(qs[0] - q0[0, 0].item()) < abs(target_q[0, 0].item() - q0[0, 0].item()) * 0.2  # slow, not a jump
    assert abs(qs[-1] - target_q[0, 0].item()) < 1e-3 * abs(target_q[0, 0].item())  # settles on the curve
    assert all(b <= a + 1e-12 for a, b in zip(qs, qs[1:]))  # monotone approach, no overshoot


def test_inactive_rows_keep_their_state():
    bank, v, p_avail, s = make_bank(share=0.2)
    before = bank.q.clone()
    active = torch.tensor([True, False])
    bank.step(torch.full_like(v, 0.95), p_avail, s, active)
    assert not torch.allclose(bank.q[0], before[0])
    assert torch.equal(bank.q[1], before[1])
