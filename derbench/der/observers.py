"""Observers of voltage oscillation (VO) and voltage imbalance (VI).

VO (paper Fig. 4; constants from model-facts.md):
    psi_k = HP_h(d)_k                 high-pass, h = 1 rad/s (bilinear)
    s_k   = c * psi_k^2               c = 1e5
    vo_k  = g * LP_l(s)_k             low-pass, l = 0.1 rad/s (bilinear), g = 0.04
Two readings of its input ``d``:

* :class:`DeviceOscillationObserver`, PyCIGAR's (``pycigar/devices/
  vectorized_pv_inverter_device.py``, ``update``): one observer per inverter on its sensed
  voltage, fed from a 15 s window whose difference is taken 4 s in the past,
  ``d_k = w[10] - w[9]`` (``STEP_BUFFER = 4``), and set to 0 when the window holds a step: the
  range of its middle seven samples exceeds 0.004 pu and its normalised samples correlate with
  a 29-sample step template above 10. Slow steps (load changes, curve switches) are not
  oscillation.
* :class:`OscillationObserver`: one observer per monitored channel, ``d_k = v_k - v_{k-1}``,
  no mask (derbench's earlier model).

VI, per three-phase bus (paper eq. (vi)):
    vi = max_phi |v_phi - mean(v)| / mean(v)
The feeder's worst values are the maxima over observers / buses.
"""

from __future__ import annotations

import torch

from derbench.der import fused as _fused
from derbench.der.filters import HighPass, LowPass
from derbench.rowwise import small_matmul


