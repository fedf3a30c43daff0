"""The batch-vectorised solve of SuperLU's factors (:mod:`derbench.grid.sparse_solve`, used by
``TorchBackend(solver="sparse", compiled=True)``) against ``SuperLU.solve``: the same solutions up to
rounding on the feeders' sparse networks, and the same power flows through the backend."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from derbench.grid import sparse_solve
from derbench.grid.feeder import load_feeder
from derbench.grid.sparse_solve import BatchLU
from derbench.grid.torch_backend import TorchBackend

from ._workloads import points, tap_settings

pytestmark = pytest.mark.skipif(not sparse_solve.available(), reason="no C compiler to build the sparse solve")


def compare(ref: TorchBackend, fast: TorchBackend, solves, rel: float = 1e-12) -> float:
    """The same ``(inputs, rows)`` solves on both backends: the same convergence flags and
    iteration counts, node voltages within ``rel``; returns the largest relative difference."""
    worst = 0.0
    for k, (inputs, rows) in enumerate(solves):
        vr, okr = ref.solve(*inputs, rows=rows)
        vf, okf = fast.solve(*inputs, rows=rows)
        assert okf.tolist() == okr.tolist(), f"solve {k}: convergence flags differ"
        assert fast.iterations == ref.iterations, f"solve {k}: {fast.iterations} vs {ref.iterations} iterations"
        assert vf.is_contiguous()
        worst = max(worst, float(((vf - vr).abs() / vr.abs()).max()))
        assert worst <= rel, f"solve {k}: relative voltage difference {worst:.2e}"
    return worst


def network(name: str, n: int = 1) -> TorchBackend:
    return TorchBackend(load_feeder(name, regulator="fixed"), n, solver="sparse")


def rel_diff(x: np.ndarray, ref: np.ndarray) -> float:
    """Largest difference per right-hand side relative to that side's largest value."""
    return float((np.abs(x - ref).max(axis=0) / np.abs(ref).max(axis=0)).max())


@pytest.mark.parametrize("name", ["ieee13", "ieee123"])
def test_superlu_convention(name):
    """``Pr A Pc = L U`` with the permutation matrices BatchLU assumes."""
    red = network(name)._net.reduced
    lu, n = red.lu, red.lu.shape[0]
    pr = sp.csc_matrix((np.ones(n), (lu.perm_r, np.arange(n))))
    pc = sp.csc_matrix((np.ones(n), (np.arange(n), lu.perm_c)))
    assert abs(pr @ red.y @ pc - lu.L @ lu.U).max() <= 1e-14 * abs(red.y).max()


@pytest.mark.parametrize("name", ["ieee13", "ieee123"])
@pytest.mark.parametrize("m", [1, 5, 32])
def test_equals_superlu(name, m):
    lu = network(name)._net.reduced.lu
    n = lu.shape[0]
    rng = np.random.default_rng(m)
    b = rng.standard_normal((n, m)) + 1j * rng.standard_normal((n, m))
    x = BatchLU(lu).solve(b)
    assert x.shape == (n, m) and x.flags.c_contiguous and x.dtype == np.complex128
    assert rel_diff(x, lu.solve(b)) <= 1e-12


def test_layouts_and_vector():
    """Column-major, complex64 and 1-D right-hand sides; repeated calls reuse the workspace."""
    lu = network("ieee123")._net.reduced.lu
    n = lu.shape[0]
    rng = np.random.default_rng(7)
    b = rng.standard_normal((n, 9)) + 1j * rng.standard_normal((n, 9))
    blu = BatchLU(lu)
    ref = lu.solve(b)
    for arg in (np.asfortranarray(b), b, b.astype(np.complex64)):
        tol = 1e-12 if arg.dtype == np.complex128 else 1e-5
        assert rel_diff(blu.solve(arg), ref) <= tol
    assert rel_diff(blu.solve(b[:, 3])[:, None], ref[:, 3:4]) <= 1e-12


def test_backend_batch_solve_only():
    """Only the solve replaced (no fused elementwise loops): the same flags, iteration counts
    and node voltages to rounding, with per-row taps (the regulator nodes read from ``x``)."""
    f = load_feeder("ieee123", regulator="fixed")
    n = 24
    ref, fast = (TorchBackend(f, n, solver="sparse", tolerance=1e-9) for _ in range(2))
    fast._net.batch_lu = BatchLU(fast._net.reduced.lu)
    taps = tap_settings(f, n, seed=2)
    for tb in (ref, fast):
        tb.set_taps(torch.arange(n), taps)
    worst = compare(ref, fast, [(points(f, n, seed), None) for seed in range(3)])
    print(f"\nieee123 sparse, per-row taps: BatchLU vs SuperLU, max relative |dV| {worst:.1e}")


def test_fused_backend_ieee123():
    """``TorchBackend(solver="sparse", compiled=True)`` (BatchLU and the fused loops) against the
    default sparse backend: three warm-started solves of 48 rows and one of a subset."""
    f = load_feeder("ieee123", regulator="fixed")
    n = 48
    assert TorchBackend(f, 1, solver="sparse", compiled=True)._net.batch_lu is not None
    assert TorchBackend(f, 1, solver="sparse")._net.batch_lu is None
    solves = [(points(f, n, seed), None) for seed in range(3)] + [(points(f, n, 3, 0.2, 1.5), torch.arange(0, n, 5))]
    ref, fast = (TorchBackend(f, n, solver="sparse", tolerance=1e-9, compiled=compiled) for compiled in (False, True))
    worst = compare(ref, fast, solves)
    print(f"\nieee123 sparse: fused (BatchLU) vs default, max relative |dV| {worst:.1e}")


@pytest.mark.slow
def test_equals_superlu_ieee8500():
    lu = network("ieee8500")._net.reduced.lu
    n = lu.shape[0]
    rng = np.random.default_rng(0)
    b = rng.standard_normal((n, 32)) + 1j * rng.standard_normal((n, 32))
    assert rel_diff(BatchLU(lu).solve(b), lu.solve(b)) <= 1e-13
