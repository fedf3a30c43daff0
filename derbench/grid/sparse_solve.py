"""SuperLU's factors solved for a whole batch of right-hand sides by one compiled kernel.

Why: on IEEE 8500 every sparse iteration of :class:`derbench.grid.torch_backend.TorchBackend`
is one solve of the network's factors for all ``b`` rows, and SuperLU's multi-RHS solve runs
at ~1 GFLOP/s there (docs/performance.md): the radial network's supernodes are tiny, so it
works one right-hand side after another on scalar complex arithmetic. The factors' pattern
is the same for every row, so the substitution is written once with the rows innermost: for
each unknown the ``b`` values sit next to each other (a row-major ``[n, b]`` right-hand side),
and every nonzero of ``L`` and ``U`` becomes one ``b``-long complex ``axpy`` that the compiler
vectorises. The workspace keeps each unknown's real and imaginary parts as two planes (the
interleaved input is split while it is read and interleaved again while the result is
written), so the ``axpy`` is plain real vector arithmetic.

The factors come from :func:`scipy.sparse.linalg.splu` (``Pr A Pc = L U``, ``L`` unit lower
triangular): ``A x = B`` is ``L y = Pr B`` (forward, row by row over the strictly lower
part of ``L`` in CSR), ``U z = y`` (backward over the strictly upper part of ``U``, times the
stored reciprocal of its diagonal) and ``x = Pc z``. The C source
(``derbench/native/src/sparse_lu.c``) is built when the package is installed
(:mod:`derbench.native`: ``-O3``, contractions to FMA allowed, on x86-64 also an x86-64-v3
build) and called through ``ctypes``. The results agree with ``SuperLU.solve`` to
rounding (largest difference per right-hand side < 1e-14 of its largest value on IEEE 8500's
network; not bit for bit: another order of the operations, FMAs, a reciprocal instead of a
division). On IEEE 8500 (8 531 unknowns, 58 800 entries in L + U, one core) a 32-row solve took
~1.9 ms against SuperLU's ~7.7 ms. CPU, complex128.
"""

from __future__ import annotations

import ctypes

import numpy as np
import scipy.sparse as sp

from derbench import native

__all__ = ["BatchLU", "available"]



def _declare(lib: ctypes.CDLL) -> None:
    lib.lu_solve.argtypes, lib.lu_solve.restype = [ctypes.c_int64] * 2 + [ctypes.c_void_p] * 12, None


_LIBRARY = native.Library("sparse_lu", "the batched sparse LU solve", _declare)
available = _LIBRARY.available


def _csr_part(m: sp.spmatrix, lower: bool):
    """The strictly lower (or upper) part of ``m`` in CSR: indptr, indices (int64), values
    (interleaved complex128)."""
    part = (sp.tril(m, -1) if lower else sp.triu(m, 1)).tocsr()
    part.sort_indices()
    return (part.indptr.astype(np.int64), part.indices.astype(np.int64),
            np.ascontiguousarray(part.data, dtype=np.complex128))


class BatchLU:
    """``A x = B`` for row-major ``[n, b]`` complex ``B`` with the factors of ``lu`` (a
    :class:`scipy.sparse.linalg.SuperLU` of the complex ``A``). Keeps one workspace per
    batch width: not for concurrent use from several threads."""

    def __init__(self, lu):
        n = lu.shape[0]
        lo, up = lu.L.tocsr(), lu.U.tocsr()
        diag = up.diagonal().astype(np.complex128)
        if not np.all(np.isfinite(1.0 / diag)) or not np.allclose(lo.diagonal(), 1.0):
            raise ValueError("BatchLU: expected a unit lower L and a nonsingular upper U")
        self.n = n
        self._lower, self._upper = _csr_part(lo, True), _csr_part(up, False)
        self._dinv = 1.0 / diag
        # Pr A Pc = L U: (Pr b)[perm_r[k]] = b[k]; x = Pc z: x[k] = z[perm_c[k]].
        self._src = np.argsort(lu.perm_r).astype(np.int64)
        self._dst = np.argsort(lu.perm_c).astype(np.int64)
        self._work: dict[int, np.ndarray] = {}
        self._fn = _LIBRARY.get().lu_solve

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^-1 b``: ``b`` complex ``[n, m]`` (or ``[n]``); complex128, row-major, same shape."""
        vec = b.ndim == 1
        b = np.ascontiguousarray(b.reshape(self.n, -1), dtype=np.complex128)
        m = b.shape[1]
        work = self._work.get(m)
        if work is None:
            work = self._work[m] = np.empty(self.n * 2 * m, dtype=np.float64)
        x = np.empty_like(b)
        (lp, li, lv), (up, ui, uv) = self._lower, self._upper
        ptr = lambda a: a.ctypes.data  # noqa: E731
        self._fn(self.n, m, ptr(lp), ptr(li), ptr(lv), ptr(up), ptr(ui), ptr(uv), ptr(self._dinv),
                 ptr(self._src), ptr(self._dst), ptr(b), ptr(work), ptr(x))
        return x[:, 0] if vec else x
