"""Torch backend: the unbalanced three-phase power flow of a whole batch as tensor operations.

The network is linear and fixed (its admittance matrix ``Y`` without the loads, read once
from OpenDSS per regulator tap setting, ``derbench.grid.ybus``); loads and inverters are
voltage-dependent currents drawn through their branches (``derbench.grid.loadmodels``). With
``D`` the branch-node incidence, ``Zb = D Y^-1 D^T`` and ``U0 = D V0`` the no-load branch
voltages, the power flow is the fixed point (Z-bus iteration)

    U = U0 - Zb J(U),    J(U) = y(|U|) U    (per branch: the sum of its loads' admittances)

solved for every scenario of the batch at once: one gather, a few elementwise operations and
one ``[b, Nb] x [Nb, Nb]`` matmul per iteration. It stops per scenario when the largest relative
change of a branch voltage is below ``tolerance`` (OpenDSS's criterion), and then rebuilds all
node voltages as ``V = V0 - X J`` (``X = Y^-1 D^T``). The iteration runs on the deviation
``U - U0`` so that ``dtype=torch.float32`` (complex64 arithmetic) keeps the no-load voltages
in float64; what it returns is complex128 as the interface requires.

Regulators: taps are fixed inside an episode. ``set_taps`` moves rows to the network of their
tap setting: ``Y`` and ``V0`` are *re-extracted* from OpenDSS for each distinct setting (and
cached while some row uses it); rows with different settings are solved group by group.
"""

from __future__ import annotations

import torch

from derbench.grid.backend import PowerFlowBackend
from derbench.grid.feeder import Feeder
from derbench.grid.loadmodels import LoadModels
from derbench.grid.ybus import NetworkExtractor, reduce_network

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_COMPLEX = {torch.float32: torch.complex64, torch.float64: torch.complex128}


class _Network:
    """One tap setting's branch-space model on the backend's device."""

    def __init__(self, reduced, *, device, cdtype):
        c128 = dict(dtype=torch.complex128, device=device)
        self.taps = reduced.taps
        self.u0_64 = torch.as_tensor(reduced.u0, **c128)
        self.v0_64 = torch.as_tensor(reduced.v0, **c128)
        self.u0 = self.u0_64.to(cdtype)
        self.neg_zbt = (-torch.as_tensor(reduced.zb.T, **c128)).to(cdtype).contiguous()
        self.xt = torch.as_tensor(reduced.xt, **c128).to(cdtype).contiguous()


