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

``compiled=True`` (the compiled engine, CPU) runs :meth:`TapControl.sample` and
:meth:`TapControl.act` as one C loop each (``derbench/native/src/tap_control.c``) instead of
~25 eager ops, updating the state tensors in place: the same expressions in the same order, so
the same bits (tests/grid/test_regulator.py).
"""

from __future__ import annotations

import ctypes
import operator

import torch

from derbench import native
from derbench.grid.manifest import RegControlSpec

TAP_STEPS = 16  # +-16 steps of 0.625 %: OpenDSS's default MinTap 0.9 / MaxTap 1.1, 32 taps


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
    lib.tap_sample.argtypes, lib.tap_sample.restype = [i64, p, p, p, p, f64, f64, f64, f64, i64, i64, p, p, p, p], None
    lib.tap_act.argtypes, lib.tap_act.restype = [i64, p, p, p, i64, i64, p, p, p, p, p], ctypes.c_int


_LIBRARY = native.Library("tap_control", "the fused tap control", _declare)


class TapControl:
    """One controlled (ganged) regulator per row; see the module docstring."""

    def __init__(self, spec: RegControlSpec, n: int, *, base_v: float, device: torch.device | str = "cpu",
                 compiled: bool = False):
        self.spec = spec
        self.base_v = float(base_v)
        dev = torch.device(device)
        if compiled and dev.type != "cpu":
            raise ValueError(f"fused tap control runs on the CPU, not on {dev}")
        self._lib = _LIBRARY.get() if compiled else None
        self.tap = torch.full((n,), spec.tap, dtype=torch.long, device=dev)
        self.pending = torch.zeros(n, dtype=torch.long, device=dev)  # taps still wanted
        self.armed = torch.zeros(n, dtype=torch.bool, device=dev)
        self.due = torch.zeros(n, dtype=torch.long, device=dev)  # second the armed action runs
        self._seen = None  # compiled=True: the state tensors last checked

    def reset(self, rows: torch.Tensor, taps: torch.Tensor) -> None:
        self.tap[rows] = taps.to(self.tap.device)
        self.pending[rows] = 0
        self.armed[rows] = False
        self.due[rows] = 0

    def sample(self, t: torch.Tensor, v_sensed: torch.Tensor, rows: torch.Tensor,
               also: torch.Tensor | None = None) -> None:
        """Sample the control of the rows in the bool mask ``rows`` (and in ``also``, when
        given) at their seconds ``t``; ``v_sensed``: the sensed node-to-ground magnitude in
        volts, ``[n]``."""
        s = self.spec
        if self._lib is not None and s.max_tap_change != 0:
            self._fused_sample(t, v_sensed, rows, also)
            return
        if also is not None:
            rows = rows & also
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
        return self.act_any(t, rows)[0]

    def act_any(self, t: torch.Tensor, rows: torch.Tensor,
                also: torch.Tensor | None = None) -> tuple[torch.Tensor, bool]:
        """:meth:`act` on the rows in ``rows`` (and in ``also``, when given), and whether any
        tap moved."""
        if self._lib is not None:
            return self._fused_act(t, rows, also)
        if also is not None:
            rows = rows & also
        due = rows & self.armed & (self.due <= t)
        if not bool(due.any()):
            return due, False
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
        return moved, bool(moved.any())

    # -- compiled=True: the same updates as one C loop each, in place -------------------------
    # (The eager updates rebind the state tensors; nothing holds the old ones, and the C loops
    # read each row's old values before writing them.)
    def _checked(self, t, v, *masks) -> None:
        """Check the clock ``t``, the voltages ``v`` (None: none) and the masks as the C loops
        read them; the state and ``t`` only when they are not the tensors checked last time."""
        state = (self.tap, self.pending, self.armed, self.due, t)
        seen = self._seen is not None and all(map(operator.is_, self._seen, state))
        todo = () if seen else zip(state, (torch.long, torch.long, torch.bool, torch.long, torch.long))
        for x, dtype in (*todo, *(() if v is None else ((v, torch.float64),)),
                         *((m, torch.bool) for m in masks if m is not None)):
            if x.dtype != dtype or x.shape != self.tap.shape or not x.is_contiguous() or not x.is_cpu:
                raise ValueError(f"fused tap control: a state, clock, voltage or mask tensor {x.dtype} "
                                 f"{tuple(x.shape)} on {x.device}, wanted contiguous {dtype} {tuple(self.tap.shape)} "
                                 "on the CPU")
        self._seen = state

    def _fused_sample(self, t, v_sensed, rows, also) -> None:
        s = self.spec
        self._checked(t, v_sensed, rows, also)
        self._lib.tap_sample(len(t), t.data_ptr(), v_sensed.data_ptr(), rows.data_ptr(),
                             None if also is None else also.data_ptr(), s.vreg, s.band / 2.0, s.ptratio, self.base_v,
                             int(round(s.delay_s)), TAP_STEPS, self.tap.data_ptr(), self.pending.data_ptr(),
                             self.armed.data_ptr(), self.due.data_ptr())

    def _fused_act(self, t, rows, also) -> tuple[torch.Tensor, bool]:
        self._checked(t, None, rows, also)
        moved = torch.empty_like(rows)
        any_moved = self._lib.tap_act(len(t), t.data_ptr(), rows.data_ptr(), None if also is None else also.data_ptr(),
                                      int(round(self.spec.tap_delay_s)),
                                      TAP_STEPS, self.tap.data_ptr(), self.pending.data_ptr(), self.armed.data_ptr(),
                                      self.due.data_ptr(), moved.data_ptr())
        return moved, bool(any_moved)
