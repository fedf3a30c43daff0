"""Torch backend: the unbalanced three-phase power flow of a whole batch as tensor operations.

The network is linear and fixed (its admittance matrix ``Y`` without the loads, read once
from OpenDSS, ``derbench.grid.ybus``); loads and inverters are voltage-dependent currents
drawn through their branches (``derbench.grid.loadmodels``). With ``D`` the branch-node
incidence, ``Zb = D Y^-1 D^T`` and ``U0 = D V0`` the no-load branch voltages, the power flow is
the fixed point (Z-bus iteration)

    U = U0 - Zb J(U),    J_b(U) = (A_b + B_b / |U_b| + C_b / |U_b|^2) U_b

solved for every scenario of the batch at once: a handful of elementwise operations and one
``[b, Nb] x [Nb, Nb]`` matmul per iteration (``A, B, C``: the loads' admittance coefficients,
fixed while no load changes voltage region; every iterate is checked and the tables of a load
that changed region are re-read before the next step). A scenario stops when the largest
relative change of a branch voltage is at most ``tolerance`` (OpenDSS's criterion); then every
node voltage follows as ``V = V0 - X J`` (``X = Y^-1 D^T``). It warm-starts from each
scenario's last converged solution. ``docs/powerflow.md`` has the equations and their sources.

Regulators with fixed taps (``set_taps`` at reset): a scenario whose taps differ from the
manifest's gets an exact low-rank correction of the default network
(:func:`derbench.grid.ybus.tap_update`: ``Y`` re-extracted from OpenDSS once per distinct
setting, the change applied per scenario with the Woodbury identity), so scenarios with
different taps still run in one batch. A regulator under tap control (one ganged regulator,
at most 33 settings, taps moving inside the episode) gets one exact network per setting
instead: IEEE 37's near-ideal regulator (XHL 0.01 %) makes the Woodbury system too
ill-conditioned (condition ~1e12, errors up to 2e-6 pu). Each row then carries its setting's
``Zb`` and ``X`` (``[n, Nb, Nb]``, ``[n, Nb, N]``; IEEE 37: Nb = 32) and iterates with a
batched matrix product, so a row's bits never depend on the settings of the other rows
(with ``compiled=True``: one compiled product over a table of the distinct settings' matrices and
a per-row index into it, :meth:`derbench.grid.fused.FusedStep.gather_mm`, the same property
without streaming a matrix copy per row; the whole solve, iteration loop included, is then one
C call, :mod:`derbench.grid.fused_solve`).

Large feeders (``solver="sparse"``, chosen by ``"auto"`` on the CPU from ``SPARSE_MIN_BRANCHES``
load branches: IEEE 8500) skip the dense ``Zb`` and ``X``: every iteration solves the sparse
factors of ``Y + D^T diag(y_ref) D`` for all rows, ``y_ref`` being the loads' base-case
admittances, so the iteration carries only each load's deviation from them (as OpenDSS does
with its loads' nominal admittances); the node voltages are one more solve, of the accepted
currents, instead of the ``[b, Nb] x [Nb, n]`` product.
"""

from __future__ import annotations

import numpy as np
import torch

from derbench.grid.backend import PowerFlowBackend
from derbench.grid.feeder import Feeder
from derbench.grid.fixed_point import FixedPoint
from derbench.grid.fused import FusedStep
from derbench.grid.fused_solve import FusedSolve
from derbench.grid.loadmodels import LoadModels
from derbench.grid.network import Network
from derbench.grid.ybus import NetworkExtractor, reduce_network, reference_admittances, tap_update

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_COMPLEX = {torch.float32: torch.complex64, torch.float64: torch.complex128}
SOLVERS = ("auto", "dense", "sparse")
SPARSE_MIN_BRANCHES = 500  # "auto" factorises feeders with at least this many load branches


