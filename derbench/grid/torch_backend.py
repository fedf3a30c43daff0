"""Torch backend: the unbalanced three-phase power flow of a whole batch as tensor operations.

The network is linear and fixed (its admittance matrix ``Y`` without the loads, read once
from OpenDSS, ``derbench.grid.ybus``); loads and inverters are voltage-dependent currents
drawn through their branches (``derbench.grid.loadmodels``). With ``D`` the branch-node
incidence, ``Zb = D Y^-1 D^T`` and ``U0 = D V0`` the no-load branch voltages, the power flow is
the fixed point (Z-bus iteration)

    U = U0 - Zb J(U),    J_b(U) = (A_b + B_b / |U_b| + C_b / |U_b|^2) U_b

solved for every scenario of the batch at once: a handful of elementwise operations and one
``[b, Nb] x [Nb, Nb]`` matmul per iteration (``A, B, C``: the loads' admittance coefficients,
fixed while no load changes voltage region). A scenario stops when the largest relative change
of a branch voltage is at most ``tolerance`` (OpenDSS's criterion) *and* its loads are still in
the regions the coefficients assume; then every node voltage follows as ``V = V0 - X J``
(``X = Y^-1 D^T``). It warm-starts from each scenario's last converged solution.

Regulators: taps are fixed inside an episode (``set_taps`` at reset). A scenario whose taps
differ from the manifest's gets an exact low-rank correction of the default network
(:func:`derbench.grid.ybus.tap_update`: ``dY`` and ``V0`` re-extracted from OpenDSS once per
distinct setting, applied per scenario with the Woodbury identity), so scenarios with different
taps still run in one batch.
"""

from __future__ import annotations

import torch

from derbench.grid.backend import PowerFlowBackend
from derbench.grid.feeder import Feeder
from derbench.grid.loadmodels import LoadModels
from derbench.grid.ybus import NetworkExtractor, reduce_network, tap_update

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_COMPLEX = {torch.float32: torch.complex64, torch.float64: torch.complex128}


class _Network:
    """The default tap setting's branch-space model on the backend's device."""

    def __init__(self, reduced, *, device, cdtype):
        c = lambda x: torch.as_tensor(x, dtype=torch.complex128, device=device).to(cdtype).contiguous()  # noqa: E731
        self.reduced = reduced
        self.v0_64 = torch.as_tensor(reduced.v0, dtype=torch.complex128, device=device)
        self.u0 = c(reduced.u0)
        self.neg_zbt = c(-reduced.zb.T)  # U = U0 + J @ neg_zbt (row vectors)
        self.xt = c(reduced.xt)  # V = V0 - J @ xt
        self.q_t, self.p_t, self.zs_t = c(reduced.q.T), c(reduced.p.T), c(reduced.zs.T)


