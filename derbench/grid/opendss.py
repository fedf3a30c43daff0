"""OpenDSS backend: one OpenDSS context per scenario, solved with ``opendssdirect.py``.

The hot loop sets all loads' and PV dummy loads' kW/kvar with one AltDSS batch call each,
using ``SetterFlags.AvoidFullRecalc``: the elements' primitive admittances are left as they
are and OpenDSS's injection-current iteration reaches the new operating point (the converged
voltages agree with a full rebuild to the solver tolerance), which avoids rebuilding and
refactoring the system Y matrix every simulated second (model-facts.md: ~127 us vs ~28 us on
IEEE 37).
"""

from __future__ import annotations

import numpy as np
import opendssdirect
import torch
from dss import SetterFlags

from derbench.grid.backend import PowerFlowBackend
from derbench.grid.feeder import PV_PREFIX, Feeder, compile_circuit, set_tap

_FLAGS = SetterFlags.AvoidFullRecalc


class _Context:
    """One compiled circuit with fast handles for the hot loop."""

    def __init__(self, feeder: Feeder, tolerance: float, max_iterations: int):
        self.ctx = opendssdirect.NewContext()
        compile_circuit(self.ctx, feeder.manifest)
        dsspy = self.ctx.to_dss_python()
        dsspy.AdvancedTypes = True  # voltages as one complex numpy array
        self.circuit = dsspy.ActiveCircuit
        self.solution = self.circuit.Solution
        self.solution.Tolerance = tolerance
        self.solution.MaxIterations = max_iterations
        self.batch = self.ctx.to_altdss().Load.batch()
        names = [n.lower() for n in self.batch.Name]
        wanted = list(feeder.load_names) + [PV_PREFIX + n for n in feeder.manifest.loads]
        if sorted(names) != sorted(wanted):
            raise RuntimeError("the OpenDSS load list differs from the feeder's")
        # values are given in feeder order (loads, then inverters); the batch wants its order
        self.order = np.asarray([wanted.index(n) for n in names]) if names != wanted else None
        nodes = [n.lower() for n in self.circuit.AllNodeNames]
        if nodes != feeder.node_names:
            raise RuntimeError("OpenDSS node order differs between contexts")

    def solve(self, kw: np.ndarray, kvar: np.ndarray) -> tuple[np.ndarray, bool]:
        if self.order is not None:
            kw, kvar = kw[self.order], kvar[self.order]
        self.batch._set_kW(kw, _FLAGS)
        self.batch._set_kvar(kvar, _FLAGS)
        self.solution.Solve()
        return self.circuit.AllBusVolts, bool(self.solution.Converged)


class OpenDSSBackend(PowerFlowBackend):
    """``n`` OpenDSS contexts, solved one after another."""

    name = "opendss"

    def __init__(
        self,
        feeder: Feeder,
        n: int,
        *,
        tolerance: float = 1e-6,
        max_iterations: int = 100,
    ):
        super().__init__(feeder, n)
        self._contexts = [_Context(feeder, tolerance, max_iterations) for _ in range(n)]
        self._v = np.zeros((n, len(feeder.node_names)), dtype=np.complex128)
        for i, c in enumerate(self._contexts):
            self._v[i] = c.circuit.AllBusVolts

    def set_taps(self, rows: torch.Tensor, taps: torch.Tensor) -> None:
        regs = self.feeder.regulators
        if taps.shape != (len(rows), len(regs)):
            raise ValueError(f"taps must have shape {(len(rows), len(regs))}, got {tuple(taps.shape)}")
        for r, row_taps in zip(rows.tolist(), taps.tolist(), strict=True):
            ctx = self._contexts[r].ctx
            for reg, steps in zip(regs, row_taps, strict=True):
                set_tap(ctx, reg.transformer, reg.winding, int(steps))

    def solve(self, load_kw, load_kvar, inv_kw, inv_kvar, rows=None):
        kw = torch.cat([load_kw, inv_kw], dim=-1).to(torch.float64).cpu().numpy()
        kvar = torch.cat([load_kvar, inv_kvar], dim=-1).to(torch.float64).cpu().numpy()
        rows_list = range(self.n) if rows is None else rows.tolist()
        converged = np.ones(self.n, dtype=bool)
        for r in rows_list:
            v, ok = self._contexts[r].solve(kw[r], kvar[r])
            if ok and np.all(np.isfinite(v)):
                self._v[r] = v
            else:
                converged[r] = False
        return torch.from_numpy(self._v.copy()), torch.from_numpy(converged)

    def close(self) -> None:
        self._contexts.clear()
