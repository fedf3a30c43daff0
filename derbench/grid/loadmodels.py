"""OpenDSS's voltage-dependent load models as batched tensor functions.

Each load model the feeders use (OpenDSS ``Load.pas``, the ``Do*Load`` procedures of DSS C-API
0.15, which derbench's OpenDSS backend runs) is, per load branch, an *equivalent admittance*
that depends only on the branch voltage magnitude ``|U|``:

    J = y U,    y = (P f_P(v) - j Q f_Q(v)) / V_base^2,    v = |U| / V_base

with ``P``, ``Q`` the branch's nominal watts and vars (``WNominal``, ``varNominal``) and the
real factor ``f`` chosen by OpenDSS's region tests, in OpenDSS's order:

======  ===============================  ==============================================
region  condition                        f  (model 1 PQ, 2 Z, 4 CVR, 5 |I|)
======  ===============================  ==============================================
0 low   ``|U| <= vlowpu V_base``         1 (the nominal admittance ``Yeq``)
1       ``|U| <= vminpu V_base``         ``c1 + c0 / v``: the straight line from ``ILow``
                                         at ``vlowpu`` to ``I95`` at ``vminpu`` (``M95``,
                                         ``M95I``)
3 high  ``|U| >  vmaxpu V_base``         ``k_high``: ``1 / vmaxpu^2`` (``Yeq105``) or
                                         ``1 / vmaxpu`` (``Yeq105I``, model 5)
2 band  otherwise                        ``v^(a - 2)``: ``S = P v^a_P + j Q v^a_Q`` with
                                         ``a = 0`` (model 1), ``2`` (model 2, which has no
                                         regions), ``a_P = CVRwatts, a_Q = CVRvars``
                                         (model 4), ``1`` (model 5)
======  ===============================  ==============================================

``I95 = k95 Yeq V_base`` with ``k95 = 1 / vminpu`` (``Yeq95 Vbase95``, models 1 and 4) or
``1`` (``IBase``, model 5), so ``c1 = (k95 - vlow) / (vmin - vlow)`` and ``c0 = vlow (1 - c1)``.

In every region ``f`` is a combination of ``1``, ``1/v`` and ``1/v^2`` (band exponents 0, 1,
2 are the ones OpenDSS's feeders use), so the admittance of a *branch* — the sum over the
loads hanging on it, e.g. a load and its inverter's PV dummy load — is

    y_b = A + B / |U| + C / |U|^2

with complex ``A, B, C`` fixed as long as no load on the branch changes region:
``(A, B, C) = sum_slots T(region) w`` with ``w = (P, -Q) / V_base^2`` the slot's weights and
``T`` its coefficient table in that region. The backend keeps each scenario's ``T`` (and the
branches' validity intervals ``(lo, hi]``) from one solve to the next, recomputes ``(A, B, C)``
once per solve (the weights change) and re-reads ``T`` only when a voltage leaves its interval.
"""

from __future__ import annotations

import numpy as np
import torch

from derbench.grid.ybus import LoadTable

N_REGIONS = 4
_BAND_EXPONENT = {1: 0.0, 2: 2.0, 5: 1.0}  # a of the band (model 4 reads CVRwatts / CVRvars)


