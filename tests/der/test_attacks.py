"""Attack launch, attacker breakpoints, and the re-arming variants."""

import torch

from derbench.der.attacks import IMBALANCE, OSCILLATION, AttackState

ETA = torch.tensor([0.98, 1.01, 1.01, 1.04, 1.07], dtype=torch.float64)
PHASE = torch.tensor([0, 1, 2, 3])  # a, b, c, three-phase


def run_until(att, kind, seconds, v_fn, vo=0.1, vi=0.1, start=20):
    att.reset(torch.arange(1), torch.tensor([kind]), start, 10_000, torch.ones(1, 4, dtype=torch.float64))
    changes = []
    for t in range(seconds):
        tt = torch.tensor([t])
        rows, eta = att.step(tt, v_fn(t), torch.tensor([vo]), torch.tensor([vi]), torch.tensor([True]))
        if eta is not None:
            changes.append((t, eta[0].clone()))
    return changes


def test_imbalance_attack_shifts_single_phase_curves_at_launch():
    att = AttackState(1, PHASE, ETA.expand(4, 5))
    att.reset(torch.arange(1), torch.tensor([IMBALANCE]), 20, 10_000, torch.ones(1, 4, dtype=torch.float64))
    assert not bool(att.active(torch.tensor([0])))  # nothing happens before the launch
    changes = run_until(att, IMBALANCE, 40, lambda t: torch.ones(1, 4, dtype=torch.float64))
    assert len(changes) == 1 and changes[0][0] == 20
    eta = changes[0][1]
    assert torch.allclose(eta[0], ETA - 0.1) and torch.allclose(eta[1], ETA + 0.1)
    assert torch.allclose(eta[2], ETA - 0.1) and torch.allclose(eta[3], ETA)
    assert bool(att.active(torch.tensor([25])))


def test_oscillation_attack_centres_a_steep_curve_on_the_last_10_s():
    att = AttackState(1, PHASE, ETA.expand(4, 5))
    v = lambda t: torch.full((1, 4), 0.99 + 0.001 * t, dtype=torch.float64)  # noqa: E731
    changes = run_until(att, OSCILLATION, 30, v)
    t, eta = changes[0]
    assert t == 20
    centre = 0.99 + 0.001 * (torch.arange(11, 21, dtype=torch.float64).mean())  # seconds 11..20
    offsets = torch.tensor([-0.001, 0, 0, 0.001, 0.002], dtype=torch.float64)
    assert torch.allclose(eta, (centre + offsets).expand(4, 5), atol=1e-12)


def test_rearming_oscillation_recentres_after_a_quiet_countdown():
    att = AttackState(1, PHASE, ETA.expand(4, 5), rearm=True, countdown_s=40)
    changes = run_until(att, OSCILLATION, 150, lambda t: torch.ones(1, 4, dtype=torch.float64), vo=0.0)
    times = [t for t, _ in changes]
    assert times[:3] == [20, 60, 100]  # launch, then every 40 quiet seconds


def test_rearming_imbalance_rotates_the_shift_pattern():
    att = AttackState(1, PHASE, ETA.expand(4, 5), rearm=True, countdown_s=40)
    changes = run_until(att, IMBALANCE, 70, lambda t: torch.ones(1, 4, dtype=torch.float64), vi=0.0)
    (_, first), (_, second) = changes[:2]
    assert torch.allclose(first[0], ETA - 0.1)
    assert torch.allclose(second[0], ETA - 0.1) and torch.allclose(second[1], ETA - 0.1)
    assert torch.allclose(second[2], ETA + 0.1)  # pattern (-, +, -) rolled to (-, -, +)


def test_attack_ends_at_its_end_time_and_does_not_come_back():
    att = AttackState(1, PHASE, ETA.expand(4, 5))
    att.reset(torch.arange(1), torch.tensor([IMBALANCE]), 20, 50, torch.ones(1, 4, dtype=torch.float64))
    changes = []
    for t in range(100):
        rows, eta = att.step(torch.tensor([t]), torch.ones(1, 4, dtype=torch.float64), torch.tensor([0.1]),
                             torch.tensor([0.1]), torch.tensor([True]))
        if eta is not None:
            changes.append((t, eta[0].clone()))
    assert [t for t, _ in changes] == [20, 50]
    assert torch.allclose(changes[1][1], ETA.expand(4, 5))  # back to the default curve
    assert not bool(att.active(torch.tensor([60])))


def test_fused_record_equals_eager():
    """``compiled=True``: the C record / launch test gives the eager state and the same changed
    rows and curves at every second (rows on their own clocks, warm-up seconds, masked rows,
    both attack kinds and none, launches and stops)."""
    n, n_inv = 12, 4
    g = torch.Generator().manual_seed(0)
    atts = [AttackState(n, PHASE, ETA.expand(4, 5).clone(), compiled=f) for f in (False, True)]
    assert atts[0]._lib is None and atts[1]._lib is not None
    kind = torch.arange(n) % 3
    for att in atts:
        att.reset(torch.arange(n), kind, torch.full((n,), 20) + torch.arange(n), torch.full((n,), 60),
                  torch.ones(n, n_inv, dtype=torch.float64))
    changes = 0
    for second in range(-15, 80):
        t = torch.full((n,), second) - torch.arange(n) % 4
        v = 1.0 + 0.05 * torch.randn(n, n_inv, generator=g, dtype=torch.float64)
        active = torch.rand(n, generator=g) < 0.8
        out = [att.step(t, v, torch.rand(n, generator=g), torch.rand(n, generator=g), active) for att in atts]
        assert torch.equal(out[0][0], out[1][0])
        if out[0][1] is None:
            assert out[1][1] is None
        else:
            changes += len(out[0][0])
            assert torch.equal(out[0][1], out[1][1])
        for name in ("v_hist", "launched"):
            assert torch.equal(getattr(atts[0], name), getattr(atts[1], name)), (second, name)
    assert changes >= 2 * 8  # every attacked row launched and stopped
    assert AttackState(n, PHASE, ETA.expand(4, 5), rearm=True, compiled=True)._lib is None  # (eager)
