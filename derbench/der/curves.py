"""IEEE 1547 Volt-VAR / Volt-Watt curves with Volt-Watt precedence.

Breakpoints ``eta = [eta1, ..., eta5]`` (pu), filtered voltage ``v``, available PV power
``P_avail`` and apparent-power rating ``S``; load sign convention (negative = injected):

    p = -P_avail                                   v <= eta4
    p = -P_avail (eta5 - v) / (eta5 - eta4)        eta4 < v < eta5   (Volt-Watt curtails)
    p = 0                                          v >= eta5
    q_avail = sqrt(S^2 - p^2)                      (what Volt-Watt leaves for VARs)
    q = -q_avail                                   v <= eta1         (inject VARs)
    q   linear -q_avail -> 0                       eta1 < v < eta2
    q = 0                                          eta2 <= v <= eta3
    q   linear 0 -> +q_avail                       eta3 < v < eta4   (absorb VARs)
    q = +q_avail                                   v >= eta4
    p = q = 0                                      no sun (P_avail <= 1e-3 S)

(model-facts.md, "Setpoint logic"; paper Figs. 2-3.) Written with clamped ramps so equal
breakpoints (eta2 = eta3 in the defaults) need no special case.
"""

from __future__ import annotations

import torch

NO_SUN = 1e-3  # P_avail below this share of the rating counts as no sun


def _ramp(v: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """0 below ``lo``, 1 above ``hi``, linear between (a step where lo == hi)."""
    width = (hi - lo).clamp_min(1e-12)
    return ((v - lo) / width).clamp(0.0, 1.0)


def volt_var_volt_watt(
    v: torch.Tensor, eta: torch.Tensor, p_avail: torch.Tensor, s_rated: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Active and reactive setpoints ``(p, q)``; ``eta`` has a trailing dimension of 5."""
    e1, e2, e3, e4, e5 = eta.unbind(-1)
    p = -p_avail * (1.0 - _ramp(v, e4, e5))
    q_avail = (s_rated * s_rated - p * p).clamp_min(0.0).sqrt()
    q = q_avail * (_ramp(v, e3, e4) - (1.0 - _ramp(v, e1, e2)))
    sun = p_avail > NO_SUN * s_rated
    zero = torch.zeros((), dtype=p.dtype, device=p.device)
    return torch.where(sun, p, zero), torch.where(sun, q, zero)
