"""The whole-solve kernel (:mod:`derbench.grid.fused_solve`, ``TorchBackend(fuse=True)`` on
IEEE 37 under tap control) against the per-iteration fused loop it replaces: bit for bit the
same ``_iterate`` results (flags, accepted iterates and currents, also of the rows that did not
converge), iteration counts, node voltages and carried state (iterate, tables, bounds), solve
after solve, with damping, region refreshes, compaction and unsolvable rows exercised."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from derbench.grid import damping, fused_solve
from derbench.grid.feeder import load_feeder
from derbench.grid.torch_backend import TorchBackend

from ._workloads import control_taps, points

pytestmark = pytest.mark.skipif(not fused_solve.available(), reason="no C compiler to build the fused solve")

TOL = {"float64": 1e-9, "float32": 1e-6}


@pytest.fixture(scope="module")
def ieee37():
    f = load_feeder("ieee37")
    assert f.regulator_control is not None
    return f


def unsolvable(inputs, rows, scale: float = 100.0, nan_row: int | None = None):
    """``inputs`` with the loads of ``rows`` scaled by ``scale`` and a NaN load in ``nan_row``."""
    kw, kvar, pkw, pkvar = (x.clone() for x in inputs)
    kw[rows], kvar[rows] = kw[rows] * scale, kvar[rows] * scale
    if nan_row is not None:
        kw[nan_row, 0] = math.nan
    return kw, kvar, pkw, pkvar


def bits(x: torch.Tensor) -> torch.Tensor:
    """The raw bits of a tensor (NaNs compare by their spelling)."""
    if x.is_complex():
        x = torch.view_as_real(x)
    return x.contiguous().view({8: torch.int64, 4: torch.int32, 1: torch.uint8}[x.element_size()])


def same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(bits(a), bits(b))


class Recorder:
    """Records the ``(converged, U, J, changed)`` of a backend's iteration (the per-iteration
    loop's ``_iterate``, or the whole-solve kernel's), cloned, and its damping halvings and
    refreshed (row, branch) entries (counted in ``Damping`` and ``_refresh``, or the kernel's
    ``counts``)."""

    def __init__(self, tb: TorchBackend, monkeypatch):
        self.tb, self.out, self.halvings, self.refreshes, self.compactions = tb, [], 0, 0, 0
        self.start_refreshes = 0  # (whole solve: entries re-read before the first iteration)
        whole = tb._whole_solve
        iterate = tb._fused_solve.solve if whole else tb._iterate

        def recorded(*args, **kw):
            result = iterate(*args, **kw)
            picked = (result[0], result[1], result[2], result[4]) if whole else result
            self.out.append(tuple(x.clone() if torch.is_tensor(x) else x for x in picked))
            if whole:
                counts = tb._fused_solve.counts.tolist()
                self.halvings, self.refreshes = self.halvings + counts[0], self.refreshes + counts[1] + counts[2]
                self.start_refreshes += counts[1]
                self.compactions += counts[3]
            return result

        if whole:
            tb._fused_solve.solve = recorded
            tb._iterate = None  # (not called on this path)
        else:
            refresh = tb._refresh

            def counted(st, stale, vm2):
                self.refreshes += int(stale.sum())
                return refresh(st, stale, vm2)

            tb._iterate, tb._refresh = recorded, counted
            halve = damping.Damping._halve

            def halved(damp, rows):
                self.halvings += int(rows.sum())
                return halve(damp, rows)

            monkeypatch.setattr(damping.Damping, "_halve", halved)


def pair(feeder, n, monkeypatch, **kw):
    """A whole-solve backend and a per-iteration fused one, with their recorders."""
    whole, loop = (TorchBackend(feeder, n, solver="dense", fuse=True, **kw) for _ in range(2))
    loop._whole_solve = False
    assert whole._fused_solve is not None
    return (whole, Recorder(whole, monkeypatch)), (loop, Recorder(loop, monkeypatch))


def run_same(backends, solves, taps=None):
    """The same ``(inputs, rows)`` solves (``taps``: ``{solve index: (rows, taps)}`` set before
    it) on both backends; asserts bit-identical results and state after every solve."""
    (whole, rw), (loop, rl) = backends
    for k, (inputs, rows) in enumerate(solves):
        if taps and k in taps:
            for tb in (whole, loop):
                tb.set_taps(*taps[k])
        vw, okw = whole.solve(*inputs, rows=rows)
        vl, okl = loop.solve(*inputs, rows=rows)
        assert whole.iterations == loop.iterations, f"solve {k}: {whole.iterations} vs {loop.iterations} iterations"
        for a, b, what in zip(rw.out[-1], rl.out[-1], ("converged", "U", "J", "changed"), strict=True):
            assert (same(a, b) if torch.is_tensor(a) else a == b), f"solve {k}: _iterate's {what} differ"
        assert same(okw, okl) and same(vw, vl), f"solve {k}: solve's results differ"
        for name in ("_u", "_v", "_tables", "_lo", "_hi"):
            assert same(getattr(whole, name), getattr(loop, name)), f"solve {k}: {name} differs"
    assert rw.halvings == rl.halvings and rw.refreshes == rl.refreshes
    return rw


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("n", [16, 96])
def test_whole_solve_equals_per_iteration(ieee37, monkeypatch, n, dtype):
    """Warm-started solves of rows on five tap settings with harsh loads (regions change, rows
    damp; B = 96: finished rows leave the batch), some rows moving taps, a partial batch, rows
    that cannot be solved (loads x6..x100, a NaN; B = 96: after a compaction) and the solve
    after them (whose start re-reads the failed rows' tables)."""
    backends = pair(ieee37, n, monkeypatch, tolerance=TOL[dtype], dtype=dtype, max_iterations=60)
    solves = [(points(ieee37, n, seed), None) for seed in range(3)]
    solves.append((points(ieee37, n, 3, 0.2, 2.5), torch.arange(1, n, 3)))  # (only these rows solve)
    solves.append((unsolvable(points(ieee37, n, 4), [1, 7, 9], nan_row=2), None))
    solves.append((points(ieee37, n, 5), None))
    solves.append((unsolvable(points(ieee37, n, 6), [0, 4], scale=6.0), torch.arange(0, n, 2)))
    solves.append((points(ieee37, n, 7), None))
    taps = {0: (torch.arange(n), control_taps(ieee37, n, seed=1)),
            2: (torch.arange(0, n, 4), control_taps(ieee37, len(range(0, n, 4)), seed=2))}
    rec = run_same(backends, solves, taps)
    whole, _ = backends[0]
    assert len(whole._slots) >= 5
    failed = [not bool(out[0].all()) for out in rec.out]
    assert failed[4] and not failed[0]
    print(f"\nB={n} {dtype}: {rec.halvings} halvings, {rec.refreshes} refreshes ({rec.start_refreshes} at the"
          f" start), {rec.compactions} compactions")
    assert rec.halvings > 0 and rec.refreshes > 0 and rec.start_refreshes > 0
    assert rec.compactions > 0 if n >= 64 else rec.compactions == 0
    ok, u = rec.out[4][:2]  # (B = 96: rows still iterating after a compaction that never converge report 0)
    assert bool((u[~ok] == 0).all(-1).any()) == (n >= 64)


def test_whole_solve_rows_that_never_converge(ieee37, monkeypatch):
    """No row accepted (the last iterate is returned), and every row non-finite (the stop at
    the 8th iteration); bit for bit as the per-iteration loop."""
    n = 6
    backends = pair(ieee37, n, monkeypatch, tolerance=1e-9, max_iterations=20)
    base = points(ieee37, n, 0, 0.5, 1.5)
    solves = [(unsolvable(base, list(range(n)), nan_row=3), None), (base, None)]
    kw, kvar, pkw, pkvar = (x.clone() for x in base)
    kw[:, 0] = math.nan
    solves += [((kw, kvar, pkw, pkvar), None), (base, None)]
    (whole, rec), (loop, _) = backends
    iterations = []
    for k in range(len(solves)):
        run_same(backends, solves[k : k + 1])
        iterations.append(whole.iterations)
    assert not bool(rec.out[0][0].any()) and bool(rec.out[1][0].all()) and not bool(rec.out[2][0].any())
    assert iterations[0] == 20 and iterations[2] == 8


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_whole_solve_row_is_batch_independent(ieee37, dtype):
    """A row's solution has the same bits alone (B = 1) as in a batch whose other rows sit on
    other settings, take longer, damp and leave at other iterations."""
    n = 20
    taps = control_taps(ieee37, n, seed=3)
    inputs = points(ieee37, n, seed=7, lo=0.1, hi=2.8)
    batch = TorchBackend(ieee37, n, solver="dense", tolerance=TOL[dtype], fuse=True, dtype=dtype)
    batch.set_taps(torch.arange(n), taps)
    v_batch, ok_batch = batch.solve(*inputs)
    assert bool(ok_batch.all())
    for r in (0, 6, 13, 19):
        alone = TorchBackend(ieee37, 1, solver="dense", tolerance=TOL[dtype], fuse=True, dtype=dtype)
        alone.set_taps(torch.arange(1), taps[r : r + 1])
        v, ok = alone.solve(*(x[r : r + 1] for x in inputs))
        assert bool(ok.all()) and same(v[0], v_batch[r]), f"row {r}: alone and in the batch differ"


def test_fused_solve_checks_its_arguments(ieee37):
    """The kernel called directly: its node voltages are ``v0 - FusedStep.gather_mm(J, X)``;
    wrong dtypes, shapes, layouts and setting indices are refused."""
    tb = TorchBackend(ieee37, 3, solver="dense", fuse=True)
    kern, m = tb._fused_solve, tb.models
    power = torch.zeros(3, 2 * m.n_power, dtype=torch.float64)
    args = [power, tb._u, tb._tables.clone(), tb._lo.clone(), tb._hi.clone(), tb._row_net["u0"],
            tb._row_net["v0_64"], tb._sel, tb._zbt_table, tb._xt_table]
    ok, u, j, v, changed, iterations, all_ok = kern.solve(*args, 1e-18, 50)
    assert bool(ok.all()) and all_ok is True and iterations >= 1 and isinstance(changed, bool)
    assert torch.equal(v, tb._row_net["v0_64"] - tb._fused.gather_mm(j, tb._xt_table, tb._sel).to(torch.complex128))
    with pytest.raises(ValueError, match="float64 or float32"):
        fused_solve.FusedSolve(SimpleNamespace(table=torch.zeros(8, 8, dtype=torch.float16), slots=1, n_branches=2))
    with pytest.raises(ValueError, match="load models"):
        fused_solve.FusedSolve(SimpleNamespace(**{**vars(m), "t_low": m.t_low[:, :3]}))

    def call(**changes):
        names = ["power", "u", "tables", "lo", "hi", "u0", "v0", "sel", "zbt", "xt"]
        return kern.solve(*(changes.get(k, a) for k, a in zip(names, args, strict=True)), 1e-18, 50)

    with pytest.raises(TypeError):
        call(zbt=tb._zbt_table.float())
    with pytest.raises(TypeError):  # (the persistent arguments are those checked at the first call)
        call(u=tb._u.to(torch.complex64))
    with pytest.raises(ValueError, match="shapes"):
        call(u=tb._u[:, :31].contiguous())
    with pytest.raises(TypeError):
        call(v0=tb._row_net["v0_64"].to(torch.complex64))
    with pytest.raises(ValueError, match="shapes"):
        call(lo=tb._lo[:2].clone())
    with pytest.raises(ValueError, match="shapes"):
        call(xt=tb._xt_table[:, :5].contiguous())
    with pytest.raises(ValueError, match="shapes"):
        call(power=power[:, 1:])
    with pytest.raises(ValueError, match="contiguous"):
        call(tables=tb._tables.transpose(0, 1).contiguous().transpose(0, 1))
    with pytest.raises(IndexError):
        call(sel=torch.tensor([0, 5, 0]))


def test_start_magnitudes_computed_in_the_kernel(ieee37):
    """The kernel's own ``|U|^2`` of the start (every entry in a full step of torch's
    vectorised complex product) has the bits of ``u * u.conj()`` that it is given otherwise
    (here forced by a lane count that does not divide the entries)."""
    n = 12
    inputs = points(ieee37, n, seed=11, lo=0.1, hi=2.8)
    taps = control_taps(ieee37, n, seed=5)
    results = []
    for lanes in (4, 5):  # (12 x 32 entries: 4 divides them, the kernel computes; 5 does not)
        tb = TorchBackend(ieee37, n, solver="dense", fuse=True)
        tb._fused_solve._lanes = lanes
        tb.set_taps(torch.arange(n), taps)
        results.append([tb.solve(*inputs) for _ in range(3)])  # (later solves start from the last)
    for (va, oka), (vb, okb) in zip(*results, strict=True):
        assert bool(oka.all()) and torch.equal(oka, okb) and same(va, vb)