class _EnergyChain:
    """High-pass, square, low-pass over ``[n, units]``: the state both VO readings share."""

    def __init__(
        self,
        n: int,
        units: int,
        *,
        h: float = 1.0,
        c: float = 1e5,
        l: float = 0.1,  # noqa: E741 - the paper's name
        gain: float = 0.04,
        dt: float = 1.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
        compiled: bool = False,
    ):
        self.c, self.gain = c, gain
        self.hp, self.lp_filter = HighPass(h, dt), LowPass(l, dt)
        z = lambda: torch.zeros(n, units, dtype=dtype, device=device)  # noqa: E731
        self.psi, self.s, self.lp = z(), z(), z()
        # compiled: ``step`` as one C call (derbench.der.fused; CPU, float64), equal to rounding
        self.fused = _fused.kernels(dtype, device) if compiled else None
        self._coef = _fused.FusedSecond.observer_coefficients(
            self.hp.a, self.hp.b, c, self.lp_filter.a, self.lp_filter.b, gain, STEP_RANGE, STEP_CORR)

    def _rest(self, rows: torch.Tensor) -> None:
        self.psi[rows] = 0.0
        self.s[rows] = 0.0
        self.lp[rows] = 0.0

    def _advance(self, x: torch.Tensor, x_prev: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        """One second of the chain on the difference ``x - x_prev``, kept on rows ``m``."""
        psi = self.hp(x, x_prev, self.psi)
        s = psi.square().mul_(self.c)
        lp = self.lp_filter(s, self.s, self.lp)
        if m is None:
            self.psi, self.s, self.lp = psi, s, lp
        else:
            self.psi = torch.where(m, psi, self.psi)
            self.s = torch.where(m, s, self.s)
            self.lp = torch.where(m, lp, self.lp)
        return self.gain * self.lp

    @property
    def value(self) -> torch.Tensor:
        return self.gain * self.lp


class OscillationObserver(_EnergyChain):
    """One observer per monitored channel, ``d_k = v_k - v_{k-1}``, no mask."""

    def __init__(self, n: int, channels: int, **kw):
        super().__init__(n, channels, **kw)
        self.x = torch.zeros_like(self.psi)

    def reset(self, rows: torch.Tensor, v: torch.Tensor) -> None:
        """Start ``rows`` at rest with voltages ``v`` (no oscillation energy)."""
        self.x[rows] = v
        self._rest(rows)

    def step(self, v: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
        """Advance the ``active`` rows (None: all) by one second; returns VO ``[n, channels]``."""
        if self.fused is not None:
            self.x, self.psi, self.s, self.lp, vo = self.fused.observer(
                self.x, self.psi, self.s, self.lp, v.contiguous(), self._coef, active)
            return vo
        m = None if active is None else active.view(-1, 1)
        vo = self._advance(v, self.x, m)
        self.x = v if m is None else torch.where(m, v, self.x)
        return vo


WINDOW_S, STEP_BUFFER = 15, 4
STEP_RANGE, STEP_CORR = 0.004, 10.0  # pu; correlation threshold


def _step_template(dtype, device) -> torch.Tensor:
    """The valid-mode convolution with PyCIGAR's step [1 x11, 1..-1 x7, -1 x11] as a matrix."""
    f = dict(dtype=dtype, device=device)
    step = torch.cat([torch.ones(11, **f), torch.linspace(1, -1, 7, **f), -torch.ones(11, **f)])
    # scipy's fftconvolve(norm[15], step[29], 'valid') has 15 outputs: out_j = sum_i norm_i step[14 + j - i]
    j, i = torch.meshgrid(torch.arange(WINDOW_S, device=device), torch.arange(WINDOW_S, device=device), indexing="ij")
    return step[WINDOW_S - 1 + j - i].T.contiguous()  # [i, j]: norm @ K


class DeviceOscillationObserver(_EnergyChain):
    """PyCIGAR's per-device VO over ``[n, devices]`` (see the module docstring)."""

    def __init__(self, n: int, devices: int, **kw):
        super().__init__(n, devices, **kw)
        self.kernel = _step_template(self.psi.dtype, self.psi.device)
        self.window = torch.zeros(n, devices, WINDOW_S, dtype=self.psi.dtype, device=self.psi.device)
        self.rejected = torch.zeros(n, devices, dtype=torch.bool, device=self.psi.device)

    def reset(self, rows: torch.Tensor, v: torch.Tensor) -> None:
        """Start ``rows`` at rest: a window full of voltages ``v``, no oscillation energy."""
        self.window[rows] = v.unsqueeze(-1)
        self._rest(rows)

    @staticmethod
    def step_mask(window: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
        """True where a window ``[..., 15]`` holds a step rather than an oscillation."""
        mid = window[..., STEP_BUFFER:-STEP_BUFFER]
        big = (mid.amax(-1) - mid.amin(-1)) > STEP_RANGE
        lo, hi = window.amin(-1, keepdim=True), window.amax(-1, keepdim=True)
        span = hi - lo
        norm = -1.0 + 2.0 * (window - lo) / span.clamp_min(1e-300)
        corr = small_matmul(norm, kernel).abs().amax(-1)
        return big & (corr > STEP_CORR) & (span.squeeze(-1) > 0)  # flat window: NaN in PyCIGAR, no step

    def step(self, v: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
        """Advance the ``active`` rows (None: all) by one second; returns VO ``[n, devices]``."""
        if self.fused is not None:
            self.window, self.rejected, self.psi, self.s, self.lp, vo = self.fused.device_observer(
                self.window, self.rejected, self.psi, self.s, self.lp, v.contiguous(), self.kernel, self._coef, active)
            return vo
        window = torch.cat([self.window[..., 1:], v.unsqueeze(-1)], dim=-1)
        reject = self.step_mask(window, self.kernel)
        d = torch.where(reject, 0.0, window[..., -1 - STEP_BUFFER] - window[..., -2 - STEP_BUFFER])
        m = None if active is None else active.view(-1, 1)
        vo = self._advance(d, torch.zeros_like(d), m)
        if m is None:
            self.window, self.rejected = window, reject
        else:
            self.window = torch.where(m.unsqueeze(-1), window, self.window)
            self.rejected = torch.where(m, reject, self.rejected)
        return vo


def imbalance(v_bus: torch.Tensor) -> torch.Tensor:
    """VI of every three-phase bus from its phase voltages ``[..., buses, 3]``."""
    mean = v_bus.mean(dim=-1, keepdim=True)
    return ((v_bus - mean).abs().amax(dim=-1) / mean.squeeze(-1)).nan_to_num(0.0)
