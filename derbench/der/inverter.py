"""A bank of smart inverters as tensors over [batch, part, inverter].

Each inverter is split into a defending part (share ``1 - p`` of its capacity) and an
attacker part (share ``p``): ``part 0`` defends, ``part 1`` is compromised. Both parts see the
same terminal voltage and share the measurement filter; each has its own breakpoints and its
own output filters. Per simulated second (paper Fig. 1):

    v_hat = H_M(v)                       measurement low-pass, w_M = 1.0 rad/s
    (u_p, u_q) = f(v_hat; eta, P_avail, S)  Volt-VAR / Volt-Watt (``curves``)
    (p, q) = H_o(u_p, u_q)               output low-pass, w_o = 0.1 rad/s

with the bilinear filters of ``filters``. The powers returned by ``step`` are applied to the
grid at the next power flow.
"""

from __future__ import annotations

import torch

from derbench.der import fused as _fused
from derbench.der.curves import NO_SUN, volt_var_volt_watt
from derbench.der.filters import LowPass

DEFEND, ATTACK = 0, 1


class InverterBank:
    """State and dynamics of ``n`` scenarios x 2 parts x ``n_inv`` inverters."""

    def __init__(
        self,
        n: int,
        n_inv: int,
        *,
        w_meas: float = 1.0,
        w_out: float = 0.1,
        dt: float = 1.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
        compiled: bool = False,
    ):
        self.n, self.n_inv, self.dt = n, n_inv, dt
        self.meas_filter = LowPass(w_meas, dt)
        # compiled: ``step`` as one C call (derbench.der.fused; CPU, float64), equal to rounding
        self.fused = _fused.kernels(dtype, device) if compiled else None
        self._coef = torch.tensor([self.meas_filter.a, self.meas_filter.b, NO_SUN], dtype=torch.float64)
        z = lambda *s: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        # output filter constant per (row, part, inverter): randomisable per scenario
        self.w_out = torch.full((n, 2, n_inv), w_out, dtype=dtype, device=device)
        self.w_base = self.w_out.clone()  # as set at reset, restored when an attack ends
        self.out_filter = LowPass(self.w_out, dt)
        self.share = z(n, 2, 1)  # capacity fraction of each part
        self.eta = z(n, 2, n_inv, 5)
        self.v_in = z(n, n_inv)  # last raw voltage (filter memory)
        self.v_hat = z(n, n_inv)  # filtered voltage
        self.u_p, self.u_q = z(n, 2, n_inv), z(n, 2, n_inv)  # last setpoints
        self.p, self.q = z(n, 2, n_inv), z(n, 2, n_inv)  # filtered outputs (kW, kvar)

    def reset(
        self,
        rows: torch.Tensor,
        *,
        attacked_share: torch.Tensor,
        eta: torch.Tensor,
        v: torch.Tensor,
        p_avail: torch.Tensor,
        s_rated: torch.Tensor,
        w_out: torch.Tensor | None = None,
    ) -> None:
        """Start ``rows`` at the static operating point of voltages ``v`` ([len(rows), n_inv])."""
        share = attacked_share.to(self.share.dtype).view(-1, 1)
        self.share[rows] = torch.stack([1.0 - share, share], dim=1)
        self.eta[rows] = eta
        if w_out is not None:  # [len(rows), 2, n_inv] or broadcastable
            self.w_out[rows] = w_out.to(self.w_out.dtype).expand(len(rows), 2, self.n_inv)
            self.w_base[rows] = self.w_out[rows]
            self.out_filter = LowPass(self.w_out, self.dt)
        self.v_in[rows] = v
        self.v_hat[rows] = v
        up, uq = self._setpoints(rows, v, p_avail, s_rated)
        self.u_p[rows], self.u_q[rows] = up, uq
        self.p[rows], self.q[rows] = up, uq

    def set_unity_power_factor(self, rows: torch.Tensor, p_avail: torch.Tensor) -> None:
        """Outputs of ``rows`` at all available PV and no VARs (setpoints and filters alike)."""
        p = -p_avail.unsqueeze(1) * self.share[rows]
        self.u_p[rows], self.p[rows] = p, p
        self.u_q[rows], self.q[rows] = 0.0, 0.0

    def set_output_filter(self, rows: torch.Tensor, part: int, w: float | None) -> None:
        """Rewrite the output-filter constant of one part of ``rows`` (an attacker may);
        ``None`` restores the value set at reset."""
        if len(rows):
            self.w_out[rows, part] = self.w_base[rows, part] if w is None else w
            self.out_filter = LowPass(self.w_out, self.dt)

    def _setpoints(self, rows, v_hat, p_avail, s_rated):
        share = self.share[rows]
        return volt_var_volt_watt(
            v_hat.unsqueeze(1), self.eta[rows], p_avail.unsqueeze(1) * share, s_rated.unsqueeze(1) * share
        )

    def step(
        self, v: torch.Tensor, p_avail: torch.Tensor, s_rated: torch.Tensor,
        active: torch.Tensor | None = None,
    ) -> None:
        """Advance the rows where ``active`` (bool [n]; None: all) by one second under ``v``."""
        if self.fused is not None:
            f = self.out_filter
            self.v_in, self.v_hat, self.u_p, self.u_q, self.p, self.q = self.fused.bank(
                v, p_avail, s_rated, self.share, self.eta, f.a, f.b, self._coef,
                self.v_in, self.v_hat, self.u_p, self.u_q, self.p, self.q, active)
            return
        v_hat = self.meas_filter(v, self.v_in, self.v_hat)
        share = self.share
        up, uq = volt_var_volt_watt(
            v_hat.unsqueeze(1), self.eta, p_avail.unsqueeze(1) * share, s_rated.unsqueeze(1) * share
        )
        p = self.out_filter(up, self.u_p, self.p)
        q = self.out_filter(uq, self.u_q, self.q)
        if active is None:
            self.v_in, self.v_hat, self.u_p, self.u_q, self.p, self.q = v, v_hat, up, uq, p, q
            return
        m1, m2 = active.view(-1, 1), active.view(-1, 1, 1)
        self.v_in = torch.where(m1, v, self.v_in)
        self.v_hat = torch.where(m1, v_hat, self.v_hat)
        self.u_p, self.u_q = torch.where(m2, up, self.u_p), torch.where(m2, uq, self.u_q)
        self.p, self.q = torch.where(m2, p, self.p), torch.where(m2, q, self.q)

    @property
    def total_p(self) -> torch.Tensor:
        """Active power of both parts, [n, n_inv], load convention (negative = injected)."""
        return self.p.sum(dim=1)

    @property
    def total_q(self) -> torch.Tensor:
        return self.q.sum(dim=1)
