"""``TorchBackend(compiled=True)`` (the fused C loops of :mod:`derbench.grid.fused`) against the
eager iteration: the same convergence flags, the same iteration counts and the same node
voltages up to rounding, solve after solve (warm starts, region refreshes, damping,
compaction of finished rows, per-row taps, rows that cannot be solved, partial batches)."""

from __future__ import annotations

import math

import pytest
import torch

from derbench.grid import damping, fused
from derbench.grid.feeder import load_feeder
from derbench.grid.torch_backend import TorchBackend

from ._workloads import control_taps, points, tap_settings

pytestmark = pytest.mark.skipif(not fused.available(), reason="no C compiler to build the fused step")

FEEDERS = ("ieee13", "ieee37", "ieee123")
REL = 1e-12  # largest relative node-voltage difference accepted (float64)


def max_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).abs() / b.abs()).max())


@pytest.fixture
def halvings(monkeypatch):
    """Counts the damping halvings of every backend (the tests must exercise damping)."""
    count = [0]
    halve = damping.Damping._halve

    def counted(self, rows):
        count[0] += int(rows.sum())
        return halve(self, rows)

    monkeypatch.setattr(damping.Damping, "_halve", counted)
    return count


def compare(feeder, n, solves, *, taps=None, rel=REL, iterations=0, **kw):
    """Solve the same sequence on an eager and a fused backend; returns the largest relative
    voltage difference. ``solves``: ``(inputs, rows)`` pairs; ``iterations``: how many
    iterations the two may differ by (0: equal)."""
    eager, fast = TorchBackend(feeder, n, **kw), TorchBackend(feeder, n, compiled=True, **kw)
    if taps is not None:
        for tb in (eager, fast):
            tb.set_taps(torch.arange(n), taps)
    worst = 0.0
    for k, (inputs, rows) in enumerate(solves):
        ve, oke = eager.solve(*inputs, rows=rows)
        vf, okf = fast.solve(*inputs, rows=rows)
        assert okf.tolist() == oke.tolist(), f"solve {k}: convergence flags differ"
        assert abs(fast.iterations - eager.iterations) <= iterations, \
            f"solve {k}: {fast.iterations} vs {eager.iterations} iterations"
        worst = max(worst, max_rel(vf, ve))
        assert worst <= rel, f"solve {k}: relative voltage difference {worst:.2e}"
    return worst


@pytest.mark.parametrize("name", FEEDERS)
def test_fused_equals_eager_dense(name, halvings):
    """Four warm-started solves of 96 rows (regions change, rows damp, finished rows leave the
    batch), then one with unsolvable rows (loads x100, a NaN) and one of a subset of rows."""
    f = load_feeder(name)  # (IEEE 37: its tap-controlled regulator, one network per row)
    n = 96
    solves = [(points(f, n, seed), None) for seed in range(4)]
    kw, kvar, pkw, pkvar = points(f, n, 4)
    kw[1], kvar[1] = kw[1] * 100, kvar[1] * 100
    kw[2, 0] = math.nan
    solves.append(((kw, kvar, pkw, pkvar), None))
    rows = torch.arange(0, n, 3)
    solves.append((points(f, n, 5, 0.2, 1.5), rows))  # (inputs for every row; only `rows` solve)
    taps = None if f.regulator_control is not None else tap_settings(f, n, seed=1)
    worst = compare(f, n, solves, taps=taps, solver="dense", tolerance=1e-9)
    print(f"\n{name}: fused vs eager, max relative |dV| {worst:.1e}")
    assert halvings[0] > 0


