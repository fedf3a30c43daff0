"""A whole dense Z-bus solve under tap control as one C call: the compiled engine's tap-controlled solve.

Why: with a regulator under tap control (IEEE 37) every fused iteration of
:meth:`derbench.grid.torch_backend.TorchBackend._iterate` is three C calls
(:mod:`derbench.grid.fused`: ``current``, ``gather_mm``, ``check``) plus the table refreshes,
the damping update and the acceptance bookkeeping as eager torch ops, in a Python loop. At
training sizes (16 rows x 32 branches, ~6 iterations) the arithmetic is ~1 us per row and
iteration, and the ~20-30 us of ctypes, tensor allocation and dispatch per call were the cost
(~1.3 ms per solve at B = 16). :meth:`FusedSolve.solve` runs the slot weights
(``LoadModels.weights``), the whole loop and the node voltages ``V = V0 - J X`` of one solve
in C instead: one call, its buffers allocated by the caller (~0.2 ms per solve at B = 16).

It is the compiled engine's only tap-controlled solve (the torch engine's is the eager
:meth:`~derbench.grid.fixed_point.FixedPoint._iterate`); the two agree within the solver's
tolerance, row for row (tests/grid/test_fused_solve.py). The per-row arithmetic is
:mod:`derbench.grid.fused`'s kernels themselves, compiled into its library from their source
(``derbench/native/src/fused_solve.c`` includes ``fused_step_body.h``) and called one row at
a time; the rest follows the eager loop, with the same lockstep semantics:

* every iterating row takes iteration ``it`` before any takes ``it + 1``; a row keeps its first
  accepted iterate (``new`` and the currents it came from) but goes on iterating, refreshing
  its tables and damping state, until every row is finished (accepted, or a non-finite step)
  or, in a batch of at least 64 rows, at least half of them are: then the finished rows leave;
  ``tables``, ``lo``, ``hi`` are updated in place, so a row's are those of the iterate at which
  it left; the "every row diverged" stop (every 8th iteration, no row accepted, no finite step);
* region refreshes as ``TorchBackend._refresh``, ``LoadModels.branch_tables`` and
  ``LoadModels.coefficients`` compute them (``A = fma(T_1, w_1, T_0 w_0)``); a refreshed row
  restarts its growth test (``prev = inf``) and does not count as growing;
* :class:`derbench.grid.damping.Damping` with ``per_branch=False``: per-row growth and region
  change counts, ``beta`` halved (down to 1/8) and doubled back after ``UNDAMP_AFTER`` calm
  steps since the row's own last halving;
* the returned ``U`` / ``J`` of rows that did not converge as the Python loop leaves them (the
  iterate at which the first row was accepted; zero after a compaction; the last iterate when
  no row was ever accepted).

CPU only, float64 and float32.
"""

from __future__ import annotations

import ctypes
import operator

import torch

from derbench import native
from derbench.grid.loadmodels import N_REGIONS, LoadModels

__all__ = ["FusedSolve", "available"]

_COMPLEX = {torch.float64: torch.complex128, torch.float32: torch.complex64}


def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    for suffix, real in (("", ctypes.c_double), ("f", ctypes.c_float)):
        fn = getattr(lib, f"solve_{suffix}")
        fn.argtypes, fn.restype = [i64] * 7 + [real] + [p] * 22, i64


_LIBRARY = native.Library("fused_solve", "the compiled engine's tap-controlled solve", _declare)
available = _LIBRARY.available


