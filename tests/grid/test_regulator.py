"""The time-mode tap control against OpenDSS's own RegControl (ControlMode=TIME)."""

from __future__ import annotations

import numpy as np
import opendssdirect
import pytest
import torch

from derbench.grid.feeder import compile_circuit, load_feeder
from derbench.grid.opendss import OpenDSSBackend
from derbench.grid.regulator import TapControl

SECONDS = 700
STEP_AT, STEP = 400, 1.35  # every load x1.35 from this second: the voltage sags, taps go up


def _native_taps(feeder, phase: int) -> list[int]:
    """OpenDSS runs the regulator itself: daily mode, 1 s steps, ControlMode=TIME, with the
    settings PyCIGAR's scenario kernel writes (pycigar/devices/regulator_device.py)."""
    rc = feeder.regulator_control
    ctx = opendssdirect.NewContext()
    compile_circuit(ctx, feeder.manifest)
    ctx.Text.Command(
        f"New RegControl.ctl transformer={rc.transformer} winding={rc.winding} bus={rc.bus}.{phase} "
        f"vreg={rc.vreg} band={rc.band} ptratio={rc.ptratio} delay={rc.delay_s} tapdelay={rc.tap_delay_s} "
        f"maxtapchange={rc.max_tap_change}"
    )
    ctx.RegControls.Name("ctl")
    ctx.RegControls.TapNumber(rc.tap)
    ctx.Solution.Mode(1)  # daily: each Solve advances the clock by StepSize
    ctx.Solution.StepSize(1)
    ctx.Solution.Number(1)
    ctx.Solution.ControlMode(2)  # TIME
    ctx.Solution.MaxControlIterations(100)
    base = {n: (ctx.Loads.Name(n), ctx.Loads.kW(), ctx.Loads.kvar())[1:] for n in feeder.load_names}
    taps = []
    for t in range(1, SECONDS + 1):
        if t == STEP_AT:
            for n, (kw, kvar) in base.items():
                ctx.Loads.Name(n)
                ctx.Loads.kW(kw * STEP)
                ctx.Loads.kvar(kvar * STEP)
        ctx.Solution.Solve()
        assert ctx.Solution.Converged()
        ctx.RegControls.Name("ctl")
        taps.append(ctx.RegControls.TapNumber())
    return taps


def _derbench_taps(feeder, phase: int) -> list[int]:
    """The same with derbench's TapControl moving the taps of an OpenDSS backend row."""
    rc = feeder.regulator_control
    backend = OpenDSSBackend(feeder, 1)
    ctl = TapControl(rc, 1, base_v=feeder.regulator_base_v)
    node = feeder.regulator_sense_nodes[phase - 1]
    kw0 = torch.as_tensor(feeder.load_kw).view(1, -1)
    kvar0 = torch.as_tensor(feeder.load_kvar).view(1, -1)
    zero = torch.zeros(1, feeder.n_inverters, dtype=torch.float64)
    one = torch.ones(1, dtype=torch.bool)
    taps = []
    for t in range(1, SECONDS + 1):
        k = STEP if t >= STEP_AT else 1.0
        v, ok = backend.solve(kw0 * k, kvar0 * k, zero, zero)
        assert bool(ok.all())
        tt = torch.tensor([t])
        ctl.sample(tt, v[:, node].abs(), one)
        if bool(ctl.act(tt, one).any()):
            backend.set_taps(torch.tensor([0]), ctl.tap.view(1, 1))
            v, ok = backend.solve(kw0 * k, kvar0 * k, zero, zero)
            ctl.sample(tt, v[:, node].abs(), one)
        taps.append(int(ctl.tap[0]))
    return taps


@pytest.mark.parametrize("phase", [1, 2])
def test_tap_control_moves_taps_as_opendss_regcontrol(phase):
    feeder = load_feeder("ieee37", "control")
    native, ours = _native_taps(feeder, phase), _derbench_taps(feeder, phase)
    moves = np.flatnonzero(np.diff(native)) + 2  # seconds at which OpenDSS moved a tap
    assert len(moves) >= 5 and native[-1] > min(native)  # down from tap 16, then up after the step
    assert ours == native, f"first difference at second {next(i for i, (a, b) in enumerate(zip(ours, native)) if a != b) + 1}"
    # The first move comes delay_s after the first out-of-band sample, later ones tap_delay_s apart.
    assert moves[0] == 1 + 15 and moves[1] - moves[0] == 30


def test_tap_control_state_is_per_row():
    rc = load_feeder("ieee37", "control").regulator_control
    ctl = TapControl(rc, 3, base_v=1600.0)
    t = torch.zeros(3, dtype=torch.long)
    high = torch.tensor([2900.0, 2760.0, 2600.0])  # volts: above, inside, below the band
    on = torch.tensor([True, True, False])
    ctl.sample(t, high, on)
    assert ctl.armed.tolist() == [True, False, False]  # row 2 is not sampled
    assert ctl.due[0] == 15 and ctl.pending[0] < 0
    assert not ctl.act(t + 14, on).any()
    assert ctl.act(t + 15, on).tolist() == [True, False, False]
    assert ctl.tap.tolist() == [15, 16, 16]
    ctl.sample(t + 20, torch.tensor([2760.0, 2760.0, 2600.0]), on)  # back in band: disarmed
    assert not ctl.armed[0] and ctl.pending[0] == 0


def test_fused_tap_control_equals_eager():
    """``compiled=True``: the C loops of sample / act give the eager updates bit for bit, over a
    long random run of many rows (in and out of band, masked rows, taps at their limits, NaN
    voltages of failed rows)."""
    rc = load_feeder("ieee37", "control").regulator_control
    n, g = 64, torch.Generator().manual_seed(0)
    eager, fused = TapControl(rc, n, base_v=1600.0), TapControl(rc, n, base_v=1600.0, compiled=True)
    start = torch.randint(-16, 17, (n,), generator=g)
    start[:4] = torch.tensor([16, -16, 16, -16])
    for ctl in (eager, fused):
        ctl.reset(torch.arange(n), start)
    moves = 0
    for second in range(400):
        t = torch.full((n,), second, dtype=torch.long) + torch.arange(n) % 3  # rows on their own clocks
        v = 2760.0 + 160.0 * torch.randn(n, generator=g, dtype=torch.float64) * (torch.arange(n) % 4 != 0)
        v[torch.rand(n, generator=g) < 0.02] = torch.nan
        rows = torch.rand(n, generator=g) < 0.9
        also = None if second % 2 else torch.rand(n, generator=g) < 0.9  # (the simulator's converged rows)
        for ctl in (eager, fused):
            ctl.sample(t, v, rows, also)
        moved = [ctl.act_any(t, rows, also) for ctl in (eager, fused)]
        assert torch.equal(moved[0][0], moved[1][0]) and moved[0][1] == moved[1][1] == bool(moved[0][0].any())
        moved = [m for m, _ in moved]
        moves += int(moved[0].sum())
        for name in ("tap", "pending", "armed", "due"):
            assert torch.equal(getattr(eager, name), getattr(fused, name)), (second, name)
    assert moves > 100 and bool((eager.tap.abs() == 16).any())
    with pytest.raises(ValueError, match="CPU"):
        TapControl(rc, 1, base_v=1600.0, device="meta", compiled=True)
    with pytest.raises(ValueError, match="mask"):  # (the C loops read one byte per row)
        fused.sample(t, v, rows.long())
    with pytest.raises(ValueError, match="voltage"):
        fused.sample(t, v.float(), rows)
