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

        # State: the last converged solution of every row, initially OpenDSS's base case.
        v_base = torch.as_tensor(self._extractor.v_base_case, dtype=torch.complex128)
        d = loads.incidence(len(feeder.node_names))
        u_base = torch.as_tensor(d @ self._extractor.v_base_case, dtype=torch.complex128)
        self._v = v_base.to(self.device).expand(n, -1).clone()
        self._u = u_base.to(self.device).expand(n, -1).clone()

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
        cast = lambda x: x.to(dev, self.dtype)  # noqa: E731
        kw = torch.cat([cast(load_kw), cast(inv_kw)], dim=-1)
        kvar = torch.cat([cast(load_kvar), cast(inv_kvar)], dim=-1)
        all_rows = rows is None
        if all_rows:
            rows = torch.arange(self.n, device=dev)
        else:
            rows = rows.to(dev)
            kw, kvar = kw.index_select(0, rows), kvar.index_select(0, rows)
        w = self.models.weights(kw, kvar)
        converged = torch.ones(self.n, dtype=torch.bool, device=dev)
        self.iterations = 0
        if len(self._groups_in_use) == 1:
            parts = [(self._networks[next(iter(self._groups_in_use))], None)]
        else:
            group = self._group[rows]
            parts = [(self._networks[g], group == g) for g in group.unique().tolist()]
        for net, mask in parts:
            r, ww = (rows, w) if mask is None else (rows[mask], w[mask])
            u_dev = (self._u.index_select(0, r) - net.u0_64).to(self.cdtype)
            ok, u_dev, current = self._iterate(net, u_dev, ww)
            u_new = net.u0_64 + u_dev.to(torch.complex128)
            v_new = net.v0_64 - (current @ net.xt).to(torch.complex128)
            if all_rows and mask is None and bool(ok.all()):
                self._u, self._v = u_new, v_new
            else:
                good = r[ok]
                self._u[good] = u_new[ok]
                self._v[good] = v_new[ok]
                converged[r[~ok]] = False
        return self._v.clone(), converged

    def _iterate(self, net: _Network, dev: torch.Tensor, w: torch.Tensor):
        """Z-bus fixed point on the deviations ``dev = U - U0`` (``[b, Nb]``) for element
        weights ``w``; returns per row ``(converged, U - U0, J)``, the latter two valid where
        converged (``J``: the branch currents the accepted iterate was computed from)."""
        models, tol = self.models, self.tolerance
        b = dev.shape[0]
        ok = torch.zeros(b, dtype=torch.bool, device=self.device)
        out_dev, out_j = dev.clone(), torch.zeros_like(dev)
        idx = None  # rows still iterating (None: all of them)
        abc = lo = hi = None
        tol2 = tol * tol
        it = 0
        while it < self.max_iterations:
            it += 1
            u = net.u0 + dev
            vm2 = (u * u.conj()).real
            if abc is None:
                abc, lo, hi = models.branch_coefficients(vm2.sqrt(), w)
            inv = torch.rsqrt(vm2).unsqueeze(1)  # [b, 1, Nb]
            y = torch.addcmul(abc[:, 0], torch.addcmul(abc[:, 1], abc[:, 2], inv), inv)
            j = torch.complex(y[:, 0], y[:, 1]) * u
            new = j @ net.neg_zbt
            step = new - dev
            err2 = ((step * step.conj()).real * inv.squeeze(1).square()).amax(dim=-1)
            dev = new
            done = err2 <= tol2
            if not bool(done.any()):
                if it % 8 == 0 and not bool(torch.isfinite(err2).any()):
                    break  # every row diverged
                continue
            # Accept only rows whose loads stayed in the regions the coefficients assume.
            vm = vm2.sqrt()
            stale = ((vm <= lo) | (vm > hi)).any(dim=-1)
            ready = done & ~stale
            failed = ~torch.isfinite(err2)
            finished = ready | failed
            n_fin = int(finished.sum())
            if bool(stale.any()):
                abc = None  # recompute at the next iterate (only when a region changed)
            if n_fin == 0 or (n_fin < finished.numel() // 2 and abc is not None):
                continue
            hit = ready if idx is None else idx[ready]
            out_dev[hit], out_j[hit], ok[hit] = dev[ready], j[ready], True
            if n_fin == finished.numel():
                break
            keep = ~finished
            idx = keep.nonzero().flatten() if idx is None else idx[keep]
            dev, w = dev[keep], w[keep]
            if abc is not None:
                abc, lo, hi = abc[keep], lo[keep], hi[keep]
        self.iterations = max(self.iterations, it)
        return ok, out_dev, out_j