class FusedSolve:
    """The whole dense solve under tap control for the load ``models`` (their dtype: float64
    or float32; CPU tensors)."""

    def __init__(self, models: LoadModels):
        dtype, ns, nb = models.table.dtype, models.slots, models.n_branches
        if dtype not in _COMPLEX:
            raise ValueError(f"fused solve: dtype must be float64 or float32, got {dtype}")
        self._solve = getattr(_LIBRARY.get(), "solve_" + ("" if dtype == torch.float64 else "f"))
        self.dtype, self.cdtype, self.slots, self.n_branches = dtype, _COMPLEX[dtype], ns, nb
        self.n_power = models.n_power
        # The load models' fixed tensors: checked and pointed at once.
        fixed = {"owner2": (models.owner2, torch.int64, (ns * 2 * nb,)),
                 "scale2": (models.scale2, dtype, (ns, 2, nb)),
                 "table": (models.table, dtype, (ns * nb * N_REGIONS, 8)),
                 "t_low": (models.t_low, dtype, (ns, nb)), "t_min": (models.t_min, dtype, (ns, nb)),
                 "t_max": (models.t_max, dtype, (ns, nb))}
        bad = [f"{k} {tuple(x.shape)} {x.dtype}" for k, (x, d, s) in fixed.items() if x.dtype != d or x.shape != s]
        if bad:
            raise ValueError(f"fused solve: load models with {', '.join(bad)} ({ns} slots, {nb} branches)")
        self._models = [x.contiguous() for x, _, _ in fixed.values()]  # (kept alive: the kernel reads them)
        self._ptrs = [x.data_ptr() for x in self._models]
        # The kernel's scratch, grown to the largest solve so far (its layout follows b).
        self._real, self._ints = torch.empty(0, dtype=dtype), torch.zeros(4, dtype=torch.int64)
        self._checked = None  # (b, the persistent arguments) last checked

    @property
    def counts(self) -> torch.Tensor:
        """The last solve's damping halvings, entries refreshed before and in the loop, compactions."""
        return self._ints[:4]

    def solve(self, power, u, tables, lo, hi, u0, v0, sel, zbt, xt, tol2: float, max_iterations: int):
        """``TorchBackend.solve``'s weights, ``_iterate`` and node voltages on the tap-control
        path, from the loads' and inverters' ``power`` (``[b, 2 n_power]``, kW then kvar, as
        :meth:`LoadModels.weights` reads it), the branch voltages ``u`` (complex ``[b, Nb]``),
        the coefficient ``tables`` (``[b, K, 3, 2, Nb]``) valid in ``(lo, hi]`` (``[b, Nb]``; all
        three contiguous, updated in place), the no-load voltages ``u0`` (complex ``[b, Nb]``)
        and ``v0`` (complex128 ``[b, n]``), ``sel`` (int64 ``[b]``) each row's index into the
        settings' tables :meth:`FusedStep.table` of ``-Zb^T`` (``zbt``, ``[S, Nb, 2, Nb]``) and
        ``X^T`` (``xt``, ``[S, Nb, 2, n]``). Returns ``(converged, U, J, V, changed,
        iterations, every row converged)``, ``V = v0 - J X`` complex128. The arguments that
        persist across calls are checked when they are not the tensors of the last call."""
        if u.dim() != 2:
            raise ValueError(f"fused solve: u of shape {tuple(u.shape)}")
        power, u, u0, v0, sel = power.contiguous(), u.contiguous(), u0.contiguous(), v0.contiguous(), sel.contiguous()
        b, nb = u.shape
        key = (b, tables, lo, hi, u0, v0, sel, zbt, xt)
        if self._checked is None or self._checked[0] != b or not all(map(operator.is_, self._checked[1:], key[1:])):
            self._check(power, u, tables, lo, hi, u0, v0, sel, zbt, xt)
            self._checked = key  # (strong references: `is` cannot match a reused id)
        elif (nb != self.n_branches or u.dtype != self.cdtype or power.dtype != self.dtype
              or power.shape != (b, 2 * self.n_power) or not u.is_cpu or not power.is_cpu):
            self._check(power, u, tables, lo, hi, u0, v0, sel, zbt, xt)  # (raises)
        ns, real, nc = self.slots, self.dtype, xt.shape[-1]
        size = b * (15 * nb + 2 * ns * nb + 2 * nc + 3) + 3 * nb + 2 * max(nb, nc)
        if self._real.numel() < size:
            self._real = torch.empty(size, dtype=real)
        if self._ints.numel() < 4 + 6 * b + (nb + 7) // 8:
            self._ints = torch.empty(4 + 6 * b + (nb + 7) // 8, dtype=torch.int64)
        conv, out = torch.empty(b, dtype=torch.bool), torch.empty(2, b, nb, dtype=self.cdtype)
        v = torch.empty(b, nc, dtype=torch.complex128)
        ptr = out.data_ptr()
        ret = self._solve(b, nb, ns, zbt.shape[0], nc, power.shape[1], max_iterations, tol2, power.data_ptr(),
                          *self._ptrs[:2], u.data_ptr(), u0.data_ptr(),
                          v0.data_ptr(), zbt.data_ptr(), xt.data_ptr(), sel.data_ptr(), *self._ptrs[2:],
                          tables.data_ptr(), lo.data_ptr(), hi.data_ptr(), conv.data_ptr(), ptr,
                          ptr + b * nb * out.element_size(), v.data_ptr(), self._real.data_ptr(), self._ints.data_ptr())
        if ret < 0:
            raise IndexError(f"fused solve: a setting index in sel is outside the tables' {zbt.shape[0]}")
        u_out, j_out = out.unbind(0)
        return conv, u_out, j_out, v, bool(ret & 1), ret >> 2, bool(ret & 2)

    def _check(self, power, u, tables, lo, hi, u0, v0, sel, zbt, xt) -> None:
        """Raise unless the arguments have :meth:`solve`'s dtypes, shapes and layouts."""
        if u.dim() != 2 or xt.dim() != 4:
            raise ValueError(f"fused solve: u of shape {tuple(u.shape)}, xt of shape {tuple(xt.shape)}")
        b, nb = u.shape
        ns, real, cplx = self.slots, self.dtype, self.cdtype
        if (u.dtype != cplx or u0.dtype != cplx or v0.dtype != torch.complex128 or sel.dtype != torch.int64
                or power.dtype != real or tables.dtype != real or lo.dtype != real or hi.dtype != real
                or zbt.dtype != real or xt.dtype != real):
            raise TypeError(f"fused solve: u {u.dtype}, u0 {u0.dtype}, v0 {v0.dtype}, sel {sel.dtype}, power {power.dtype},"
                            f" tables {tables.dtype}, lo {lo.dtype}, hi {hi.dtype}, zbt {zbt.dtype}, xt {xt.dtype}"
                            f" for a {real} solve (complex: {cplx}, v0: complex128)")
        n_set, nc = zbt.shape[0], xt.shape[-1]
        if (nb != self.n_branches or power.shape != (b, 2 * self.n_power) or tables.shape != (b, ns, 3, 2, nb)
                or lo.shape != (b, nb) or hi.shape != (b, nb) or u0.shape != (b, nb) or v0.shape != (b, nc)
                or sel.shape != (b,) or zbt.shape != (n_set, nb, 2, nb) or xt.shape != (n_set, nb, 2, nc)):
            raise ValueError(f"fused solve: shapes power {tuple(power.shape)}, u {tuple(u.shape)}, tables "
                             f"{tuple(tables.shape)}, lo {tuple(lo.shape)}, hi {tuple(hi.shape)}, u0 {tuple(u0.shape)}, "
                             f"v0 {tuple(v0.shape)}, sel {tuple(sel.shape)}, zbt {tuple(zbt.shape)}, xt {tuple(xt.shape)}"
                             f" ({ns} slots, {self.n_branches} branches, {self.n_power} powers)")
        every = (power, u, tables, lo, hi, u0, v0, sel, zbt, xt)
        if not all(x.is_contiguous() and x.is_cpu for x in every):
            raise ValueError("fused solve: power, u, tables, lo, hi (updated in place), u0, v0, sel, zbt and xt must be "
                             "contiguous CPU tensors")
