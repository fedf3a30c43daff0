"""The compiled engine's tap-controlled solve (:mod:`derbench.grid.fused_solve`, one C call per
solve, IEEE 37 under tap control) against the torch engine's eager iteration: the same rows
converge, and node voltages agree within the solver's tolerance, solve after solve, with
damping, region refreshes, compaction and unsolvable rows exercised. Within the compiled
engine a row's bits do not depend on its batch."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from derbench.grid import fused_solve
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


# Node voltages of the two engines agree to this share of the base voltage: the solves stop
# at a relative step of TOL, so their accepted iterates differ by about that much.
AGREE = {"float64": 1e-7, "float32": 1e-3}


class Counts:
    """The compiled solve's damping halvings, refreshed entries and compactions, summed."""

    def __init__(self, tb: TorchBackend):
        self.halvings = self.refreshes = self.start_refreshes = self.compactions = 0
        self.converged = []
        solve = tb._fused_solve.solve

        def counted(*args, **kw):
            result = solve(*args, **kw)
            c = tb._fused_solve.counts.tolist()
            self.halvings += c[0]
            self.refreshes += c[1] + c[2]
            self.start_refreshes += c[1]
            self.compactions += c[3]
            self.converged.append(result[0].clone())
            return result

        tb._fused_solve.solve = counted


def pair(feeder, n, **kw):
    """A compiled-engine backend (the whole solve in C, counted) and a torch-engine one."""
    compiled, eager = TorchBackend(feeder, n, solver="dense", compiled=True, **kw), TorchBackend(feeder, n, solver="dense", **kw)
    assert compiled._fused_solve is not None and eager._fused_solve is None
    return compiled, eager, Counts(compiled)


def run_both(backends, solves, dtype, taps=None):
    """The same ``(inputs, rows)`` solves (``taps``: ``{solve index: (rows, taps)}`` set before
    it) on both engines; asserts the same converged rows and node voltages within AGREE."""
    compiled, eager, counts = backends
    for k, (inputs, rows) in enumerate(solves):
        if taps and k in taps:
            for tb in (compiled, eager):
                tb.set_taps(*taps[k])
        vc, okc = compiled.solve(*inputs, rows=rows)
        ve, oke = eager.solve(*inputs, rows=rows)
        assert torch.equal(okc, oke), f"solve {k}: converged rows {okc.tolist()} vs {oke.tolist()}"
        scale = ve.abs().amax()
        gap = float(((vc - ve).abs() / scale)[okc].amax()) if bool(okc.any()) else 0.0
        assert gap <= AGREE[dtype], f"solve {k}: node voltages differ by {gap:.2e} of the largest"
        assert abs(compiled.iterations - eager.iterations) <= 2, (k, compiled.iterations, eager.iterations)
    return counts


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("n", [16, 96])
def test_compiled_solve_agrees_with_eager(ieee37, n, dtype):
    """Warm-started solves of rows on five tap settings with harsh loads (regions change, rows
    damp; B = 96: finished rows leave the batch), some rows moving taps, a partial batch, rows
    that cannot be solved (loads x6..x100, a NaN; B = 96: after a compaction) and the solve
    after them (whose start re-reads the failed rows' tables)."""
    backends = pair(ieee37, n, tolerance=TOL[dtype], dtype=dtype, max_iterations=60)
    solves = [(points(ieee37, n, seed), None) for seed in range(3)]
    solves.append((points(ieee37, n, 3, 0.2, 2.5), torch.arange(1, n, 3)))  # (only these rows solve)
    solves.append((unsolvable(points(ieee37, n, 4), [1, 7, 9], nan_row=2), None))
    solves.append((points(ieee37, n, 5), None))
    solves.append((unsolvable(points(ieee37, n, 6), [0, 4], scale=6.0), torch.arange(0, n, 2)))
    solves.append((points(ieee37, n, 7), None))
    taps = {0: (torch.arange(n), control_taps(ieee37, n, seed=1)),
            2: (torch.arange(0, n, 4), control_taps(ieee37, len(range(0, n, 4)), seed=2))}
    counts = run_both(backends, solves, dtype, taps)
    compiled = backends[0]
    assert len(compiled._slots) >= 5
    failed = [not bool(ok.all()) for ok in counts.converged]
    assert failed[4] and not failed[0]
    print(f"\nB={n} {dtype}: {counts.halvings} halvings, {counts.refreshes} refreshes ({counts.start_refreshes} at"
          f" the start), {counts.compactions} compactions")
    assert counts.halvings > 0 and counts.refreshes > 0 and counts.start_refreshes > 0
    assert counts.compactions > 0 if n >= 64 else counts.compactions == 0


def test_compiled_solve_rows_that_never_converge(ieee37):
    """No row accepted (the last iterate is kept), and every row non-finite (the stop at the
    8th iteration), as the eager iteration decides them."""
    n = 6
    backends = pair(ieee37, n, tolerance=1e-9, max_iterations=20)
    base = points(ieee37, n, 0, 0.5, 1.5)
    solves = [(unsolvable(base, list(range(n)), nan_row=3), None), (base, None)]
    kw, kvar, pkw, pkvar = (x.clone() for x in base)
    kw[:, 0] = math.nan
    solves += [((kw, kvar, pkw, pkvar), None), (base, None)]
    compiled, eager, counts = backends
    iterations = []
    for k in range(len(solves)):
        run_both(backends, solves[k : k + 1], "float64")
        assert compiled.iterations == eager.iterations or k % 2 == 1
        iterations.append(compiled.iterations)
    ok = counts.converged
    assert not bool(ok[0].any()) and bool(ok[1].all()) and not bool(ok[2].any())
    assert iterations[0] == 20 and iterations[2] == 8


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_compiled_solve_row_is_batch_independent(ieee37, dtype):
    """A row's solution has the same bits alone (B = 1) as in a batch whose other rows sit on
    other settings, take longer, damp and leave at other iterations."""
    n = 20
    taps = control_taps(ieee37, n, seed=3)
    inputs = points(ieee37, n, seed=7, lo=0.1, hi=2.8)
    batch = TorchBackend(ieee37, n, solver="dense", tolerance=TOL[dtype], compiled=True, dtype=dtype)
    batch.set_taps(torch.arange(n), taps)
    v_batch, ok_batch = batch.solve(*inputs)
    assert bool(ok_batch.all())
    for r in (0, 6, 13, 19):
        alone = TorchBackend(ieee37, 1, solver="dense", tolerance=TOL[dtype], compiled=True, dtype=dtype)
        alone.set_taps(torch.arange(1), taps[r : r + 1])
        v, ok = alone.solve(*(x[r : r + 1] for x in inputs))
        assert bool(ok.all()) and same(v[0], v_batch[r]), f"row {r}: alone and in the batch differ"


def test_fused_solve_checks_its_arguments(ieee37):
    """The kernel called directly: its node voltages are ``v0 - FusedStep.gather_mm(J, X)``;
    wrong dtypes, shapes, layouts and setting indices are refused."""
    tb = TorchBackend(ieee37, 3, solver="dense", compiled=True)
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
