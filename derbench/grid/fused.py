"""The elementwise part of one Z-bus iteration, and the per-row tap products, as C loops (the compiled engine).

Why: on the CPU a dense iteration of :class:`derbench.grid.torch_backend.TorchBackend` is one
matrix product and ~16 small eager ops on ``[b, Nb]`` complex tensors (``|U|^2``, ``rsqrt``,
the load-model polynomial, the complex product, the step norm, the damping mix, the region
check, the host sync of three flags); each costs a dispatch and a temporary, which at IEEE 37
sizes is most of the elementwise time. ``torch.compile`` does not pay: inductor generates no
code for complex ops, and on a real/imaginary rewrite of the same step each compiled call cost
~50-80 us of guards and wrappers on a 2-core CPU (as much as the eager ops it replaces; with the
recompiles on every new batch size the compiled step was 0.6-1.0x the eager one). So the
elementwise work is written once in C on the complex tensors' interleaved (real, imaginary)
storage (``derbench/native/src/fused_step.c``, built when the package is installed:
:mod:`derbench.native`) and called through ``ctypes``:

* :meth:`FusedStep.current`: ``J = (A + B/|U| + C/|U|^2) U`` from ``|U|^2`` and the
  coefficient planes (one pass, no temporaries);
* :meth:`FusedStep.check`: the step, its largest relative size per row, acceptance and growth,
  the damped next iterate, its ``|U|^2`` and region check, and the three "any" flags as the C
  function's return value (no tensor sync);
* :meth:`FusedStep.gather_mm`: ``base[r] + J[r] @ M[sel[r]]`` for every row, ``M`` the stacked
  matrices of the distinct tap settings (``-Zb^T`` or ``X^T``), ``sel`` each row's index: the
  product inside the compiled tap-controlled solve (:mod:`derbench.grid.fused_solve`), which
  replaces a ``torch.bmm`` over per-row matrix copies (each row streaming its own 16 KB ``Zb``
  on IEEE 37). Every output element is one sum over the branches in a fixed order (explicit
  FMAs, vectorised across the output columns only), so a row's bits depend on its own inputs,
  not on the other rows or on the batch size.

The shared matrix products, the table refreshes and the compaction stay in torch. The loops
evaluate the eager ops' expressions in C's own order and rounding, so they agree with the
torch engine to rounding, not bit for bit (tests/grid/test_fused.py), and both engines with
OpenDSS within the engines' contract (tests/envs/test_engines.py). Non-finite (diverged) rows
may spell their NaNs differently.
CPU only, float64 and float32, contiguous tensors.
"""

from __future__ import annotations

import ctypes

import torch

from derbench import native

__all__ = ["FusedStep", "available"]

_COMPLEX = {torch.float64: torch.complex128, torch.float32: torch.complex64}



def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    for suffix, real in (("", ctypes.c_double), ("f", ctypes.c_float)):
        cur, chk = getattr(lib, f"current_{suffix}"), getattr(lib, f"check_{suffix}")
        cur.argtypes, cur.restype = [i64, i64, p, p, p, p], None
        chk.argtypes, chk.restype = [i64, i64, p, p, p, p, p, p, real, p, p, p, p, p, p, p], ctypes.c_int
        gmm = getattr(lib, f"gather_mm_{suffix}")
        gmm.argtypes, gmm.restype = [i64, i64, i64, p, p, p, p, p, p, p], None
    lib.sel_in_range.argtypes, lib.sel_in_range.restype = [i64, p, i64], i64


_LIBRARY = native.Library("fused_step", "the compiled engine's power-flow iteration", _declare)
available = _LIBRARY.available