def _basis(exponent: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """``v^(a-2)`` as coefficients of ``(1, 1/|U|, 1/|U|^2)`` in volts, ``[E, 3]``."""
    out = np.zeros((len(exponent), 3))
    for a, col in ((2.0, 0), (1.0, 1), (0.0, 2)):
        out[exponent == a, col] = vb[exponent == a] ** col
    return out


def region_tables(loads: LoadTable) -> dict[str, np.ndarray]:
    """Per-element thresholds (volts) and per-region coefficient tables (numpy float64).

    ``coef[e, r]`` is ``[[alpha_P, alpha_Q], [beta_P, beta_Q], [gamma_P, gamma_Q]]`` with
    ``f = alpha + beta / |U| + gamma / |U|^2`` in region ``r``; ``bounds[e, r]`` the interval
    ``(lower, upper]`` of ``|U|`` in which the element stays in region ``r``.
    """
    m, vb = loads.model, loads.v_base
    vmin, vmax, vlow = loads.vminpu, loads.vmaxpu, loads.vlowpu
    a_p = np.where(m == 4, loads.cvr_watts, [_BAND_EXPONENT.get(int(k), 0.0) for k in m])
    a_q = np.where(m == 4, loads.cvr_vars, a_p)
    bad = ~np.isin(a_p, (0.0, 1.0, 2.0)) | ~np.isin(a_q, (0.0, 1.0, 2.0))
    if bad.any():
        e = int(np.argmax(bad))
        raise NotImplementedError(
            f"load {loads.names[e]}: CVR exponents ({a_p[e]}, {a_q[e]}) outside {{0, 1, 2}}"
        )
    k95 = np.where(vmin != 0, np.where(m == 5, 1.0, 1.0 / np.where(vmin != 0, vmin, 1.0)), 0.0)
    safe_vmax = np.where(vmax != 0, vmax, 1.0)
    k_high = np.where(vmax != 0, np.where(m == 5, 1.0 / safe_vmax, 1.0 / safe_vmax**2), 1.0)
    c1 = np.where(vmin > vlow, (k95 - vlow) / np.where(vmin > vlow, vmin - vlow, 1.0), 0.0)
    c0 = vlow * (1.0 - c1)

    # Thresholds made monotone so that "region = number of thresholds below |U|" follows
    # OpenDSS's if-chain (low first, then <= vmin, then > vmax); model 2 has no regions.
    t_low = vlow * vb
    t_min = np.maximum(vmin * vb, t_low)
    t_max = np.maximum(vmax * vb, t_min)
    const_z = m == 2
    t_low, t_min = np.where(const_z, -1.0, t_low), np.where(const_z, -1.0, t_min)
    t_max = np.where(const_z, np.inf, t_max)

    E = len(m)
    coef = np.zeros((E, N_REGIONS, 3, 2))
    coef[:, 0, 0, :] = 1.0
    coef[:, 1, 0, :] = c1[:, None]
    coef[:, 1, 1, :] = (c0 * vb)[:, None]
    coef[:, 2, :, 0] = _basis(a_p, vb)
    coef[:, 2, :, 1] = _basis(a_q, vb)
    coef[:, 3, 0, :] = k_high[:, None]
    edges = np.stack([np.full(E, -np.inf), t_low, t_min, t_max, np.full(E, np.inf)], axis=1)
    bounds = np.stack([edges[:, :-1], edges[:, 1:]], axis=-1)  # [E, 4, 2]
    return {"t_low": t_low, "t_min": t_min, "t_max": t_max, "coef": coef, "bounds": bounds}


class LoadModels:
    """The load table's models as tensors on ``device`` (see the module docstring).

    Elements are laid out per branch in ``[K, Nb]`` slots (``K``: most elements on one branch;
    empty slots are dummy elements of zero weight, valid in every region), the branch axis
    innermost: the branch magnitude broadcasts to its slots and branch sums are sums over ``K``.
    """

    def __init__(self, loads: LoadTable, *, device, dtype: torch.dtype = torch.float64):
        tables = region_tables(loads)
        Nb, E = loads.n_branches, loads.n_elements
        K = int(np.bincount(loads.branch, minlength=Nb).max()) if E else 1
        slot = np.full((K, Nb), -1, dtype=np.int64)  # element in each slot, -1 for none
        fill = np.zeros(Nb, dtype=np.int64)
        for e, br in enumerate(loads.branch):
            slot[fill[br], br] = e
            fill[br] += 1
        used, src = slot >= 0, np.where(slot >= 0, slot, 0)

        def pick(x, empty):
            return np.where(used.reshape(used.shape + (1,) * (x.ndim - 1)), x[src], empty)

        t = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=device)  # noqa: E731
        self.n_branches, self.slots, self.slot = Nb, K, slot
        self.t_low = t(pick(tables["t_low"], -np.inf))
        self.t_min = t(pick(tables["t_min"], -np.inf))
        self.t_max = t(pick(tables["t_max"], np.inf))
        bounds = pick(tables["bounds"], 0.0)
        bounds[~used] = (-np.inf, np.inf)
        # One row per (slot, region): 6 coefficients [(1, 1/|U|, 1/|U|^2) x (P, Q)], then the
        # validity interval (lower, upper].
        rows = np.concatenate([pick(tables["coef"], 0.0).reshape(K, Nb, N_REGIONS, 6), bounds], axis=-1)
        self.table = t(rows.reshape(K * Nb * N_REGIONS, 8))
        self.row_offset = torch.arange(K * Nb, device=device).view(K, Nb) * N_REGIONS
        # The kW vector [loads..., inverters...] then the kvar one -> per slot (P, -Q)/V_base^2.
        self.n_power = int(loads.owner.max()) + 1 if E else 0
        owner = pick(loads.owner, 0)
        self.owner2 = torch.as_tensor(np.stack([owner, owner + self.n_power], axis=1).reshape(-1), device=device)
        w = pick(loads.w_per_kw / loads.v_base**2, 0.0)
        self.scale2 = t(np.stack([w, -w], axis=1))  # [K, 2, Nb]

    def weights(self, power: torch.Tensor) -> torch.Tensor:
        """``[b, K, 2, Nb]``: every slot's ``(P, -Q) / V_base^2`` from ``power``, the kW of the
        loads and inverters followed by their kvar (``[b, 2 (loads + inverters)]``)."""
        b = power.shape[0]
        return power.index_select(1, self.owner2).view(b, self.slots, 2, self.n_branches) * self.scale2

    def regions(self, vm_branch: torch.Tensor) -> torch.Tensor:
        """Region (0..3, long ``[b, K, Nb]``) of every slot at branch magnitudes ``vm_branch``."""
        vm = vm_branch.unsqueeze(1)
        return (vm > self.t_low).long() + (vm > self.t_min).long() + (vm > self.t_max).long()

    def slot_tables(self, vm_branch: torch.Tensor):
        """``(T, lo, hi)`` at branch magnitudes ``vm_branch`` (``[b, Nb]``): ``T`` the slots'
        coefficient tables ``[b, K, 3, 2, Nb]`` in their present regions, ``(lo, hi]`` the
        interval of each branch's ``|U|`` in which they stay valid (``[b, Nb]`` each)."""
        b, K, Nb = vm_branch.shape[0], self.slots, self.n_branches
        rows = (self.regions(vm_branch) + self.row_offset).reshape(-1)
        tab = self.table.index_select(0, rows).view(b, K, Nb, 8)
        lo, hi = tab[..., 6].amax(1), tab[..., 7].amin(1)
        return tab[..., :6].reshape(b, K, Nb, 3, 2).permute(0, 1, 3, 4, 2).contiguous(), lo, hi

    def branch_tables(self, vm: torch.Tensor, branch: torch.Tensor):
        """:meth:`slot_tables` for single (scenario, branch) entries: magnitudes ``vm`` and
        branch indices ``branch`` (``[e]`` each) -> ``(T [e, K, 3, 2], lo [e], hi [e])``."""
        K = self.slots
        offset = self.row_offset[:, branch].T  # [e, K]
        regions = (
            (vm[:, None] > self.t_low[:, branch].T).long()
            + (vm[:, None] > self.t_min[:, branch].T).long()
            + (vm[:, None] > self.t_max[:, branch].T).long()
        )
        tab = self.table.index_select(0, (regions + offset).reshape(-1)).view(-1, K, 8)
        return tab[..., :6].reshape(-1, K, 3, 2), tab[..., 6].amax(1), tab[..., 7].amin(1)

    @staticmethod
    def coefficients(tables: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``[b, 3, 2, Nb]``: ``A, B, C`` of ``y = A + B/|U| + C/|U|^2`` per branch, each as
        (real, imaginary) planes, from :meth:`slot_tables`' ``T`` and :meth:`weights`
        (also for :meth:`branch_tables` entries: ``[e, K, 3, 2]`` and ``[e, K, 2]``)."""
        out = tables[:, 0] * w[:, 0].unsqueeze(1)
        for k in range(1, tables.shape[1]):  # (K <= 3 slots per branch)
            out = torch.addcmul(out, tables[:, k], w[:, k].unsqueeze(1))
        return out

    def element_currents(self, u_branch: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Reference evaluation, slot by slot: complex ``[b, K, Nb]`` currents drawn by every
        element (from its branch's first node to its second) at branch voltages ``u_branch``;
        element ``e`` sits in the slot where ``self.slot == e``."""
        vm = u_branch.abs()
        tables, _, _ = self.slot_tables(vm)
        vm = vm.view(-1, 1, 1, 1, self.n_branches)
        basis = torch.cat([torch.ones_like(vm), 1.0 / vm, 1.0 / vm**2], dim=2)  # [b, 1, 3, 1, Nb]
        f = (tables * basis).sum(2)  # [b, K, 2, Nb]: (f_P, f_Q) scaled to volts
        y = torch.complex((f * w)[:, :, 0], (f * w)[:, :, 1])
        return y * u_branch.unsqueeze(1)
