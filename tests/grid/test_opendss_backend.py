"""The OpenDSS backend against plain OpenDSS solves of the same operating points."""

import numpy as np
import opendssdirect
import pytest
import torch

from derbench.grid.feeder import PV_PREFIX, compile_circuit, load_feeder
from derbench.grid.opendss import OpenDSSBackend


def reference_voltages(feeder, kw, kvar, pv_kw, pv_kvar):
    """A fresh circuit, loads edited through the command language (full Y rebuild)."""
    ctx = opendssdirect.NewContext()
    compile_circuit(ctx, feeder.manifest)
    for name, p, q in zip(feeder.load_names, kw, kvar):
        ctx.Text.Command(f"edit load.{name} kW={float(p)!r} kvar={float(q)!r}")
    for inv, p, q in zip(feeder.manifest.inverters, pv_kw, pv_kvar):
        ctx.Text.Command(f"edit load.{PV_PREFIX}{inv.load} kW={float(p)!r} kvar={float(q)!r}")
    dsspy = ctx.to_dss_python()
    dsspy.ActiveCircuit.Solution.Tolerance = 1e-12
    dsspy.ActiveCircuit.Solution.MaxIterations = 500
    dsspy.ActiveCircuit.Solution.Solve()
    v = np.array(ctx.Circuit.AllBusVolts()).reshape(-1, 2)
    return v[:, 0] + 1j * v[:, 1]


@pytest.mark.parametrize("name", ["ieee13", "ieee37"])
def test_fast_setters_reach_the_same_operating_point(name):
    f = load_feeder(name)
    rng = np.random.default_rng(0)
    n, L, N = 3, len(f.load_names), f.n_inverters
    backend = OpenDSSBackend(f, n, tolerance=1e-12, max_iterations=500)
    kw = f.load_kw * rng.uniform(0.5, 1.3, (n, L))
    kvar = f.load_kvar * rng.uniform(0.5, 1.3, (n, L))
    pv_kw = -f.load_kw[f.inverter_load_index] * rng.uniform(0, 1, (n, N))
    pv_kvar = f.load_kw[f.inverter_load_index] * rng.uniform(-0.4, 0.4, (n, N))
    t = lambda x: torch.as_tensor(x)  # noqa: E731
    for _ in range(2):  # a second solve from a warm start changes nothing
        v, ok = backend.solve(t(kw), t(kvar), t(pv_kw), t(pv_kvar))
    assert ok.all()
    for r in range(n):
        ref = reference_voltages(f, kw[r], kvar[r], pv_kw[r], pv_kvar[r])
        err = np.abs(f.monitored_voltages(v[r].numpy()) - f.monitored_voltages(ref))
        assert err.max() < 1e-8, f"row {r}: max |dV| = {err.max():.2e} pu"


def test_rows_solve_independently_and_non_convergence_is_per_row():
    f = load_feeder("ieee37")
    backend = OpenDSSBackend(f, 2)
    kw, kvar = torch.as_tensor(f.load_kw).repeat(2, 1), torch.as_tensor(f.load_kvar).repeat(2, 1)
    z = torch.zeros(2, f.n_inverters, dtype=torch.float64)
    v0, ok = backend.solve(kw, kvar, z, z)
    assert ok.all()
    # Row 0 gets an iteration budget it cannot meet: OpenDSS reports it unconverged.
    backend._contexts[0].solution.MaxIterations = 1
    backend._contexts[0].solution.Tolerance = 1e-15
    v1, ok = backend.solve(kw * 1.3, kvar, z, z)
    assert ok.tolist() == [False, True]
    assert torch.equal(v1[0], v0[0])  # the unconverged row keeps its last converged voltages
    assert not torch.equal(v1[1], v0[1])
    # rows not asked for are left alone
    v2, ok = backend.solve(kw * 0.7, kvar, z, z, rows=torch.tensor([1]))
    assert torch.equal(v2[0], v1[0]) and not torch.equal(v2[1], v1[1])