class TorchBackend(PowerFlowBackend):
    """``n`` scenarios of ``feeder`` solved together (see the module docstring).

    Args:
        feeder: the compiled feeder.
        n: scenarios.
        device: where the tensors live (``"cpu"``, ``"cuda"``).
        tolerance: largest relative branch-voltage change of the last iteration.
        max_iterations: iterations before a scenario is reported non-converged.
        dtype: ``torch.float64`` (default) or ``torch.float32`` (also ``"float32"``): the
            precision of the iteration; the no-load voltages and the outputs stay float64.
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
        self.device = torch.device(device)
        self.dtype, self.cdtype = dtype, _COMPLEX[dtype]
        self.tolerance, self.max_iterations = float(tolerance), int(max_iterations)
        self.iterations = 0  # iterations of the last solve (the slowest group)

        self._extractor = NetworkExtractor(feeder)
        self.loads = loads = self._extractor.loads
        self.models = LoadModels(loads, device=self.device, dtype=dtype)
        self.n_branches = loads.n_branches

        self._networks: dict[int, _Network] = {}
        self._index_of: dict[tuple[int, ...], int] = {}
        default = self._network_index(self._extractor.default_taps)
        self._group = torch.full((n,), default, dtype=torch.long, device=self.device)
        self._groups_in_use = {default}

        # State: the last converged solution of every row (initially OpenDSS's base case) and
        # its loads' coefficient tables, valid while the branch magnitudes stay in (lo, hi].
        v_base = torch.as_tensor(self._extractor.v_base_case, dtype=torch.complex128)
        d = loads.incidence(len(feeder.node_names))
        u_base = torch.as_tensor(d @ self._extractor.v_base_case, dtype=torch.complex128)
        self._v = v_base.to(self.device).expand(n, -1).clone()
        self._u = u_base.to(self.device, self.cdtype).expand(n, -1).clone()
        self._arange = torch.arange(n, device=self.device)
        self._arange_cpu = torch.arange(n)
        tables, lo, hi = self.models.slot_tables(self._u[:1].abs())
        self._tables = tables.expand(n, *tables.shape[1:]).clone()
        self._lo, self._hi = lo.expand(n, -1).clone(), hi.expand(n, -1).clone()

    # -- networks per tap setting ----------------------------------------------------------
    def _network_index(self, taps: tuple[int, ...]) -> int:
        taps = tuple(int(t) for t in taps)
        if taps not in self._index_of:
            y, v0 = self._extractor.network(taps)
            reduced = reduce_network(y, v0, self.loads, taps)
            k = max(self._networks, default=-1) + 1
            self._networks[k] = _Network(reduced, device=self.device, cdtype=self.cdtype)
            self._index_of[taps] = k
        return self._index_of[taps]

    def set_taps(self, rows: torch.Tensor, taps: torch.Tensor) -> None:
        regs = self.feeder.regulators
        if taps.shape != (len(rows), len(regs)):
            raise ValueError(f"taps must have shape {(len(rows), len(regs))}, got {tuple(taps.shape)}")
        index = [self._network_index(t) for t in map(tuple, taps.tolist())]
        self._group[rows.to(self.device)] = torch.as_tensor(index, device=self.device)
        self._groups_in_use = set(self._group.unique().tolist())
        for k in [k for k in self._networks if k not in self._groups_in_use]:  # free unused ones
            del self._index_of[self._networks.pop(k).taps]

    # -- the solve -------------------------------------------------------------------------
    def solve(self, load_kw, load_kvar, inv_kw, inv_kvar, rows=None):
        dev = self.device
        power = torch.cat([load_kw, inv_kw, load_kvar, inv_kvar], dim=-1).to(dev, self.dtype)
        if rows is not None and len(rows) == self.n and bool((rows.cpu() == self._arange_cpu).all()):
            rows = None  # every row, in order: no gathers and scatters
        every_row = rows is None
        if every_row:
            rows = self._arange
        else:
            rows = rows.to(dev)
            power = power.index_select(0, rows)
        w = self.models.weights(power)
        converged = torch.ones(self.n, dtype=torch.bool, device=dev)
        self.iterations = 0
        if len(self._groups_in_use) == 1:
            parts = [(self._networks[next(iter(self._groups_in_use))], None)]
        else:
            group = self._group[rows]
            parts = [(self._networks[g], group == g) for g in group.unique().tolist()]
        for net, mask in parts:
            whole = every_row and mask is None
            r, ww = (rows, w) if mask is None else (rows[mask], w[mask])
            state = (self._u, self._tables, self._lo, self._hi)
            u, tables, lo, hi = state if whole else (x.index_select(0, r) for x in state)
            ok, u, current, changed = self._iterate(net, u, ww, tables, lo, hi)
            v = net.v0_64 - (current @ net.xt).to(torch.complex128)
            if whole and bool(ok.all()):
                self._u, self._v = u, v
                continue  # (tables were updated in place)
            good = r[ok]
            self._u[good], self._v[good] = u[ok], v[ok]
            if changed and not whole:
                self._tables[good], self._lo[good], self._hi[good] = tables[ok], lo[ok], hi[ok]
            converged[r[~ok]] = False
        return self._v.clone(), converged

    def _iterate(self, net: _Network, u, w, tables, lo, hi):
        """Z-bus fixed point from the branch voltages ``u`` (``[b, Nb]``) for slot weights
        ``w``, starting with the coefficient ``tables`` valid for ``|u|`` in ``(lo, hi]``.

        Returns ``(converged, U, J, changed)`` per row: the accepted iterate and the branch
        currents it was computed from (both valid where converged); ``tables``, ``lo``, ``hi``
        are updated in place where a load changed region (``changed``: whether any did).
        """
        models, tol2 = self.models, self.tolerance**2
        b = u.shape[0]
        abc = models.coefficients(tables, w)
        t_sub, lo_sub, hi_sub, w_sub = tables, lo, hi, w
        idx = None  # the rows still iterating once some have left (None: all of them)
        ok = out_u = out_j = None
        changed = False
        it = 0
        while it < self.max_iterations:
            it += 1
            vm2 = (u * u.conj()).real
            inv = torch.rsqrt(vm2).unsqueeze(1)  # [b, 1, Nb]
            y = torch.addcmul(abc[:, 0], torch.addcmul(abc[:, 1], abc[:, 2], inv), inv)
            j = torch.complex(y[:, 0], y[:, 1]) * u
            new = torch.addmm(net.u0, j, net.neg_zbt)
            step = new - u
            err2 = ((step * step.conj()).real / vm2).amax(dim=-1)
            u_prev, u = u, new
            done = err2 <= tol2
            if not bool(done.any()):
                if it % 8 == 0 and not bool(torch.isfinite(err2).any()):
                    break  # every row diverged
                continue
            # Accept a row only if its loads stayed in the regions its coefficients assume;
            # otherwise re-read its tables at the point J was evaluated and redo that step.
            vm = vm2.sqrt()
            stale = ((vm <= lo_sub) | (vm > hi_sub)).any(dim=-1)
            if bool(stale.any()):
                s = stale.nonzero().flatten()
                t_new, lo_new, hi_new = models.slot_tables(vm.index_select(0, s))
                t_sub[s], lo_sub[s], hi_sub[s] = t_new, lo_new, hi_new
                abc[s] = models.coefficients(t_new, w_sub.index_select(0, s))
                u[s] = u_prev.index_select(0, s)
                changed = True
                ready = done & ~stale
            else:
                ready = done
            finished = ready | ~torch.isfinite(err2)
            n_fin = int(finished.sum())
            if idx is None and n_fin == b and bool(ready.all()):
                self.iterations = max(self.iterations, it)
                return ready, u, j, changed  # the common case: everyone at once
            if n_fin == 0 or n_fin < finished.numel() // 2:
                continue  # keep iterating everyone until half of them can leave
            if ok is None:
                ok = torch.zeros(b, dtype=torch.bool, device=self.device)
                out_u, out_j = u_prev.clone(), torch.zeros_like(j)
                idx = torch.arange(b, device=self.device)
            hit = idx[ready]
            out_u[hit], out_j[hit], ok[hit] = u[ready], j[ready], True
            if changed and t_sub is not tables:
                tables[idx], lo[idx], hi[idx] = t_sub, lo_sub, hi_sub
            if n_fin == finished.numel():
                break
            keep = ~finished
            idx, u, w_sub, abc = idx[keep], u[keep], w_sub[keep], abc[keep]
            t_sub, lo_sub, hi_sub = t_sub[keep], lo_sub[keep], hi_sub[keep]
        else:
            if changed and t_sub is not tables:
                tables[idx], lo[idx], hi[idx] = t_sub, lo_sub, hi_sub
        self.iterations = max(self.iterations, it)
        if ok is None:  # nobody could leave: all rows failed
            return torch.zeros(b, dtype=torch.bool, device=self.device), u, j, changed
        return ok, out_u, out_j, changed
