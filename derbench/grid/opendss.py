"""OpenDSS backend: one OpenDSS context per scenario, solved with ``opendssdirect.py``.

The hot loop sets all loads' and PV dummy loads' kW/kvar with one AltDSS batch call each,
using ``SetterFlags.AvoidFullRecalc``: the elements' primitive admittances are left as they
are and OpenDSS's injection-current iteration reaches the new operating point (the converged
voltages agree with a full rebuild to the solver tolerance), which avoids rebuilding and
refactoring the system Y matrix every simulated second (model-facts.md: ~127 us vs ~28 us on
IEEE 37).

History-free episodes: OpenDSS starts each solve from the node voltages it solved last, so a
context's results depend on everything it solved before. ``reset`` writes the voltages of the
compiled base case back into OpenDSS's solution vector (``NodeV``, through
``YMatrix.GetVPointer``); that vector is the only solver state carried from one solve to the
next here (see ``docs/powerflow.md``, "History-free episodes").
"""

from __future__ import annotations

import numpy as np
import torch
from dss import SetterFlags

from derbench.grid.backend import PowerFlowBackend
from derbench.grid.dsscontext import owned_context
from derbench.grid.feeder import PV_PREFIX, Feeder, compile_circuit, set_tap

_FLAGS = SetterFlags.AvoidFullRecalc
_WHOLE_MATRIX = 2  # OpenDSS's BuildYMatrix option (1: series elements only)


class _Context:
    """One compiled circuit with fast handles for the hot loop."""

    def __init__(self, feeder: Feeder, tolerance: float, max_iterations: int):
        self.ctx, self.close = owned_context(self)  # freed with this object, or at close()
        compile_circuit(self.ctx, feeder.manifest)
        dsspy = self.ctx.to_dss_python()
        dsspy.AdvancedTypes = True  # voltages as one complex numpy array
        self.circuit = dsspy.ActiveCircuit
        self.solution = self.circuit.Solution
        self.solution.Tolerance = tolerance
        self.solution.MaxIterations = max_iterations
        # Iteration 1's convergence test compares against the magnitudes of the previous
        # solve (VMagSaved, not settable); with at least 2 iterations its verdict is unused.
        self.solution.MinIterations = 2
        self._ymatrix, self._ffi = dsspy.YMatrix, dsspy._api_util.ffi
        self._nodev0 = bytes(self._node_voltages())  # the base case, restored by ``reset``
        batch = self.ctx.to_altdss().Load.batch()
        names = [n.lower() for n in batch.Name]
        wanted = list(feeder.load_names) + [PV_PREFIX + n for n in feeder.manifest.loads]
        if sorted(names) != sorted(wanted):
            raise RuntimeError("the OpenDSS load list differs from the feeder's")
        # Values come in feeder order (loads, then inverters); the batch wants its own order.
        self.order = np.asarray([wanted.index(n) for n in names])
        nodes = [n.lower() for n in self.circuit.AllNodeNames]
        if nodes != feeder.node_names:
            raise RuntimeError("OpenDSS node order differs between contexts")
        # The batch setter, called directly: persistent buffers, no per-call conversions.
        # (AltDSS's public ``batch._set_kW(values, flags)`` does the same with more overhead.)
        self._batch = batch  # keeps the element pointer list alive
        self._lib = batch._lib
        self._ptr, self._cnt = batch._get_ptr_cnt()
        self._kw = np.zeros(len(names))
        self._kvar = np.zeros(len(names))
        ffi = batch._api_util.ffi
        self._kw_ptr = ffi.cast("double*", ffi.from_buffer(self._kw.data))
        self._kvar_ptr = ffi.cast("double*", ffi.from_buffer(self._kvar.data))
        self._set = self._lib.BatchOperation_Set
        # 1-based property indices of Load.kW / Load.kvar, as the batch API numbers them.
        self.ctx.Loads.First()
        props = [p.lower() for p in self.ctx.Element.AllPropertyNames()]
        self._KW, self._KVAR = props.index("kw") + 1, props.index("kvar") + 1
        # Their compiled values: ``reset`` rebuilds the loads' primitive admittances from them.
        self._kw0, self._kvar0 = np.empty(len(names)), np.empty(len(names))  # (feeder order)
        self._kw0[self.order], self._kvar0[self.order] = batch.kW.to_array(), batch.kvar.to_array()

    def _node_voltages(self):
        """OpenDSS's own solution vector NodeV (ground + nodes, complex, Y order), as a
        writable buffer; fetched anew each time as a Y rebuild may reallocate it."""
        n = self.circuit.NumNodes + 1
        return self._ffi.buffer(self._ymatrix.GetVPointer(), 16 * n)

    def reset(self) -> None:
        """Back to the compiled state: the system Y rebuilt now with every load's primitive
        admittance at its compiled kW / kvar (a Y rebuild recomputes invalid Yprims at the
        loads' present values, so otherwise Y would depend on the kW of whatever solve
        triggered it, e.g. after a tap change), then the base-case voltages."""
        self._set_powers(self._kw0, self._kvar0, 0)  # flags 0: invalidate the loads' Yprims
        self._ymatrix.BuildYMatrixD(_WHOLE_MATRIX, False)  # (False: keep NodeV's allocation)
        self._node_voltages()[:] = self._nodev0

    def _set_powers(self, kw: np.ndarray, kvar: np.ndarray, flags) -> None:
        """Every load's kW / kvar (feeder order: loads, then PV dummy loads), batch calls."""
        np.take(kw, self.order, out=self._kw)
        np.take(kvar, self.order, out=self._kvar)
        lib = self._lib
        lib.Batch_Float64Array(self._ptr, self._cnt, self._KW, self._set, self._kw_ptr, flags)
        lib.Batch_Float64Array(self._ptr, self._cnt, self._KVAR, self._set, self._kvar_ptr, flags)

    def solve(self, kw: np.ndarray, kvar: np.ndarray) -> tuple[np.ndarray, bool]:
        self._set_powers(kw, kvar, _FLAGS)
        self.solution.Solve()
        return self.circuit.AllBusVolts, self.solution.Converged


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
        self._v0 = self._v.copy()

    def reset(self, rows: torch.Tensor) -> None:
        for r in rows.tolist():
            self._contexts[r].reset()
        self._v[rows.cpu().numpy()] = self._v0[rows.cpu().numpy()]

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
        ok = np.zeros(self.n, dtype=bool)
        solved = np.zeros(self.n, dtype=bool)
        v_new = np.empty_like(self._v)
        for r in rows_list:
            v_new[r], ok[r] = self._contexts[r].solve(kw[r], kvar[r])
            solved[r] = True
        ok &= np.isfinite(v_new).all(axis=1) | ~solved
        good = solved & ok
        self._v[good] = v_new[good]
        return torch.from_numpy(self._v.copy()), torch.from_numpy(ok | ~solved)

    def close(self) -> None:
        for c in self._contexts:
            c.close()
        self._contexts.clear()
