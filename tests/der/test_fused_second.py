"""The compiled engine's simulator second (derbench.der.fused) against the torch engine's eager
ops: within rounding (C's sums and square root are not torch's), and bit for bit within the
compiled engine whatever the batch a row is in."""

from types import SimpleNamespace

import pytest
import torch

from derbench.der import fused
from derbench.der.inverter import InverterBank
from derbench.der.observers import DeviceOscillationObserver, OscillationObserver, imbalance
from derbench.envs.simulator import FeederSimulator, _where

pytestmark = pytest.mark.skipif(not fused.available(), reason="needs the compiled kernels (installed, or a C compiler)")
F64 = torch.float64


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _voltages(n, u, k, g):
    """Noisy voltages per row, with steps of 0.01 pu every 17 s on every other unit (windows
    that hold a step) and row 0 constant (flat windows, span 0)."""
    base = 1.0 + 0.01 * torch.arange(n * u, dtype=F64).remainder(7).view(n, u)
    v = base + 3e-4 * torch.randn(n, u, dtype=F64, generator=g) * (k % 3)
    v = v + 0.01 * ((k // 17) % 2) * (torch.arange(u) % 2)
    if n > 1:
        v[0] = 1.0
    return v


def _masks(n, steps, g):
    """None, then random active rows (the last row always on)."""
    out = []
    for k in range(steps):
        m = torch.rand(n, generator=g) > 0.3
        m[-1] = True
        out.append(None if k % 4 == 0 else m)
    return out


def _run_observer(cls, n, u, steps=70, masked=True, fused_=True, seed=0, rows=None):
    """States and VO of an observer over ``steps`` seconds; ``rows``: keep only these rows of
    the inputs (a smaller batch of the same rows)."""
    g = _gen(seed)
    inputs = [(_voltages(n, u, k, g), m) for k, m in enumerate(_masks(n, steps, g))]
    obs = cls(len(rows) if rows is not None else n, u, compiled=fused_)
    pick = (lambda t: t) if rows is None else (lambda t: None if t is None else t[rows].contiguous())
    obs.reset(torch.arange(obs.psi.shape[0]), pick(inputs[0][0]))
    names = ("window", "rejected") if cls is DeviceOscillationObserver else ("x",)
    seen, rejected = [], 0
    for v, m in inputs:
        vo = obs.step(pick(v), pick(m) if masked else None)
        seen.append([vo, obs.psi, obs.s, obs.lp] + [getattr(obs, a) for a in names])
        if cls is DeviceOscillationObserver:
            rejected += int(obs.rejected.sum())
    return seen, rejected


def _assert_equal_runs(a, b):
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        for i, (p, q) in enumerate(zip(x, y, strict=True)):
            assert torch.equal(p, q), (k, i, (p.double() - q.double()).abs().max())


# compiled against eager: a few roundings per op, carried by stable filters for 70 seconds
RTOL, ATOL = 1e-12, 1e-15


def _close(p, q, rtol=RTOL, atol=ATOL):
    """Exact for flags and integers, within rounding for floats."""
    if p.dtype.is_floating_point or p.is_complex():
        torch.testing.assert_close(p, q, rtol=rtol, atol=atol, equal_nan=True)
    else:
        assert torch.equal(p, q)


def _assert_close_runs(a, b):
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        for i, (p, q) in enumerate(zip(x, y, strict=True)):
            try:
                _close(p, q)
            except AssertionError as e:
                raise AssertionError(f"second {k}, output {i}: {e}") from None


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("n,u", [(16, 30), (3, 7), (1, 33)])
def test_device_observer_is_the_eager_one(n, u, masked):
    """Window, step mask (steps rejected, flat windows not), chain and VO, with and without
    an active mask."""
    eager, rejected = _run_observer(DeviceOscillationObserver, n, u, masked=masked, fused_=False)
    fast, rejected_fast = _run_observer(DeviceOscillationObserver, n, u, masked=masked)
    assert rejected > 0 and rejected == rejected_fast
    _assert_close_runs(eager, fast)
    if n > 1:  # row 0 is flat: span 0, never a step, no energy
        assert not fast[-1][5][0].any()
        assert torch.equal(fast[-1][0][0], torch.zeros(u, dtype=F64))


def test_step_mask_sees_steps_and_flat_windows():
    """The fused step test on hand-made windows: a step, a flat window, an oscillation."""
    t = torch.arange(15, dtype=F64)
    windows = torch.stack([1.0 + 0.02 * (t > 7), torch.full((15,), 1.01, dtype=F64), 1.0 + 0.01 * torch.sin(2 * t)])
    kern = DeviceOscillationObserver(1, 3).kernel
    want = DeviceOscillationObserver.step_mask(windows, kern)
    assert want.tolist() == [True, False, False]
    for fused_ in (False, True):
        obs = DeviceOscillationObserver(1, 3, compiled=fused_)
        obs.window = torch.cat([windows[:, :1], windows[:, :-1]], -1).unsqueeze(0).contiguous()
        obs.step(windows[:, -1].unsqueeze(0))
        assert torch.equal(obs.window[0], windows)
        assert obs.rejected[0].tolist() == want.tolist()


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("n,u", [(16, 36), (2, 5), (1, 3)])
def test_channel_observer_is_the_eager_one(n, u, masked):
    eager, _ = _run_observer(OscillationObserver, n, u, masked=masked, fused_=False)
    fast, _ = _run_observer(OscillationObserver, n, u, masked=masked)
    _assert_close_runs(eager, fast)


def test_observers_rows_do_not_depend_on_the_batch():
    """A row's bits alone and inside a batch of 5 (masked and not)."""
    for cls in (DeviceOscillationObserver, OscillationObserver):
        batch, _ = _run_observer(cls, 5, 30)
        alone, _ = _run_observer(cls, 5, 30, rows=torch.tensor([2]))
        _assert_equal_runs([[t[2:3] for t in s] for s in batch], alone)


def _bank_case(n, u, seed=0):
    g = _gen(seed)
    eta = torch.tensor([0.95, 0.98, 0.98, 1.02, 1.05], dtype=F64) + 0.01 * torch.randn(n, 2, u, 1, dtype=F64, generator=g)
    eta = eta.sort(-1).values
    eta[:, :, ::4, 2] = eta[:, :, ::4, 1]  # eta2 == eta3 (the defaults' dead band edge)
    s_rated = 1.0 + 10.0 * torch.rand(n, u, dtype=F64, generator=g)
    p_avail = s_rated * torch.rand(n, u, dtype=F64, generator=g) / 1.1
    p_avail[:, ::5] = 1e-6 * s_rated[:, ::5]  # no sun
    w = 0.1 + 0.05 * torch.rand(n, 2, u, dtype=F64, generator=g)
    share = 0.5 * torch.rand(n, dtype=F64, generator=g)
    # voltages beyond every breakpoint: 0.85 .. 1.15 pu
    vs = [1.0 + 0.15 * (2 * torch.rand(n, u, dtype=F64, generator=g) - 1) for _ in range(40)]
    return eta, s_rated, p_avail, w, share, vs, _masks(n, 40, g)


def _run_bank(n, u, masked, fused_, rows=None):
    eta, s_rated, p_avail, w, share, vs, masks = _bank_case(n, u)
    pick = (lambda t: t) if rows is None else (lambda t: None if t is None else t[rows].contiguous())
    nb = n if rows is None else len(rows)
    bank = InverterBank(nb, u, compiled=fused_)
    bank.reset(torch.arange(nb), attacked_share=pick(share), eta=pick(eta), v=torch.ones(nb, u, dtype=F64),
               p_avail=pick(p_avail), s_rated=pick(s_rated), w_out=pick(w))
    seen = []
    for k, (v, m) in enumerate(zip(vs, masks, strict=True)):
        if k == 20:  # an attacker rewrites its response time (a new output filter)
            bank.set_output_filter(torch.arange(nb), 1, 0.5)
        bank.step(pick(v), pick(p_avail), pick(s_rated), pick(m) if masked else None)
        seen.append([bank.v_in, bank.v_hat, bank.u_p, bank.u_q, bank.p, bank.q])
    return seen


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("n,u", [(16, 30), (1, 7), (3, 33)])
def test_inverter_bank_is_the_eager_one(n, u, masked):
    """Measurement filter, curves (no sun, equal breakpoints, every region), output filters
    per (row, part, inverter)."""
    _assert_close_runs(_run_bank(n, u, masked, False), _run_bank(n, u, masked, True))


def test_inverter_bank_rows_do_not_depend_on_the_batch():
    batch = _run_bank(5, 30, True, True)
    alone = _run_bank(5, 30, True, True, rows=torch.tensor([3]))
    _assert_equal_runs([[t[3:4] for t in s] for s in batch], alone)


def _stats_case(n, seed=0):
    g = _gen(seed)
    nb, n_mon, extra = 6, 20, 5
    vmag = 0.95 + 0.1 * torch.rand(n, n_mon + extra, dtype=F64, generator=g)
    imb = torch.randperm(n_mon, generator=g)[:3 * nb].view(nb, 3).contiguous()
    vmag[0, imb.flatten()] = 1.0  # flat buses: VI ties at 0
    vmag[1, imb[0]] = torch.tensor([1.0, -1.0, 0.0], dtype=F64)  # zero mean: inf / NaN -> nan_to_num
    vo = torch.rand(n, 30, dtype=F64, generator=g) * 1e-3
    return vmag, n_mon, imb, vo


def _eager_stats(vmag, n_mon, imb, vo):
    vi_bus = imbalance(vmag[:, :n_mon][:, imb])
    return (vi_bus, *vi_bus.max(dim=-1), vo.amax(dim=-1))


def test_stats_are_the_eager_ones():
    """VI per bus (ties, a zero mean), the worst and its first index, the worst VO."""
    vmag, n_mon, imb, vo = _stats_case(7)
    want, got = _eager_stats(vmag, n_mon, imb, vo), fused.kernels().stats(vmag, n_mon, imb, vo)
    for a, b in zip(want, got, strict=True):
        assert a.dtype == b.dtype
        _close(a, b)
    assert want[2][0] == 0 and want[1][0] == 0.0
    # batch independence
    alone = fused.kernels().stats(vmag[2:3], n_mon, imb, vo[2:3].contiguous())
    for a, b in zip(got, alone, strict=True):
        assert torch.equal(a[2:3], b)


@pytest.mark.parametrize("u", [30, 3, 45])
def test_accumulators_are_the_eager_ones(u):
    """The run loop's maxima and sums (mean VO, the simulator's ``_p_ratio``) over 10 seconds,
    some rows masked, one row without sun (ratio 1)."""
    n, g = 6, _gen(1)
    bank = SimpleNamespace(share=torch.rand(n, 2, 1, dtype=F64, generator=g))
    sim = SimpleNamespace(bank=bank)
    k = fused.kernels()
    acc_e = [torch.zeros(n, dtype=F64) for _ in range(4)]
    acc_f = [torch.zeros(n, dtype=F64) for _ in range(4)]
    coef, row0 = torch.tensor([1e-6, 1e-9], dtype=F64), 0
    for step in range(10):
        vo = torch.rand(n, u, dtype=F64, generator=g) * 1e-2
        vo_worst, vi_worst = vo.amax(-1), torch.rand(n, dtype=F64, generator=g)
        p_avail = torch.rand(n, u, dtype=F64, generator=g) * 5
        p_avail[:, ::3] = 1e-8
        p_avail[0] = 0.0
        bank.u_p = -torch.rand(n, 2, u, dtype=F64, generator=g) * 5
        m = None if step % 3 == 0 else torch.rand(n, generator=g) > 0.4
        row0 += 1 if m is None or m[0] else 0
        ratio = FeederSimulator._p_ratio(sim, p_avail)
        acc_e = [_where(m, torch.maximum(acc_e[0], vo_worst), acc_e[0]),
                 _where(m, torch.maximum(acc_e[1], vi_worst), acc_e[1]),
                 _where(m, acc_e[2] + vo.mean(dim=-1), acc_e[2]), _where(m, acc_e[3] + ratio, acc_e[3])]
        k.accumulate(vo, vo_worst, vi_worst, p_avail, bank.share, bank.u_p, coef, *acc_f, m)
        for a, b in zip(acc_e, acc_f, strict=True):
            _close(a, b)
    assert acc_f[3][0] == row0  # no sun: ratio 1 each second


def test_wrappers_reject_wrong_inputs():
    obs = DeviceOscillationObserver(2, 4, compiled=True)
    with pytest.raises(ValueError, match="v must be a contiguous torch.float64"):
        obs.step(torch.ones(2, 4, dtype=torch.float32))
    with pytest.raises(ValueError, match=r"shape \(2, 4\)"):
        obs.step(torch.ones(2, 5, dtype=F64))
    with pytest.raises(ValueError, match="active"):
        obs.step(torch.ones(2, 4, dtype=F64), torch.ones(2))
    with pytest.raises(ValueError, match="float64 CPU tensors only"):
        OscillationObserver(2, 4, dtype=torch.float32, compiled=True)
    bank = InverterBank(2, 4, compiled=True)
    with pytest.raises(ValueError, match="not contiguous"):
        bank.step(torch.ones(4, 2, dtype=F64).T, torch.ones(2, 4, dtype=F64), torch.ones(2, 4, dtype=F64))


# Env outputs of the two engines at solver tolerance 1e-9: the power flows' accepted iterates
# differ by ~1e-9 relative, which the observers and rewards carry over a few decisions.
ENV_TOL = dict(rtol=1e-6, atol=1e-8)


def _env(backend, **kw):
    from derbench import make_env

    return make_env("ieee37", batch_size=4, seed=0, backend=backend, scenarios="train", tolerance=1e-9, **kw)


@pytest.mark.parametrize("task", ["oscillation", "imbalance"])
def test_compiled_engine_runs_the_episode_of_the_torch_engine(task):
    """The compiled engine (the power flow's and the simulator's kernels on; IEEE 37, its
    regulator under tap control): observations and rewards the torch engine's within rounding
    over the attack's launch (the limit cycle has not had time to amplify the difference)."""
    out = []
    for backend in ("torch", "compiled"):
        env = _env(backend, task=task)
        sim = env.sim
        on = [sim.backend._fused, sim._fused, sim.bank.fused, sim.vo_obs.fused]
        assert all(x is not None for x in on) if backend == "compiled" else all(x is None for x in on)
        td, seen = env.reset(), []
        for _ in range(12):
            td = env.step(td.set("action", torch.full((4, 3), 0.01)))["next"]
            seen.append(torch.cat([td["observation"].flatten(), td["reward"].flatten().double()]))
        out.append(torch.stack(seen))
    torch.testing.assert_close(out[1], out[0], **ENV_TOL)


def test_rows_whose_power_flow_fails_are_the_torch_engines():
    """Two of four rows overloaded mid-episode until their power flow fails: the same rows
    fail at the same second on both engines (the compiled solve's all-converged flag, the tap
    control's masks), and the observations, rewards and flags agree."""
    out = []
    for backend in ("torch", "compiled"):
        env = _env(backend)
        td, seen = env.reset(), []
        for k in range(6):
            if k == 2:
                env.sim.load_base[1::2] *= 40.0
            td = env.step(td.set("action", torch.full((4, 3), 0.01)))["next"]
            seen.append((torch.cat([td["observation"].flatten(), td["reward"].flatten().double()]),
                         torch.cat([td["done"].flatten(), env.sim.failed])))
        out.append(seen)
        assert env.sim.failed.tolist() == [False, True, False, True]
    for (xe, fe), (xc, fc) in zip(*out, strict=True):
        assert torch.equal(fe, fc)
        torch.testing.assert_close(xc, xe, **ENV_TOL, equal_nan=True)


def test_simulator_run_with_masked_rows_is_the_torch_engines():
    """``FeederSimulator.run`` on two of four rows (the others keep their state), every
    second kept: the step statistics and the per-second record within rounding. Both runs use
    the compiled power flow, one with the simulator's kernels switched off by attribute."""
    out = []
    for kernels_on in (False, True):
        env = _env("compiled")
        sim = env.sim
        if not kernels_on:
            sim._fused = sim.bank.fused = sim.vo_obs.fused = None
        env.reset()
        sim.run(torch.ones(4, dtype=torch.bool), 5)
        st = sim.run(torch.tensor([True, False, True, False]), 7, keep_seconds=True)
        flat = [getattr(st, f).double().flatten() for f in ("vo_max", "vo_mean", "vi_max", "vo_end", "vi_end",
                                                           "v_bus", "p_def", "q_def", "p_att", "q_att", "p_ratio")]
        flat += [v.double().flatten() for v in st.per_second.values(include_nested=True, leaves_only=True)]
        flat += [sim.bank.p.flatten(), sim.bank.q.flatten(), sim.vo_obs.window.flatten(), sim.vo_obs.lp.flatten()]
        out.append(torch.cat(flat))
    torch.testing.assert_close(out[1], out[0], rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("width", [1, 3, 5, 9])
def test_sparse_rows_are_the_eager_ones(width):
    """The channel magnitudes' products (both parts of the complex node voltages) and the
    inverter averages as :class:`derbench.rowwise.SparseRows` computes them, for widths below
    and above torch's vector lanes (its inner sums change order there); a row alone has the
    bits it has in the batch."""
    from derbench.rowwise import SparseRows

    g = _gen(7)
    n, nodes, k = 6, 40, 23
    m = torch.zeros(nodes, k, dtype=F64)
    for c in range(k):  # ``width`` nonzeros per column (the first column has fewer)
        rows = torch.randperm(nodes, generator=g)[: max(1, width - (c == 0))]
        m[rows, c] = torch.randn(len(rows), dtype=F64, generator=g)
    rows_m = SparseRows(m)
    v = torch.complex(torch.randn(n, nodes, dtype=F64, generator=g), torch.randn(n, nodes, dtype=F64, generator=g))
    kern = fused.kernels()
    eager = rows_m(torch.view_as_real(v).transpose(1, 2).reshape(2 * n, -1)).view(n, 2, -1)
    _close(kern.channels(v, rows_m), eager)
    wide = torch.randn(n, nodes + 5, dtype=F64, generator=g)  # (more columns than the matrix reads)
    _close(kern.rows(wide, rows_m), rows_m(wide[:, :nodes]))
    assert torch.equal(kern.rows(wide[2:3], rows_m), kern.rows(wide, rows_m)[2:3])  # a row alone
    with pytest.raises(ValueError, match=r"\[n, >= 40\]"):
        kern.rows(wide[:, : nodes // 4], rows_m)


def test_kernels_keep_no_tables_of_matrices_gone():
    """The kernels' check of a SparseRows' tables lives on the matrix, so a simulator's tables
    go with it (a process-wide cache kept them: with IEEE 8500's 555 MiB index view, every env
    an evaluation made and dropped stayed in memory)."""
    import gc
    import weakref

    from derbench.rowwise import SparseRows

    g, kern = _gen(5), fused.kernels()
    m = SparseRows(torch.randn(12, 4, dtype=F64, generator=g) * (torch.rand(12, 4, generator=g) < 0.3))
    x = torch.randn(3, 12, dtype=F64, generator=g)
    _close(kern.rows(x, m), m(x))
    _close(kern.rows(x, m), m(x))  # (checked, then cached)
    tables = weakref.ref(m.index), weakref.ref(m.weight)
    del m
    gc.collect()
    assert tables[0]() is None and tables[1]() is None


def _inputs_case(n=7, nl=9, nu=5, length=40, seed=3):
    g = _gen(seed)
    return SimpleNamespace(
        start=torch.tensor([-60, -3, 0, 5, 20, 39, 100][:n]), profile_length=length,
        load_base=torch.rand(n, nl, dtype=F64, generator=g) * 100, load_shape=torch.rand(length, nl, dtype=F64, generator=g),
        load_q_ratio=torch.rand(nl, dtype=F64, generator=g), pv_base=torch.rand(n, nu, dtype=F64, generator=g) * 50,
        pv_shape=torch.rand(length, nu, dtype=F64, generator=g),
    )


@pytest.mark.parametrize("freeze", [False, True])
def test_inputs_are_the_eager_ones(freeze):
    """``FeederSimulator._inputs`` (loads, their kvar, available PV at each row's profile
    second) through the kernel, rows clamped at both ends of the profile included."""
    sim = _inputs_case()
    sim.cfg = SimpleNamespace(freeze_profile=freeze, warmup_s=10)
    t = torch.tensor([0, -10, 3, -5, 9, 30, 0])  # (start + 10 + t: -50, -3, 13, 10, 39, 79, 110)
    sim._fused = None
    want = FeederSimulator._inputs(sim, t)
    sim._fused = fused.kernels()
    got = FeederSimulator._inputs(sim, t)
    for a, b in zip(want, got, strict=True):
        assert torch.equal(a, b) and b.is_contiguous()
    assert torch.equal(got[2][0], sim.pv_base[0] * sim.pv_shape[0])  # clamped below
    assert torch.equal(got[2][6], sim.pv_base[6] * sim.pv_shape[-1])  # and above
    alone = sim._fused.inputs(sim.start[3:4], None if freeze else t[3:4], 10, 40, sim.load_base[3:4],
                              sim.load_shape, sim.load_q_ratio, sim.pv_base[3:4], sim.pv_shape)
    for a, b in zip(got, alone, strict=True):
        assert torch.equal(a[3:4], b)
    with pytest.raises(ValueError, match=r"load_shape must be .* shape \(41, 9\)"):
        sim._fused.inputs(sim.start, t, 10, 41, sim.load_base, sim.load_shape, sim.load_q_ratio,
                          sim.pv_base, sim.pv_shape)


@pytest.mark.parametrize("freeze", [False, True])
def test_power_rows_are_the_eager_ones(freeze):
    """``FusedSecond.power``: the torch backend's ``cat([load_kw, p.sum(1), load_kvar,
    q.sum(1)], -1)`` and the available PV, with signed zeros and cancelling parts."""
    sim, k = _inputs_case(), fused.kernels()
    sim.cfg = SimpleNamespace(freeze_profile=freeze, warmup_s=10)
    t = torch.tensor([0, -10, 3, -5, 9, 30, 0])
    g = _gen(8)
    p, q = torch.randn(7, 2, 5, dtype=F64, generator=g), torch.randn(7, 2, 5, dtype=F64, generator=g)
    p[0, :, :2], q[1, 0, 0], q[1, 1, 0] = -0.0, 0.0, -0.0
    p[2, 0, 1], p[2, 1, 1] = 1e300, -1e300
    sim._fused = None
    kw, kvar, pav = FeederSimulator._inputs(sim, t)
    want = torch.cat([kw, p.sum(1), kvar, q.sum(1)], dim=-1)
    got, got_pav = k.power(sim.start, None if freeze else t, 10, 40, sim.load_base, sim.load_shape, sim.load_q_ratio,
                           sim.pv_base, sim.pv_shape, p, q)
    _close(got, want, rtol=0.0, atol=0.0)  # (two-term sums: exact, up to the sign of a zero)
    assert torch.equal(got_pav, pav) and got[2, 9 + 1] == 0.0  # (cancelling parts)
    # a non-contiguous bank output is read as its contiguous copy
    got2, _ = k.power(sim.start, None if freeze else t, 10, 40, sim.load_base, sim.load_shape, sim.load_q_ratio,
                      sim.pv_base, sim.pv_shape, p.transpose(0, 1).contiguous().transpose(0, 1), q)
    assert torch.equal(got2, got)
    with pytest.raises(ValueError, match=r"p must be .* shape \(7, 2, 5\)"):
        k.power(sim.start, t, 10, 40, sim.load_base, sim.load_shape, sim.load_q_ratio, sim.pv_base, sim.pv_shape,
                p[:, :, :4], q)


def test_pick_is_the_gather():
    """``FusedSecond.pick``: each row's entry of a complex matrix, as ``gather``; an index
    outside the columns is refused before anything is read."""
    g, k = _gen(9), fused.kernels()
    v = torch.randn(6, 11, dtype=torch.complex128, generator=g)
    index = torch.tensor([0, 10, 3, 3, 7, 1])
    assert torch.equal(k.pick(v, index), v.gather(1, index.view(-1, 1)).squeeze(1))
    with pytest.raises(IndexError, match="outside"):
        k.pick(v, torch.tensor([0, 11, 3, 3, 7, 1]))
    with pytest.raises(ValueError, match="index"):
        k.pick(v, index.int())


def test_run_clock_is_the_eager_one():
    """The run loop's active mask, its count and ``t`` / ``done_s`` advanced by it."""
    g, k = _gen(4), fused.kernels()
    for _ in range(5):
        done_s, remaining = torch.randint(0, 4, (9,), generator=g), torch.randint(0, 4, (9,), generator=g)
        failed = torch.rand(9, generator=g) > 0.7
        t = torch.randint(-20, 20, (9,), generator=g)
        active, on = k.tick(done_s, remaining, failed)
        want = (done_s < remaining) & ~failed
        assert torch.equal(active, want) and on == int(want.sum())
        t_e, d_e = t + want.long(), done_s + want.long()
        k.advance(active, t, done_s)
        assert torch.equal(t, t_e) and torch.equal(done_s, d_e)
    with pytest.raises(ValueError, match="failed"):
        k.tick(done_s, remaining, failed.long())


def test_persistent_tensors_are_checked_again_when_they_change():
    """The wrappers check a persistent tensor (here the VI index table) once, and again as
    soon as another tensor or size comes."""
    vmag, n_mon, imb, vo = _stats_case(4)
    k = fused.kernels()
    k.stats(vmag, n_mon, imb, vo)
    with pytest.raises(ValueError, match="imb_index must be a contiguous torch.int64"):
        k.stats(vmag, n_mon, imb.int(), vo)
    with pytest.raises(ValueError, match=r"imb_index .*\(not contiguous\)"):
        k.stats(vmag, n_mon, imb.T.contiguous().T, vo)
    want = _eager_stats(vmag, n_mon, imb[:2], vo)
    for a, b in zip(want, k.stats(vmag, n_mon, imb[:2].contiguous(), vo), strict=True):
        _close(a, b)
    # state passed back as returned skips its checks; any other tensor is checked
    obs, bank = DeviceOscillationObserver(2, 4, compiled=True), InverterBank(2, 4, compiled=True)
    v = torch.ones(2, 4, dtype=F64)
    for _ in range(2):
        obs.step(v)
        bank.step(v, v, v)
    obs.psi = obs.psi.float()
    with pytest.raises(ValueError, match="psi must be a contiguous torch.float64"):
        obs.step(v)
    bank.q = bank.q[:, :, :2]
    with pytest.raises(ValueError, match=r"q must be .* shape \(2, 2, 4\)"):
        bank.step(v, v, v)