def test_fused_equals_eager_tap_control(halvings):
    """IEEE 37, regulator under tap control, rows on five tap settings (the fused path's
    ``gather_mm`` over the stacked settings against the eager per-row ``bmm``): the same flags
    and iteration counts, voltages within 1e-12 relative, also after some rows move taps."""
    f = load_feeder("ieee37")
    assert f.regulator_control is not None
    n = 96
    eager, fast = (TorchBackend(f, n, solver="dense", tolerance=1e-9, compiled=compiled) for compiled in (False, True))
    worst = 0.0
    for k, seed in enumerate(range(5)):
        if k in (0, 3):  # new settings for all rows, then for a third of them
            rows = torch.arange(n) if k == 0 else torch.arange(1, n, 3)
            taps = control_taps(f, len(rows), seed=10 + k)
            for tb in (eager, fast):
                tb.set_taps(rows, taps)
        rows = torch.arange(0, n, 2) if k == 4 else None
        inputs = points(f, n, seed)
        ve, oke = eager.solve(*inputs, rows=rows)
        vf, okf = fast.solve(*inputs, rows=rows)
        assert okf.tolist() == oke.tolist(), f"solve {k}: convergence flags differ"
        assert fast.iterations == eager.iterations, f"solve {k}: {fast.iterations} vs {eager.iterations}"
        worst = max(worst, max_rel(vf, ve))
        assert worst <= REL, f"solve {k}: relative voltage difference {worst:.2e}"
    assert len(fast._slots) >= 5 and fast._zbt_table.shape[0] == len(fast._slots)
    print(f"\nieee37 tap control: fused vs eager, max relative |dV| {worst:.1e}")
    assert halvings[0] > 0


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_fused_tap_control_row_is_batch_independent(dtype):
    """A row's fused solution under tap control has the same bits whether it is solved alone
    (B = 1) or in a batch whose other rows sit on other tap settings (and leave the batch at
    other iterations): the per-row product reads only that row's setting, in a fixed order."""
    f = load_feeder("ieee37")
    n = 24
    tol = 1e-9 if dtype == "float64" else 1e-6
    taps = control_taps(f, n, seed=3)
    assert len({tuple(t) for t in taps.tolist()}) >= 4
    inputs = points(f, n, seed=7, lo=0.1, hi=2.5)
    batch = TorchBackend(f, n, solver="dense", tolerance=tol, compiled=True, dtype=dtype)
    batch.set_taps(torch.arange(n), taps)
    v_batch, ok_batch = batch.solve(*inputs)
    assert bool(ok_batch.all())
    for r in (0, 5, 11, 23):
        alone = TorchBackend(f, 1, solver="dense", tolerance=tol, compiled=True, dtype=dtype)
        alone.set_taps(torch.arange(1), taps[r:r + 1])
        v, ok = alone.solve(*(x[r:r + 1] for x in inputs))
        assert bool(ok.all())
        assert torch.equal(v[0], v_batch[r]), f"row {r}: alone and in the batch differ"
    # The same row in a bigger batch with other settings before it in the tables.
    big = TorchBackend(f, 2 * n, solver="dense", tolerance=tol, compiled=True, dtype=dtype)
    big.set_taps(torch.arange(2 * n), torch.cat([taps.flip(0), taps]))
    v_big, _ = big.solve(*(torch.cat([x.flip(0), x]) for x in inputs))
    assert torch.equal(v_big[n:], v_batch) and torch.equal(v_big[:n], v_batch.flip(0))


def test_gather_mm_matches_bmm():
    """``gather_mm`` on random data against ``base + bmm(j, M[sel])``; a row alone gives the
    same bits as in the batch; contraction sizes that are not multiples of 4 (the unrolling);
    setting indices outside the table, or not one per row, refused."""
    gen = torch.Generator().manual_seed(1)
    for dtype, cdtype, rel in ((torch.float64, torch.complex128, 1e-12), (torch.float32, torch.complex64, 1e-3)):
        step_ = fused.FusedStep(dtype)
        for nb, nc in ((32, 32), (33, 117), (3, 5)):
            m = torch.randn(4, nb, nc, dtype=cdtype, generator=gen)
            j = torch.randn(19, nb, dtype=cdtype, generator=gen)
            base = torch.randn(19, nc, dtype=cdtype, generator=gen) + 10  # (no cancellation)
            sel = torch.randint(0, 4, (19,), generator=gen)
            table = step_.table(m)
            out = step_.gather_mm(j, table, sel, base)
            ref = base + torch.bmm(j.unsqueeze(1), m[sel]).squeeze(1)
            assert max_rel(out, ref) <= rel
            assert max_rel(step_.gather_mm(j, table, sel) + base, ref) <= rel
            for r in (0, 7, 18):
                assert torch.equal(step_.gather_mm(j[r:r + 1], table, sel[r:r + 1], base[r:r + 1])[0], out[r])
    with pytest.raises(TypeError):
        fused.FusedStep(torch.float64).gather_mm(j, table, sel)  # (a float32 table)
    for bad in (torch.tensor([0, 4] * 9 + [0]), torch.full((19,), -1), sel[:5]):  # (4 matrices; 5 of 19 rows)
        with pytest.raises(IndexError, match="sel"):
            step_.gather_mm(j, table, bad)


@pytest.mark.parametrize("name", ["ieee13", "ieee37"])
def test_fused_equals_eager_sparse(name, halvings):
    f = load_feeder(name, regulator="fixed")
    n = 64
    solves = [(points(f, n, seed, 0.05, 4.0), None) for seed in range(3)]  # (up to 4x: it damps)
    compare(f, n, solves, solver="sparse", tolerance=1e-9)
    assert halvings[0] > 0


