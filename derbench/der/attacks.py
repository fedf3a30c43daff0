"""Attacks on the compromised parts of the inverters, vectorised over scenarios.

The attacker part of every inverter (share ``p``) runs the default curve until the attack
starts (200 s into the controlled episode), then the attacker's curve (model-facts.md,
"Attacks"):

* oscillation: ``eta = mean|v| over the last 10 s + [-0.001, 0, 0, 0.001, 0.002]``, a very
  steep curve centred on each inverter's own operating point;
* imbalance: the default curve shifted by -0.1 pu on phase a, +0.1 on b, -0.1 on c
  (three-phase inverters unshifted).

Re-arming variants (off by default): the oscillation attack re-centres its curve on the
present operating point when the worst VO has stayed below 0.02 for a 40 s countdown; the
imbalance attack, when the worst VI has stayed below 0.012 for 40 s, rotates its shift
pattern to the next phase (a->b->c), derbench's reading of "re-triggers".

``compiled=True`` (the compiled engine, CPU, no re-arming): the per-second record and the
launch / stop test run as one C loop (``derbench/native/src/attack_record.c``); the seconds
that launch or stop an attack take the eager code (tests/der/test_attacks.py).
"""

from __future__ import annotations

import ctypes

import torch

from derbench import native

KINDS = ("none", "oscillation", "imbalance")
NONE, OSCILLATION, IMBALANCE = 0, 1, 2


def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.attack_record.argtypes = [i64, i64, i64, p, p, p, p, p, p, p, p]
    lib.attack_record.restype = ctypes.c_int


_LIBRARY = native.Library("attack_record", "the fused attack record", _declare)


