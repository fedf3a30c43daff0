"""The elementwise part of one dense Z-bus iteration as two fused C loops (``TorchBackend(fuse=True)``).

Why: on the CPU a dense iteration of :class:`derbench.grid.torch_backend.TorchBackend` is one
matrix product and ~16 small eager ops on ``[b, Nb]`` complex tensors (``|U|^2``, ``rsqrt``,
the load-model polynomial, the complex product, the step norm, the damping mix, the region
check, the host sync of three flags); each costs a dispatch and a temporary, which at IEEE 37
sizes is most of the elementwise time. ``torch.compile`` does not pay: inductor generates no
code for complex ops, and on a real/imaginary rewrite of the same step each compiled call cost
~50-80 us of guards and wrappers on a 2-core CPU (as much as the eager ops it replaces; with the
recompiles on every new batch size the compiled step was 0.6-1.0x the eager one). So the
elementwise work is written once in C on the complex tensors' interleaved (real, imaginary)
storage, compiled with the system C compiler at first use (~0.4 s) and called through
``ctypes``:

* :meth:`FusedStep.current`: ``J = (A + B/|U| + C/|U|^2) U`` from ``|U|^2`` and the
  coefficient planes (one pass, no temporaries);
* :meth:`FusedStep.check`: the step, its largest relative size per row, acceptance and growth,
  the damped next iterate, its ``|U|^2`` and region check, and the three "any" flags as the C
  function's return value (no tensor sync).

The matrix products, the table refreshes and the compaction stay in torch. The loops evaluate
the eager ops' expressions in the same order (``addcmul`` as a fused multiply-add, as torch's
vectorised kernel does; no other contraction, ``-ffp-contract=off``). Where the eager kernels
take their scalar tail loops (no FMA) the last bit can differ: on the recorded IEEE 37 workload
the iterates are bit for bit the eager ones, on IEEE 123 (95 branches, tap corrections) the node
voltages differ by up to ~4e-13 relative, with the same iteration counts and flags
(tests/grid/test_fused.py). Non-finite (diverged) rows may spell their NaNs differently.
CPU only, float64 and float32, contiguous tensors.
"""

from __future__ import annotations

import ctypes

import torch

from derbench.grid import _cbuild

__all__ = ["FusedStep", "available"]

_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#define DEF(T, SUF)                                                                          \
void current_##SUF(int64_t b, int64_t nb, const T *u, const T *vm2, const T *abc, T *j) {     \
    for (int64_t r = 0; r < b; r++) {                                                        \
        const T *a = abc + r * 6 * nb, *ur = u + r * 2 * nb, *v = vm2 + r * nb;              \
        T *jr = j + r * 2 * nb;                                                              \
        for (int64_t k = 0; k < nb; k++) {                                                   \
            T inv = (T)1 / sqrt##SUF(v[k]);                                                  \
            T g = fma##SUF(fma##SUF(a[4 * nb + k], inv, a[2 * nb + k]), inv, a[k]);          \
            T s = fma##SUF(fma##SUF(a[5 * nb + k], inv, a[3 * nb + k]), inv, a[nb + k]);     \
            T x = ur[2 * k], y = ur[2 * k + 1];                                              \
            jr[2 * k] = g * x - s * y;                                                       \
            jr[2 * k + 1] = g * y + s * x;                                                   \
        }                                                                                    \
    }                                                                                        \
}                                                                                            \
int check_##SUF(int64_t b, int64_t nb, const T *nw, const T *u, const T *vm2, const T *prev, \
                const T *lo2, const T *hi2, T tol2, const T *beta, T *err2, uint8_t *done,   \
                uint8_t *grow, T *nxt, T *vm2n, uint8_t *stale) {                            \
    int flags = 0;                                                                           \
    for (int64_t r = 0; r < b; r++) {                                                        \
        const T *nr = nw + r * 2 * nb, *ur = u + r * 2 * nb, *v = vm2 + r * nb;              \
        T m = -INFINITY;                                                                     \
        for (int64_t k = 0; k < nb; k++) {                                                   \
            T sr = nr[2 * k] - ur[2 * k], si = nr[2 * k + 1] - ur[2 * k + 1];                \
            T e = (sr * sr + si * si) / v[k];                                                \
            if (e > m || e != e) m = (m != m) ? m : e;  /* amax: NaN propagates */           \
        }                                                                                    \
        err2[r] = m;                                                                         \
        done[r] = m <= tol2;                                                                 \
        grow[r] = m > prev[r];                                                               \
        flags |= done[r] | (grow[r] << 1);                                                   \
        const T *x = nr;                                                                     \
        if (beta != 0) {  /* u + beta step (as addcmul with a complex beta) where beta < 1 */ \
            T bt = beta[r], *o = nxt + r * 2 * nb;                                           \
            int damp = bt < (T)1;                                                            \
            for (int64_t k = 0; k < 2 * nb; k += 2) {                                        \
                if (damp) {                                                                  \
                    T sr = nr[k] - ur[k], si = nr[k + 1] - ur[k + 1];                        \
                    o[k] = ur[k] + (sr * bt - si * (T)0);                                    \
                    o[k + 1] = ur[k + 1] + (sr * (T)0 + si * bt);                            \
                } else {                                                                     \
                    o[k] = nr[k];                                                            \
                    o[k + 1] = nr[k + 1];                                                    \
                }                                                                            \
            }                                                                                \
            x = o;                                                                           \
        }                                                                                    \
        T *w = vm2n + r * nb;                                                                \
        uint8_t *st = stale + r * nb;                                                        \
        const T *l = lo2 + r * nb, *h = hi2 + r * nb;                                        \
        int any = 0;                                                                         \
        for (int64_t k = 0; k < nb; k++) {                                                   \
            T q = x[2 * k] * x[2 * k] + x[2 * k + 1] * x[2 * k + 1];                         \
            w[k] = q;                                                                        \
            st[k] = (q <= l[k]) | (q > h[k]);                                                \
            any |= st[k];                                                                    \
        }                                                                                    \
        flags |= any << 2;                                                                   \
    }                                                                                        \
    return flags;                                                                            \
}
DEF(double, )
DEF(float, f)
"""
_FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-shared", "-fPIC"]


def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    for suffix, real in (("", ctypes.c_double), ("f", ctypes.c_float)):
        cur, chk = getattr(lib, f"current_{suffix}"), getattr(lib, f"check_{suffix}")
        cur.argtypes, cur.restype = [i64, i64, p, p, p, p], None
        chk.argtypes, chk.restype = [i64, i64, p, p, p, p, p, p, real, p, p, p, p, p, p, p], ctypes.c_int


_LIBRARY = _cbuild.LazyLibrary(_SOURCE, _FLAGS, "TorchBackend(fuse=True)'s fused step", _declare)
available = _cbuild.available


class FusedStep:
    """The two fused loops of a dense iteration for one real ``dtype`` (float64 or float32)."""

    def __init__(self, dtype: torch.dtype):
        if dtype not in (torch.float64, torch.float32):
            raise ValueError(f"fused step: dtype must be float64 or float32, got {dtype}")
        lib, suffix = _LIBRARY.get(), "" if dtype == torch.float64 else "f"
        self._current, self._check = getattr(lib, f"current_{suffix}"), getattr(lib, f"check_{suffix}")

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