def test_fused_float32():
    """complex64 iteration: the same flags, voltages within float32 rounding. IEEE 37 is under
    tap control, where the fused path's per-row product (``gather_mm``) sums in another order
    than ``torch.bmm``: at tolerance 1e-6, ~10x float32's rounding noise, a row's last step can
    land on either side of it, so the slowest row's count may differ by one."""
    f = load_feeder("ieee37")
    n = 64
    worst = compare(f, n, [(points(f, n, seed, 0.2, 2.0), None) for seed in range(3)], rel=1e-5,
                    iterations=1, solver="dense", tolerance=1e-6, dtype="float32")
    print(f"\nieee37 float32: fused vs eager, max relative |dV| {worst:.1e}")


def test_kernels_match_eager_ops():
    """The two loops on random data against the eager expressions they replace."""
    gen = torch.Generator().manual_seed(0)
    b, nb = 37, 29  # (not multiples of the vector width)
    u = torch.complex(torch.randn(b, nb, generator=gen, dtype=torch.float64) + 3,
                      torch.randn(b, nb, generator=gen, dtype=torch.float64))
    vm2 = (u * u.conj()).real
    abc = torch.randn(b, 3, 2, nb, generator=gen, dtype=torch.float64)
    step_ = fused.FusedStep(torch.float64)
    inv = torch.rsqrt(vm2).unsqueeze(1)
    y = torch.addcmul(abc[:, 0], torch.addcmul(abc[:, 1], abc[:, 2], inv), inv)
    j = torch.complex(y[:, 0], y[:, 1]) * u
    assert max_rel(step_.current(u, vm2, abc), j) <= 1e-15
    new = u + 0.01 * torch.randn(b, nb, generator=gen, dtype=torch.complex128)
    new[3, 4] = math.nan
    prev = torch.rand(b, generator=gen, dtype=torch.float64) * 1e-4
    lo2, hi2 = torch.full((b, nb), 9.0, dtype=torch.float64), torch.full((b, nb), 11.0, dtype=torch.float64)
    beta = torch.where(torch.rand(b, 1, generator=gen) < 0.5, 0.25, 1.0).to(torch.float64)
    for bt in (None, beta):
        err2, done, grow, nxt, vm2n, stale, flags = step_.check(new, u, vm2, prev, lo2, hi2, 1e-5, bt)
        s = new - u
        e = ((s * s.conj()).real / vm2).amax(dim=-1)
        ref_nxt = new if bt is None else torch.where(bt < 1.0, torch.addcmul(u, s, bt.to(u.dtype)), new)
        ref_vm2 = (ref_nxt * ref_nxt.conj()).real
        torch.testing.assert_close(err2, e, rtol=0, atol=0, equal_nan=True)
        assert done.tolist() == (e <= 1e-5).tolist() and grow.tolist() == (e > prev).tolist()
        torch.testing.assert_close(nxt, ref_nxt, rtol=0, atol=0, equal_nan=True)
        torch.testing.assert_close(vm2n, ref_vm2, rtol=0, atol=0, equal_nan=True)
        assert stale.tolist() == ((ref_vm2 <= lo2) | (ref_vm2 > hi2)).tolist()
        assert flags == (bool(done.any()), bool(grow.any()), bool(stale.any()))
        assert math.isnan(float(err2[3]))


def test_fuse_is_cpu_only():
    with pytest.raises(ValueError, match="CPU"):
        TorchBackend(load_feeder("ieee13"), 1, device="cuda", compiled=True)


def test_the_compiled_engine_turns_the_backend_kernels_on():
    """``make_env(backend="compiled")`` turns the torch backend's kernels on, ``"torch"`` keeps
    them off; an old ``compiled=True`` maps to "compiled" and is refused beside OpenDSS. (The
    episode it gives, bit for bit the eager one on both tasks: tests/der/test_fused_second.py.)"""
    from derbench import make_env
    from derbench.algos.config import paper_config

    for engine in ("torch", "compiled"):
        env = make_env("ieee37", batch_size=4, seed=0, backend=engine, scenarios="train")
        assert env.backend_name == engine
        assert env.sim.backend._fused is not None if engine == "compiled" else env.sim.backend._fused is None
    assert make_env("ieee37", batch_size=1, backend="torch", fuse=True).backend_name == "compiled"
    with pytest.raises(ValueError, match="torch backend"):
        make_env("ieee13", batch_size=1, backend="opendss", fuse=True)
    assert paper_config("adam-ars", "oscillation", backend="torch", env={"fuse": True}).backend == "compiled"