class FusedStep:
    """The fused loops of a dense iteration for one real ``dtype`` (float64 or float32): the
    two elementwise loops and the per-row product with a table of matrices (tap control)."""

    def __init__(self, dtype: torch.dtype):
        if dtype not in (torch.float64, torch.float32):
            raise ValueError(f"fused step: dtype must be float64 or float32, got {dtype}")
        lib, suffix = _LIBRARY.get(), "" if dtype == torch.float64 else "f"
        self._current, self._check = getattr(lib, f"current_{suffix}"), getattr(lib, f"check_{suffix}")
        self._gather_mm, self._sel_in_range = getattr(lib, f"gather_mm_{suffix}"), lib.sel_in_range
        self.dtype = dtype

    @staticmethod
    def table(matrices) -> torch.Tensor:
        """The stacked table :meth:`gather_mm` reads: complex ``[S, nb, nc]`` matrices (or a
        list of ``[nb, nc]``) -> real ``[S, nb, 2, nc]`` (each row's real, then imaginary part)."""
        m = torch.stack(list(matrices)) if not torch.is_tensor(matrices) else matrices
        return torch.stack([m.real, m.imag], dim=2).contiguous()

    def gather_mm(self, j: torch.Tensor, table: torch.Tensor, sel: torch.Tensor,
                  base: torch.Tensor | None = None) -> torch.Tensor:
        """``base[r] + j[r] @ M[sel[r]]`` for every row ``r``: ``j`` complex ``[b, nb]``, ``table``
        the real ``[S, nb, 2, nc]`` of :meth:`table`, ``sel`` int64 ``[b]`` (indices into it),
        ``base`` complex ``[b, nc]`` or None (zero); complex ``[b, nc]``. Each output
        element is one sum over ``k = 0..nb-1`` in order (fused multiply-adds), so a row's bits
        depend only on its own ``j``, matrix and ``base``: not on the other rows nor on ``b``; it
        reads only the ``S`` matrices, not one copy per row (cf. ``torch.bmm``)."""
        j, sel = j.contiguous(), sel.contiguous()
        b, nb = j.shape
        nc = table.shape[3]
        if table.dtype != self.dtype or j.dtype != _COMPLEX[self.dtype] or sel.dtype != torch.int64:
            raise TypeError(f"gather_mm: table {table.dtype}, j {j.dtype}, sel {sel.dtype} for a {self.dtype} step")
        if table.shape[1:3] != (nb, 2) or not table.is_contiguous():
            raise ValueError(f"gather_mm: table of shape {tuple(table.shape)} for j of shape {tuple(j.shape)}")
        if sel.shape != (b,) or self._sel_in_range(b, sel.data_ptr(), table.shape[0]) < 0:
            raise IndexError(f"gather_mm: sel of shape {tuple(sel.shape)} for {b} rows, its indices in [0, "
                             f"{table.shape[0]}) (the table's matrices)")
        out = torch.empty(b, nc, dtype=j.dtype, device="cpu")
        scratch = torch.empty(2, nc, dtype=self.dtype, device="cpu")
        if base is not None:
            base = base.contiguous()
            if base.shape != (b, nc) or base.dtype != j.dtype:
                raise ValueError(f"gather_mm: base {tuple(base.shape)} {base.dtype}, expected {(b, nc)} {j.dtype}")
        self._gather_mm(b, nb, nc, None if base is None else base.data_ptr(), j.data_ptr(), table.data_ptr(),
                        sel.data_ptr(), out.data_ptr(), scratch[0].data_ptr(), scratch[1].data_ptr())
        return out

    def current(self, u: torch.Tensor, vm2: torch.Tensor, abc: torch.Tensor) -> torch.Tensor:
        """Branch currents ``J = (A + B/|U| + C/|U|^2) U``: ``u`` complex ``[b, Nb]``, ``vm2`` its
        ``|U|^2``, ``abc`` the ``[b, 3, 2, Nb]`` coefficient planes; complex ``[b, Nb]``."""
        u, vm2, abc = u.contiguous(), vm2.contiguous(), abc.contiguous()
        j = torch.empty_like(u)
        self._current(vm2.shape[0], vm2.shape[1], u.data_ptr(), vm2.data_ptr(), abc.data_ptr(), j.data_ptr())
        return j

    def check(self, new, u, vm2, prev, lo2, hi2, tol2: float, beta):
        """One iterate's bookkeeping: ``new`` (complex ``[b, Nb]``) from ``u`` (``vm2 = |u|^2``),
        ``prev`` the rows' last squared step sizes, ``(lo2, hi2]`` the squared validity
        intervals, ``beta`` the damping factors (``[b, 1]``) or None. Returns ``err2, done,
        grow, nxt, vm2_next, stale_at, (any done, any grow, any stale)`` as the eager loop
        computes them (``nxt`` is ``new`` itself when ``beta`` is None)."""
        new, u, vm2, prev = new.contiguous(), u.contiguous(), vm2.contiguous(), prev.contiguous()
        lo2, hi2 = lo2.contiguous(), hi2.contiguous()
        b, nb = vm2.shape
        err2 = torch.empty(b, dtype=vm2.dtype, device="cpu")
        done, grow = torch.empty(b, dtype=torch.bool, device="cpu"), torch.empty(b, dtype=torch.bool, device="cpu")
        vm2n, stale = torch.empty_like(vm2), torch.empty(b, nb, dtype=torch.bool, device="cpu")
        if beta is None:
            nxt, beta_p = new, None
        else:
            beta = beta.contiguous()
            nxt, beta_p = torch.empty_like(new), beta.data_ptr()
        flags = self._check(b, nb, new.data_ptr(), u.data_ptr(), vm2.data_ptr(), prev.data_ptr(), lo2.data_ptr(),
                            hi2.data_ptr(), tol2, beta_p, err2.data_ptr(), done.data_ptr(), grow.data_ptr(),
                            nxt.data_ptr(), vm2n.data_ptr(), stale.data_ptr())
        return err2, done, grow, nxt, vm2n, stale, (bool(flags & 1), bool(flags & 2), bool(flags & 4))