class AttackState:
    """Launch times, attacker breakpoints and re-arming countdowns of ``n`` scenarios."""

    def __init__(
        self,
        n: int,
        phase: torch.Tensor,
        eta_default: torch.Tensor,
        *,
        osc_offsets=(-0.001, 0.0, 0.0, 0.001, 0.002),
        imb_shift=(-0.1, 0.1, -0.1),
        window_s: int = 10,
        rearm: bool = False,
        rearm_vo: float = 0.02,
        rearm_vi: float = 0.012,
        countdown_s: int = 40,
        compiled: bool = False,
    ):
        dtype, device = eta_default.dtype, eta_default.device
        if compiled and (device.type != "cpu" or dtype != torch.float64):
            raise ValueError(f"the fused attack record runs on float64 CPU tensors, not {dtype} on {device}")
        self._lib = _LIBRARY.get() if compiled and not rearm else None  # (re-arming: the eager code)
        self.n, self.n_inv = n, phase.numel()
        self.phase = phase
        self.eta_default = eta_default  # [n_inv, 5]
        self.osc_offsets = torch.tensor(osc_offsets, dtype=dtype, device=device)
        self.imb_shift = torch.tensor(imb_shift, dtype=dtype, device=device)
        self.window_s, self.rearm = window_s, rearm
        self.rearm_vo, self.rearm_vi, self.countdown_s = rearm_vo, rearm_vi, countdown_s
        li = lambda v: torch.full((n,), v, dtype=torch.long, device=device)  # noqa: E731
        self.kind, self.start, self.end = li(NONE), li(0), li(0)
        self.launched = torch.zeros(n, dtype=torch.bool, device=device)
        self.countdown, self.rotation = li(countdown_s), li(0)
        self.v_hist = torch.zeros(n, window_s, self.n_inv, dtype=dtype, device=device)
        self._rows = torch.arange(n, device=device)
        self._none = self._rows[:0]  # (compiled: the rows changed when none are, made once)

    def reset(self, rows, kind, start_s, end_s, v: torch.Tensor) -> None:
        self.kind[rows], self.start[rows], self.end[rows] = kind, start_s, end_s
        self.launched[rows] = False
        self.countdown[rows] = self.countdown_s
        self.rotation[rows] = 0
        self.v_hist[rows] = v.unsqueeze(1)

    def active(self, t: torch.Tensor) -> torch.Tensor:
        """Rows whose attack acts at controlled second ``t``."""
        return self.launched & (t < self.end)

    def _imbalance_eta(self, rows: torch.Tensor) -> torch.Tensor:
        shifts = torch.stack(
            [torch.roll(self.imb_shift, int(k)) for k in self.rotation[rows].tolist()]
        ) if len(rows) else self.imb_shift.new_zeros(0, 3)
        per_inv = torch.where(
            self.phase < 3,
            shifts[:, self.phase.clamp(max=2)],
            torch.zeros((), dtype=shifts.dtype, device=shifts.device),
        )
        return self.eta_default + per_inv.unsqueeze(-1)

    def step(self, t, v_inv, vo_worst, vi_worst, active):
        """Record the second ``t`` (per row) and return ``(rows, eta)`` of changed attacker curves.

        ``v_inv`` are the inverters' raw voltages of this second; ``vo_worst``/``vi_worst`` the
        feeder's worst observer values; only ``active`` rows move.
        """
        if self._lib is not None:  # (the record written, and nothing launches or stops: done)
            if not self._fused_record(t, v_inv, active):
                return self._none, None
        else:
            slot = t.remainder(self.window_s)
            self.v_hist[self._rows, slot] = torch.where(active.view(-1, 1), v_inv, self.v_hist[self._rows, slot])
        window = (t >= self.start) & (t < self.end)
        launch = active & (self.kind != NONE) & ~self.launched & window
        stop = active & self.launched & (t >= self.end)
        if not self.rearm and not bool((launch | stop).any()):
            return self._rows[:0], None
        recentre = torch.zeros_like(launch)
        if self.rearm:
            quiet = torch.where(
                self.kind == OSCILLATION, vo_worst < self.rearm_vo, vi_worst < self.rearm_vi
            )
            counting = active & self.launched & ~stop & quiet
            self.countdown = torch.where(
                counting, self.countdown - 1,
                torch.where(active, torch.full_like(self.countdown, self.countdown_s), self.countdown),
            )
            recentre = counting & (self.countdown <= 0)
            self.countdown = torch.where(recentre, self.countdown_s, self.countdown)
            self.rotation = torch.where(recentre & (self.kind == IMBALANCE), self.rotation + 1, self.rotation)
        self.launched |= launch
        self.launched &= ~stop
        changed = launch | stop | recentre
        rows = changed.nonzero().flatten()
        if len(rows) == 0:
            return rows, None
        eta = self.eta_default.expand(len(rows), -1, -1).clone()
        osc = (self.kind[rows] == OSCILLATION) & ~stop[rows]
        if osc.any():
            centre = self.v_hist[rows[osc]].mean(dim=1)  # [k, n_inv]: mean |v| of the last 10 s
            eta[osc] = centre.unsqueeze(-1) + self.osc_offsets
        imb = (self.kind[rows] == IMBALANCE) & ~stop[rows]
        if imb.any():
            eta[imb] = self._imbalance_eta(rows[imb])
        return rows, eta

    def _fused_record(self, t, v_inv, active) -> bool:
        t, v, active = t.contiguous(), v_inv.to(torch.float64).contiguous(), active.contiguous()
        if v.shape != (self.n, self.n_inv) or not self.v_hist.is_contiguous():
            raise ValueError(f"attack record: voltages {tuple(v.shape)}, expected {(self.n, self.n_inv)}")
        return bool(self._lib.attack_record(
            self.n, self.n_inv, self.window_s, t.data_ptr(), v.data_ptr(), active.data_ptr(),
            self.kind.contiguous().data_ptr(), self.launched.contiguous().data_ptr(),
            self.start.contiguous().data_ptr(), self.end.contiguous().data_ptr(), self.v_hist.data_ptr()))