class TorchBackend(PowerFlowBackend):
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
    ):
        super().__init__(feeder, n)
        dtype = _DTYPES.get(dtype, dtype) if isinstance(dtype, str) else dtype
        if dtype not in _COMPLEX:
            raise ValueError(f"dtype must be float32 or float64, got {dtype!r}")
        if tolerance <= 0 or max_iterations < 1:
            raise ValueError("tolerance must be > 0 and max_iterations >= 1")
        self.device = dev = torch.device(device)
        self.dtype, self.cdtype = dtype, _COMPLEX[dtype]
        self.tolerance, self.max_iterations = float(tolerance), int(max_iterations)
        self.iterations = 0  # iterations of the last solve

        self._extractor = ex = NetworkExtractor(feeder)
        self.loads = loads = ex.loads
        self.models = LoadModels(loads, device=dev, dtype=dtype)
        self.n_branches = loads.n_branches
        y, v0 = ex.network()
        self._net = net = _Network(reduce_network(y, v0, loads, ex.regulator_nodes), device=dev, cdtype=self.cdtype)
        self._updates: dict[tuple[int, ...], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self._row_taps = None  # per-row (K^T, U0, V0) once some row leaves the default taps

        # State: the last converged solution of every row (initially OpenDSS's base case) and
        # its loads' coefficient tables, valid while the branch magnitudes stay in (lo, hi].
        v_base = torch.as_tensor(ex.v_base_case, dtype=torch.complex128)
        u_base = torch.as_tensor(loads.incidence(len(feeder.node_names)) @ ex.v_base_case)
        self._v = v_base.to(dev).expand(n, -1).clone()
        self._u = u_base.to(dev, self.cdtype).expand(n, -1).clone()
        tables, lo, hi = self.models.slot_tables(self._u[:1].abs())
        self._tables = tables.expand(n, *tables.shape[1:]).clone()
        self._lo, self._hi = lo.expand(n, -1).clone(), hi.expand(n, -1).clone()
        self._arange, self._arange_cpu = torch.arange(n, device=dev), torch.arange(n)

    # -- regulator taps --------------------------------------------------------------------
    def _update(self, taps: tuple[int, ...]):
        """``(K^T, U0, V0)`` of a tap setting (cached; zero ``K`` for the default)."""
        if taps not in self._updates:
            net, c = self._net, lambda x: torch.as_tensor(x, device=self.device)  # noqa: E731
            if taps == self._extractor.default_taps:
                m = len(net.reduced.nodes)
                k_t = torch.zeros(m, m, dtype=self.cdtype, device=self.device)
                self._updates[taps] = (k_t, net.u0, net.v0_64)
            else:
                y, v0 = self._extractor.network(taps)
                up = tap_update(net.reduced, y, v0, self.loads)
                self._updates[taps] = (c(up.k.T).to(self.cdtype), c(up.u0).to(self.cdtype), c(up.v0))
        return self._updates[taps]

    def set_taps(self, rows: torch.Tensor, taps: torch.Tensor) -> None:
        regs = self.feeder.regulators
        if taps.shape != (len(rows), len(regs)):
            raise ValueError(f"taps must have shape {(len(rows), len(regs))}, got {tuple(taps.shape)}")
        settings = [tuple(int(t) for t in row) for row in taps.tolist()]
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

    # -- the solve -------------------------------------------------------------------------
    def solve(self, load_kw, load_kvar, inv_kw, inv_kvar, rows=None):
        dev, net = self.device, self._net
        power = torch.cat([load_kw, inv_kw, load_kvar, inv_kvar], dim=-1).to(dev, self.dtype)
        if rows is not None and len(rows) == self.n and bool((rows.cpu() == self._arange_cpu).all()):
            rows = None  # every row, in order: no gathers and scatters
        whole = rows is None
        if not whole:
            rows = rows.to(dev)
            power = power.index_select(0, rows)
        w = self.models.weights(power)
        state = [self._u, self._tables, self._lo, self._hi]
        taps = self._row_taps
        if taps is not None:
            state += taps
        if not whole:
            state = [x.index_select(0, rows) for x in state]
        u, tables, lo, hi = state[:4]
        k_t, u0, v0 = state[4:] if taps is not None else (None, net.u0, net.v0_64)
        ok, u, j, changed = self._iterate(u, w, tables, lo, hi, u0, k_t)
        drop = j @ net.xt
        if k_t is not None:
            drop = drop - torch.bmm((j @ net.q_t).unsqueeze(1), k_t).squeeze(1) @ net.zs_t
        v = v0 - drop.to(torch.complex128)
        converged = torch.ones(self.n, dtype=torch.bool, device=dev)
        if whole and bool(ok.all()):
            self._u, self._v = u, v  # (tables were updated in place)
        else:
            good = self._arange[ok] if whole else rows[ok]
            self._u[good], self._v[good] = u[ok], v[ok]
            if changed and not whole:
                self._tables[good], self._lo[good], self._hi[good] = tables[ok], lo[ok], hi[ok]
            converged[self._arange[~ok] if whole else rows[~ok]] = False
        return self._v.clone(), converged

    def _iterate(self, u, w, tables, lo, hi, u0, k_t):
        """Z-bus fixed point from the branch voltages ``u`` (``[b, Nb]``) for slot weights
        ``w``, starting with the coefficient ``tables`` valid for ``|u|`` in ``(lo, hi]``;
        ``u0``: no-load branch voltages (``[Nb]``, or ``[b, Nb]`` with per-row taps), ``k_t``:
        the per-row tap corrections (``[b, m, m]``) or None.

        A row whose step grows (the undamped map is not contracting there, e.g. heavily loaded
        feeders whose loads have turned into impedances below ``vminpu``) is damped from then
        on, ``U <- U + beta (G(U) - U)`` with ``beta`` halved each time, down to 1/8.

        Returns ``(converged, U, J, changed)`` per row: the accepted iterate and the branch
        currents it was computed from (both valid where converged); ``tables``, ``lo``, ``hi``
        are updated in place where a load changed region (``changed``: whether any did).
        """
        models, net, tol2 = self.models, self._net, self.tolerance**2
        b = u.shape[0]
        # Per-row iteration state, compacted together when rows leave.
        st = {"u": u, "w": w, "tables": tables, "lo": lo, "hi": hi, "abc": models.coefficients(tables, w)}
        if u0.dim() == 2:
            st["u0"] = u0
        if k_t is not None:
            st["k_t"] = k_t
        idx = None  # the rows still iterating once some have left (None: all of them)
        ok = out_u = out_j = None
        changed = False
        prev = torch.full((b,), torch.inf, dtype=self.dtype, device=self.device)
        beta = None  # damping factors [rows, 1], once a row needs them
        it = 0
        while it < self.max_iterations:
            it += 1
            u, abc = st["u"], st["abc"]
            vm2 = (u * u.conj()).real
            inv = torch.rsqrt(vm2).unsqueeze(1)  # [b, 1, Nb]
            y = torch.addcmul(abc[:, 0], torch.addcmul(abc[:, 1], abc[:, 2], inv), inv)
            j = torch.complex(y[:, 0], y[:, 1]) * u
            new = torch.addmm(st.get("u0", net.u0), j, net.neg_zbt)
            if k_t is not None:  # + P K Q J, row-wise
                kq = torch.bmm((j @ net.q_t).unsqueeze(1), st["k_t"]).squeeze(1)
                new = torch.addmm(new, kq, net.p_t)
            step = new - u
            err2 = ((step * step.conj()).real / vm2).amax(dim=-1)
            done = err2 <= tol2
            grow = err2 > prev
            any_done, any_grow = torch.stack([done.any(), grow.any()]).tolist()
            prev = err2
            if any_grow:
                if beta is None:
                    beta = torch.ones(len(err2), 1, dtype=self.dtype, device=self.device)
                beta = torch.where(grow.unsqueeze(1), (beta * 0.5).clamp_min(0.125), beta)
            st["u"] = new if beta is None else torch.addcmul(u, step, beta.to(u.dtype))
            if not any_done:
                if it % 8 == 0 and not bool(torch.isfinite(err2).any()):
                    break  # every row diverged
                continue
            # Accept a row only if its loads stayed in the regions its coefficients assume;
            # otherwise re-read its tables at the point J was evaluated and redo that step.
            vm = vm2.sqrt()
            stale = ((vm <= st["lo"]) | (vm > st["hi"])).any(dim=-1)
            if bool(stale.any()):
                sel = stale.nonzero().flatten()
                t_new, lo_new, hi_new = models.slot_tables(vm.index_select(0, sel))
                st["tables"][sel], st["lo"][sel], st["hi"][sel] = t_new, lo_new, hi_new
                st["abc"][sel] = models.coefficients(t_new, st["w"].index_select(0, sel))
                st["u"][sel] = u.index_select(0, sel)
                prev = prev.index_fill(0, sel, torch.inf)  # (prev is err2: no in-place write)
                changed = True
                ready = done & ~stale
            else:
                ready = done
            finished = ready | ~torch.isfinite(err2)
            n_fin = int(finished.sum())
            if idx is None and n_fin == b and bool(ready.all()):
                self.iterations = it
                return ready, new, j, changed  # the common case: every row at once
            if n_fin == 0 or n_fin < finished.numel() // 2:
                continue  # keep iterating everyone until half of them can leave
            if ok is None:
                ok = torch.zeros(b, dtype=torch.bool, device=self.device)
                out_u, out_j = u.clone(), torch.zeros_like(j)
                idx = torch.arange(b, device=self.device)
            hit = idx[ready]
            out_u[hit], out_j[hit], ok[hit] = new[ready], j[ready], True
            if changed and st["tables"] is not tables:
                tables[idx], lo[idx], hi[idx] = st["tables"], st["lo"], st["hi"]
            if n_fin == finished.numel():
                break
            keep = ~finished
            idx, prev = idx[keep], prev[keep]
            beta = None if beta is None else beta[keep]
            st = {k: v[keep] for k, v in st.items()}
        else:
            if changed and st["tables"] is not tables:
                tables[idx], lo[idx], hi[idx] = st["tables"], st["lo"], st["hi"]
        self.iterations = it
        if ok is None:  # nobody could leave: every row failed
            return torch.zeros(b, dtype=torch.bool, device=self.device), u, j, changed
        return ok, out_u, out_j, changed