class TorchBackend(FixedPoint, PowerFlowBackend):
    """``n`` scenarios of ``feeder`` solved together (see the module docstring).

    Args:
        feeder: the compiled feeder.
        n: scenarios.
        device: where the tensors live (``"cpu"``, ``"cuda"``).
        tolerance: largest relative branch-voltage change of the accepted iteration.
        max_iterations: iterations before a scenario is reported non-converged.
        dtype: ``torch.float64`` (default) or ``torch.float32`` (also as a string): the
            precision of the iteration (complex64 arithmetic); the node voltages are rebuilt
            on the float64 no-load voltages and returned as complex128. Use a tolerance of at
            least ``1e-6`` in float32.
        solver: ``"dense"`` (the ``[b, Nb] x [Nb, Nb]`` products), ``"sparse"`` (one sparse
            factorisation of the network with the loads' base-case admittances folded in,
            solved for all rows at every iteration; CPU, fixed taps) or ``"auto"``: sparse on
            the CPU for feeders with at least ``SPARSE_MIN_BRANCHES`` load branches and no
            regulator under tap control, dense otherwise.
        compiled: the compiled engine's power flow (CPU only): the elementwise part of every
            iteration (load currents, step size, damping, region check) as two C loops
            (:mod:`derbench.grid.fused`, built when the package is installed) instead of ~16
            eager ops, the same iterates up to rounding (tests/grid/test_fused.py); pays
            where the eager ops' dispatch dominates (small batches), not where the matrix
            products do. Under tap control the whole solve is one C call
            (:mod:`derbench.grid.fused_solve`, within the solver's tolerance of the eager
            one, tests/grid/test_fused_solve.py). With
            ``solver="sparse"`` it also solves the factors with a compiled batch-vectorised
            substitution (:mod:`derbench.grid.sparse_solve`) instead of SuperLU's solve; the
            same results up to rounding (tests/grid/test_sparse_solve.py).
    """

    name = "torch"

    def __init__(
        self,
        feeder: Feeder,
        n: int,
        *,
        device: torch.device | str = "cpu",
        tolerance: float = 1e-6,
        max_iterations: int = 100,
        dtype: torch.dtype | str = torch.float64,
        solver: str = "auto",
        compiled: bool = False,
    ):
        super().__init__(feeder, n)
        dtype = _DTYPES.get(dtype, dtype) if isinstance(dtype, str) else dtype
        if dtype not in _COMPLEX:
            raise ValueError(f"dtype must be float32 or float64, got {dtype!r}")
        if tolerance <= 0 or max_iterations < 1:
            raise ValueError("tolerance must be > 0 and max_iterations >= 1")
        if dtype == torch.float32 and tolerance < 1e-6:
            raise ValueError(
                f"float32 cannot resolve a relative voltage change of {tolerance:g} "
                "(its rounding noise is ~1e-7): use tolerance >= 1e-6 or float64"
            )
        self.device = dev = torch.device(device)
        control = feeder.regulator_control is not None
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if solver == "sparse" and dev.type != "cpu":
            raise ValueError(f"solver='sparse' runs on the CPU (SciPy's SuperLU), not on {dev}: use solver='dense'")
        if solver == "sparse" and control:
            raise ValueError(
                f"feeder {feeder.name}: solver='sparse' does not support a regulator under tap control "
                "(one factorisation per tap setting and row); use solver='dense'"
            )
        if compiled and dev.type != "cpu":
            raise ValueError(f"compiled=True runs on the CPU (C loops on the tensors' storage), not on {dev}")
        self.dtype, self.cdtype = dtype, _COMPLEX[dtype]
        self._fused = FusedStep(dtype) if compiled else None
        self.tolerance, self.max_iterations = float(tolerance), int(max_iterations)
        self.iterations = 0  # iterations of the last solve

        self._extractor = ex = NetworkExtractor(feeder)
        self.loads = loads = ex.loads
        self.models = LoadModels(loads, device=dev, dtype=dtype)
        self.n_branches = loads.n_branches
        if solver == "auto":
            solver = "sparse" if dev.type == "cpu" and not control and self.n_branches >= SPARSE_MIN_BRANCHES else "dense"
        self.solver = solver
        y, v0 = ex.network()
        y_ref = None
        if solver == "sparse":  # the base-case loads inside Y; the inverters' PV dummies at zero
            kw = np.concatenate([feeder.load_kw, np.zeros(feeder.n_inverters)])
            kvar = np.concatenate([feeder.load_kvar, np.zeros(feeder.n_inverters)])
            y_ref = reference_admittances(loads, kw, kvar)
        reduced = reduce_network(y, v0, loads, ex.regulator_nodes, dense=solver == "dense", y_ref=y_ref)
        self._net = Network(reduced, loads, device=dev, cdtype=self.cdtype, batch_solve=compiled and solver == "sparse")
        self._updates: dict[tuple[int, ...], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self._row_taps = None  # per-row (K^T, U0, V0) once some row leaves the default taps
        # Tap control: one exact network per setting, and each row's copy of its matrices.
        self._nets = None
        # compiled=True: instead of per-row matrix copies, the stacked tables of the distinct
        # settings' -Zb^T and X^T (FusedStep.table, in the order the settings were first met)
        # and each row's index into them (FusedStep.gather_mm reads only those S matrices).
        self._sel = self._slots = self._zbt_table = self._xt_table = None
        # ... and the whole dense solve there is one C call (FusedSolve).
        self._fused_solve = None
        if feeder.regulator_control is not None:
            self._nets = {ex.default_taps: self._net}
            net = self._net
            keys = ("u0", "neg_zbt", "xt", "v0_64") if not compiled else ("u0", "v0_64")
            self._row_net = {k: getattr(net, k).expand(n, *getattr(net, k).shape).clone() for k in keys}
            if compiled:
                self._slots = {ex.default_taps: 0}
                self._zbt_table, self._xt_table = FusedStep.table([net.neg_zbt]), FusedStep.table([net.xt])
                self._sel = torch.zeros(n, dtype=torch.int64, device=dev)
                self._fused_solve = FusedSolve(self.models)

        # State: the last converged solution of every row (initially OpenDSS's base case) and
        # its loads' coefficient tables, valid while the branch magnitudes stay in (lo, hi].
        v_base = torch.as_tensor(ex.v_base_case, dtype=torch.complex128, device=dev)
        u_base = torch.as_tensor(loads.incidence(len(feeder.node_names)) @ ex.v_base_case, device=dev)
        self._v = v_base.expand(n, -1).clone()
        self._u = u_base.to(self.cdtype).expand(n, -1).clone()
        tables, lo, hi = self.models.slot_tables(self._u[:1].abs())
        self._tables = tables.expand(n, *tables.shape[1:]).clone()
        self._lo, self._hi = lo.expand(n, -1).clone(), hi.expand(n, -1).clone()
        self._initial = (self._u[0].clone(), self._v[0].clone(), tables[0], lo[0], hi[0])  # for ``reset``
        self._arange, self._arange_cpu = torch.arange(n, device=dev), torch.arange(n, device="cpu")

    # -- regulator taps --------------------------------------------------------------------
    def _update(self, taps: tuple[int, ...]):
        """``(K^T, U0, V0)`` of a tap setting (cached; zero ``K`` for the default)."""
        if taps not in self._updates:
            net, c = self._net, lambda x: torch.as_tensor(x, device=self.device)  # noqa: E731
            if taps == self._extractor.default_taps:
                m = len(net.reduced.nodes)
                k_t = torch.zeros(m, m, dtype=torch.complex128, device=self.device)
                self._updates[taps] = (k_t, net.u0, net.v0_64)
            else:
                y, _ = self._extractor.network(taps)
                up = tap_update(net.reduced, y, self.loads)
                self._updates[taps] = (c(up.k.T), c(up.u0).to(self.cdtype), c(up.v0))
        return self._updates[taps]

    def _network(self, taps: tuple[int, ...]) -> Network:
        """The exact network of a tap setting (tap control; cached)."""
        if taps not in self._nets:
            y, v0 = self._extractor.network(taps)
            reduced = reduce_network(y, v0, self.loads, self._extractor.regulator_nodes)
            self._nets[taps] = net = Network(reduced, self.loads, device=self.device, cdtype=self.cdtype)
            if self._slots is not None:  # (fused: the new setting joins the tables)
                self._slots[taps] = len(self._slots)
                self._zbt_table = torch.cat([self._zbt_table, FusedStep.table([net.neg_zbt])])
                self._xt_table = torch.cat([self._xt_table, FusedStep.table([net.xt])])
        return self._nets[taps]

    def set_taps(self, rows: torch.Tensor, taps: torch.Tensor) -> None:
        regs = self.feeder.regulators
        if taps.shape != (len(rows), len(regs)):
            raise ValueError(f"taps must have shape {(len(rows), len(regs))}, got {tuple(taps.shape)}")
        settings = [tuple(int(t) for t in row) for row in taps.tolist()]
        if self._nets is not None:
            for r, setting in zip(rows.tolist(), settings, strict=True):
                net = self._network(setting)
                for k, store in self._row_net.items():
                    store[r] = getattr(net, k)
                if self._sel is not None:
                    self._sel[r] = self._slots[setting]
            return
        default = self._extractor.default_taps
        if self._row_taps is None:
            if all(s == default for s in settings):
                return
            k_t, u0, v0 = self._update(default)
            self._row_taps = [x.expand(self.n, *x.shape).clone() for x in (k_t, u0, v0)]
        parts = [self._update(s) for s in settings]
        rows = rows.to(self.device)
        for store, values in zip(self._row_taps, zip(*parts, strict=True), strict=True):
            store[rows] = torch.stack(values)

    def warm_start(self, v_nodes: torch.Tensor, rows: torch.Tensor | None = None) -> None:
        """Start the next solve of ``rows`` (all when None) from the complex node voltages
        ``v_nodes`` (``[len(rows), n_nodes]`` volts, e.g. another solver's solution); they are
        also what those rows report until they next converge."""
        rows = self._arange if rows is None else rows.to(self.device)
        v = v_nodes.to(self.device, torch.complex128)
        d = self.loads.incidence(len(self.feeder.node_names))
        u = torch.as_tensor((d @ v.cpu().numpy().T).T).to(self.device, self.cdtype)
        tables, lo, hi = self.models.slot_tables(u.abs())
        self._v = self._v.clone()  # (the caller may hold the tensor returned last time)
        self._u[rows], self._v[rows] = u, v
        self._tables[rows], self._lo[rows], self._hi[rows] = tables, lo, hi

    def reset(self, rows: torch.Tensor) -> None:
        """Start ``rows`` again from the base case they were built with (history-free)."""
        rows = rows.to(self.device)
        u, v, tables, lo, hi = self._initial
        self._v = self._v.clone()  # (the caller may hold the tensor returned last time)
        self._u[rows], self._v[rows] = u, v
        self._tables[rows], self._lo[rows], self._hi[rows] = tables, lo, hi

    # -- the solve -------------------------------------------------------------------------
    def solve(self, load_kw, load_kvar, inv_kw, inv_kvar, rows=None):
        """``(V, converged)``; ``all_converged`` keeps whether every solved row converged."""
        v, ok, self.all_converged = self.solve_power(torch.cat([load_kw, inv_kw, load_kvar, inv_kvar], dim=-1), rows)
        return v, ok

    def solve_power(self, power, rows=None):
        """:meth:`solve` from the loads' and the inverters' powers in one matrix: ``[n, 2 (L +
        N)]``, the loads' kW, the inverters' kW, the loads' kvar, the inverters' kvar; returns
        ``(V, converged, bool(converged.all()))``."""
        power = power.to(self.device, self.dtype)
        if rows is not None and len(rows) == self.n and bool((rows.cpu() == self._arange_cpu).all()):
            rows = None  # every row, in order: no gathers and scatters
        dev, net = self.device, self._net
        whole = rows is None
        if not whole:
            rows = rows.to(dev)
            power = power.index_select(0, rows)
        state = [self._u, self._tables, self._lo, self._hi]
        taps = self._row_taps
        if taps is not None:
            state += taps
        elif self._sel is not None:  # per-row settings (tap control, fused): indices into the tables
            state += [self._row_net["u0"], self._sel, self._row_net["v0_64"]]
        elif self._nets is not None:  # per-row networks (tap control)
            state += [self._row_net[k] for k in ("u0", "neg_zbt", "xt", "v0_64")]
        if not whole:
            state = [x.index_select(0, rows) for x in state]
        u, tables, lo, hi = state[:4]
        k_t = zbt = xt = sel = None
        if taps is not None:
            k_t, u0, v0 = state[4:]
        elif self._sel is not None:
            u0, sel, v0 = state[4:]
        elif self._nets is not None:
            u0, zbt, xt, v0 = state[4:]
        else:
            u0, v0 = net.u0, net.v0_64
        kernel = sel is not None  # (tap control, compiled: never with k_t or a sparse network)
        if kernel:  # (tap control, fused: the weights, the whole iteration and V in one C call)
            ok, u, _, v, changed, self.iterations, all_ok = self._fused_solve.solve(
                power, u, tables, lo, hi, u0, v0, sel, self._zbt_table, self._xt_table, self.tolerance**2,
                self.max_iterations)
        else:
            ok, u, j, changed = self._iterate(u, self.models.weights(power), tables, lo, hi, u0, k_t, zbt)
            v = v0 - self._drop(j, k_t, xt).to(torch.complex128)
            all_ok = bool(ok.all())
        if whole and all_ok:
            self._u, self._v = u, v  # (tables were updated in place)
            return v, ok if kernel else torch.ones_like(ok), True  # (the kernel's flags: a new tensor, all True)
        converged = torch.ones(self.n, dtype=torch.bool, device=dev)
        good = self._arange[ok] if whole else rows[ok]
        self._v = self._v.clone()  # (the caller may hold the tensor returned last time)
        self._u[good], self._v[good] = u[ok], v[ok]
        if changed and not whole:
            self._tables[good], self._lo[good], self._hi[good] = tables[ok], lo[ok], hi[ok]
        converged[self._arange[~ok] if whole else rows[~ok]] = False
        return self._v, converged, all_ok  # (never written in place afterwards)
