"""Observers of voltage oscillation (VO) and voltage imbalance (VI).

VO, per monitored voltage channel (paper Fig. 4; constants from model-facts.md):
    psi_k = HP_h(v)_k                 high-pass, h = 1 rad/s (bilinear)
    s_k   = c * psi_k^2               c = 1e5
    vo_k  = g * LP_l(s)_k             low-pass, l = 0.1 rad/s (bilinear), g = 0.04
VI, per three-phase bus (paper eq. (vi)):
    vi = max_phi |v_phi - mean(v)| / mean(v)
The feeder's worst values are the maxima over channels / buses.
"""

from __future__ import annotations

import torch

from derbench.der.filters import HighPass, LowPass


class OscillationObserver:
    """High-pass, square, low-pass chain over ``[n, channels]``."""

    def __init__(
        self,
        n: int,
        channels: int,
        *,
        h: float = 1.0,
        c: float = 1e5,
        l: float = 0.1,  # noqa: E741 - the paper's name
        gain: float = 0.04,
        dt: float = 1.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ):
        self.c, self.gain = c, gain
        self.hp, self.lp_filter = HighPass(h, dt), LowPass(l, dt)
        z = lambda: torch.zeros(n, channels, dtype=dtype, device=device)  # noqa: E731
        self.x, self.psi, self.s, self.lp = z(), z(), z(), z()

    def reset(self, rows: torch.Tensor, v: torch.Tensor) -> None:
        """Start ``rows`` at rest with voltages ``v`` (no oscillation energy)."""
        self.x[rows] = v
        self.psi[rows] = 0.0
        self.s[rows] = 0.0
        self.lp[rows] = 0.0

    def step(self, v: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
        """Advance the ``active`` rows (None: all) by one second; returns VO ``[n, channels]``."""
        psi = self.hp(v, self.x, self.psi)
        s = psi.square().mul_(self.c)
        lp = self.lp_filter(s, self.s, self.lp)
        if active is None:
            self.x, self.psi, self.s, self.lp = v, psi, s, lp
            return self.gain * lp
        m = active.view(-1, 1)
        self.x = torch.where(m, v, self.x)
        self.psi = torch.where(m, psi, self.psi)
        self.s = torch.where(m, s, self.s)
        self.lp = torch.where(m, lp, self.lp)
        return self.gain * self.lp

    @property
    def value(self) -> torch.Tensor:
        return self.gain * self.lp


def imbalance(v_bus: torch.Tensor) -> torch.Tensor:
    """VI of every three-phase bus from its phase voltages ``[..., buses, 3]``."""
    mean = v_bus.mean(dim=-1, keepdim=True)
    return ((v_bus - mean).abs().amax(dim=-1) / mean.squeeze(-1)).nan_to_num(0.0)
