"""Time-mode regulator tap control, as OpenDSS's RegControl runs it, over a batch of rows.

OpenDSS (``Controls/RegControl.pas``, ``ControlMode=TIME``) samples the control after every
solve. With the sensed voltage ``v = |V_node| / ptratio`` outside ``vreg +- band / 2`` it
computes the tap change needed, ``pending = round((vreg - v) ptratio / V_base / 0.00625)``
(``V_base``: the controlled winding's base voltage), and, if not armed yet, arms an action
``delay_s`` later. When the action is due it moves one tap towards ``pending``; while taps
remain pending the next one follows ``tap_delay_s`` later. Back inside the band, the pending
change and the armed action are dropped. After a tap move OpenDSS solves the same second
again and samples once more; :meth:`TapControl.sample` is called again for those rows.

Rows are independent: each has its own clock (the simulator's second), tap and action.
"""

from __future__ import annotations

import torch

from derbench.grid.manifest import RegControlSpec

TAP_STEPS = 16  # +-16 steps of 0.625 %: OpenDSS's default MinTap 0.9 / MaxTap 1.1, 32 taps


class TapControl:
    """One controlled (ganged) regulator per row; see the module docstring."""

    def __init__(self, spec: RegControlSpec, n: int, *, base_v: float, device: torch.device | str = "cpu"):
        self.spec = spec
        self.base_v = float(base_v)
        dev = torch.device(device)
        self.tap = torch.full((n,), spec.tap, dtype=torch.long, device=dev)
        self.pending = torch.zeros(n, dtype=torch.long, device=dev)  # taps still wanted
        self.armed = torch.zeros(n, dtype=torch.bool, device=dev)
        self.due = torch.zeros(n, dtype=torch.long, device=dev)  # second the armed action runs

    def reset(self, rows: torch.Tensor, taps: torch.Tensor) -> None:
        self.tap[rows] = taps.to(self.tap.device)
        self.pending[rows] = 0
        self.armed[rows] = False
        self.due[rows] = 0

    def sample(self, t: torch.Tensor, v_sensed: torch.Tensor, rows: torch.Tensor) -> None:
        """Sample the control of the rows in the bool mask ``rows`` at their seconds ``t``;
        ``v_sensed``: the sensed node-to-ground magnitude in volts, ``[n]``."""
        s = self.spec
        if s.max_tap_change == 0:  # OpenDSS: MaxTapChange 0 fixes the tap
            self.pending = torch.where(rows, 0, self.pending)
            return
        v = v_sensed / s.ptratio
        out = (s.vreg - v).abs() > s.band / 2.0
        # torch.round rounds half to even, as Delphi's Round in RegControl.pas.
        need = torch.round((s.vreg - v) * s.ptratio / self.base_v / 0.00625).to(torch.long)
        pending = torch.where(out, need, 0)
        can_move = torch.where(pending > 0, self.tap < TAP_STEPS, self.tap > -TAP_STEPS)
        arm = rows & out & (pending != 0) & ~self.armed & can_move
        self.due = torch.where(arm, t + int(round(s.delay_s)), self.due)
        self.pending = torch.where(rows, pending, self.pending)
        self.armed = torch.where(rows, (self.armed & out) | arm, self.armed)

    def act(self, t: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Run the actions due at ``t`` on the rows in ``rows``; returns the bool mask of the
        rows whose tap moved (their new positions are in ``tap``)."""
        due = rows & self.armed & (self.due <= t)
        if not bool(due.any()):
            return due
        step = torch.sign(self.pending)
        fire = due & (step != 0)
        new_tap = (self.tap + step).clamp(-TAP_STEPS, TAP_STEPS)
        moved = fire & (new_tap != self.tap)
        self.tap = torch.where(fire, new_tap, self.tap)
        left = torch.where(fire, self.pending - step, self.pending)
        self.pending = torch.where(due, left, self.pending)
        more = fire & (left != 0)
        self.due = torch.where(more, t + int(round(self.spec.tap_delay_s)), self.due)
        self.armed = torch.where(due, more, self.armed)
        return moved
