"""A whole dense Z-bus solve under tap control as one compiled C call (``TorchBackend(fuse=True)``).

Why: with a regulator under tap control (IEEE 37) every fused iteration of
:meth:`derbench.grid.torch_backend.TorchBackend._iterate` is three C calls
(:mod:`derbench.grid.fused`: ``current``, ``gather_mm``, ``check``) plus the table refreshes,
the damping update and the acceptance bookkeeping as eager torch ops, in a Python loop. At
training sizes (16 rows x 32 branches, ~6 iterations) the arithmetic is ~1 us per row and
iteration, and the ~20-30 us of ctypes, tensor allocation and dispatch per call were the cost
(~1.3 ms per solve at B = 16). :meth:`FusedSolve.solve` runs the slot weights
(``LoadModels.weights``), the whole loop and the node voltages ``V = V0 - J X`` of one solve
in C instead: one call, its buffers allocated by the caller (~0.2 ms per solve at B = 16).

It replays the per-iteration fused path bit for bit (tests/grid/test_fused_solve.py), NaNs
included. The per-row arithmetic is :mod:`derbench.grid.fused`'s kernels themselves, compiled
here from their source and called one row at a time (``noipa``: compiled as there, not inlined
into the loop, where another operand order could spell a NaN otherwise); the rest follows the
torch ops it replaces (``-ffp-contract=off``), with the same lockstep semantics:

* every iterating row takes iteration ``it`` before any takes ``it + 1``; a row keeps its first
  accepted iterate (``new`` and the currents it came from) but goes on iterating, refreshing
  its tables and damping state, until every row is finished (accepted, or a non-finite step)
  or, in a batch of at least 64 rows, at least half of them are: then the finished rows leave;
  ``tables``, ``lo``, ``hi`` are updated in place, so a row's are those of the iterate at which
  it left; the "every row diverged" stop (every 8th iteration, no row accepted, no finite step);
* region refreshes as ``TorchBackend._refresh``, ``LoadModels.branch_tables`` and
  ``LoadModels.coefficients`` compute them (torch's ``addcmul`` rounds as a fused multiply-add,
  in its vectorised and in its scalar loops: ``A = fma(T_1, w_1, T_0 w_0)``); a refreshed row
  restarts its growth test (``prev = inf``) and does not count as growing;
* :class:`derbench.grid.damping.Damping` with ``per_branch=False``: per-row growth and region
  change counts, ``beta`` halved (down to 1/8) and doubled back after ``UNDAMP_AFTER`` calm
  steps since the row's own last halving;
* the returned ``U`` / ``J`` of rows that did not converge as the Python loop leaves them (the
  iterate at which the first row was accepted; zero after a compaction; the last iterate when
  no row was ever accepted).

Only ``|U|^2`` of the starting point stays in torch (``u * conj(u)``: its scalar tail loop
rounds otherwise than its vectorised one). CPU only, float64 and float32.
"""

from __future__ import annotations

import ctypes
import operator

import torch

from derbench import cbuild
from derbench.grid import fused
from derbench.grid.damping import DAMP_AFTER, HOP_AFTER, UNDAMP_AFTER
from derbench.grid.loadmodels import N_REGIONS, LoadModels

__all__ = ["FusedSolve", "available"]

_COMPLEX = {torch.float64: torch.complex128, torch.float32: torch.complex64}

# fused.py's kernels are compiled into this library from their own source, and called one row
# at a time: noipa keeps each as it is compiled there (no inlining or cloning into the solve,
# which could change the operand order of an instruction and so the spelling of a NaN); hidden,
# so that the calls bind to these copies (not through the PLT to a same-named global symbol).
_ATTR = '__attribute__((noipa, visibility("hidden")))'
_PROTOTYPES = "#include <stdint.h>\n" + "".join(
    f"void current_{s}(int64_t, int64_t, const {t} *, const {t} *, const {t} *, {t} *) {_ATTR};\n"
    f"int check_{s}(int64_t, int64_t, const {t} *, const {t} *, const {t} *, const {t} *, const {t} *,"
    f" const {t} *, {t}, const {t} *, {t} *, uint8_t *, uint8_t *, {t} *, {t} *, uint8_t *) {_ATTR};\n"
    f"void gather_mm_{s}(int64_t, int64_t, int64_t, const {t} *, const {t} *, const {t} *, const int64_t *,"
    f" {t} *, {t} *restrict, {t} *restrict) {_ATTR};\n"
    for t, s in (("double", ""), ("float", "f")))

# The body of DEF(T, SUF), one C function per real type. It is spliced into a macro below (one
# line continuation per line), so it must hold /* */ comments only.
_BODY = r"""
/* One (row, branch) entry's tables re-read at |U|^2 = q: LoadModels.branch_tables (region =
   thresholds below |U|; lo / hi the tightest bounds over the slots), then the entry's
   coefficients as LoadModels.coefficients rounds them. Pointers at the row. */
static void refresh_##SUF(int64_t nb, int64_t ns, int64_t k, T q, const T *mtab, const T *t_low,
                          const T *t_min, const T *t_max, const T *w, T *tab, T *lo, T *hi,
                          T *lo2, T *hi2, T *abc) {
    T vm = sqrt##SUF(q), l = 0, h = 0, a[6];
    for (int64_t s = 0; s < ns; s++) {
        int64_t e = s * nb + k;
        int64_t reg = (vm > t_low[e]) + (vm > t_min[e]) + (vm > t_max[e]);
        const T *row = mtab + (e * NREG + reg) * 8, *ws = w + s * 2 * nb + k;
        for (int c = 0; c < 6; c++) {
            tab[(s * 6 + c) * nb + k] = row[c];
            a[c] = s == 0 ? row[c] * ws[(c & 1) * nb] : fma##SUF(row[c], ws[(c & 1) * nb], a[c]);
        }
        if (s == 0 || row[6] > l) l = row[6];
        if (s == 0 || row[7] < h) h = row[7];
    }
    lo[k] = l; hi[k] = h;
    lo2[k] = l * fabs##SUF(l); hi2[k] = h * h;
    for (int c = 0; c < 6; c++) abc[c * nb + k] = a[c];
}
/* The solve (see the module docstring): the slot weights w = power[owner2] scale2
   (LoadModels.weights), the iteration from u_in (uu = u_in * conj(u_in), its real parts the
   start's |U|^2; NULL: computed here), then V = v0 - J @ X[sel] (xt: the settings' X^T,
   [S, nb, 2, nc]; v0, V complex128). Returns 4 * iterations + 2 * (every row converged) +
   (any table refreshed), or -1 for a setting index outside the tables. Real scratch rs: u,
   vm2, abc, lo2, hi2, new, j, w, drop per row, err2, prev, beta per row, check's nxt and
   vm2n for one row, gather_mm's accumulators; integer scratch is: 4 counters, act, n_grow,
   n_refresh, calm, done, grow per row, check's stale flags for one row (bytes). */
int64_t solve_##SUF(int64_t b, int64_t nb, int64_t ns, int64_t n_set, int64_t nc, int64_t np2,
                    int64_t max_it, T tol2, const T *power, const int64_t *owner2, const T *scale2,
                    const T *u_in, const T *uu, const T *u0, const double *v0, const T *zbt,
                    const T *xt, const int64_t *sel, const T *mtab, const T *t_low, const T *t_min,
                    const T *t_max, T *tables, T *lo, T *hi, uint8_t *conv, T *u_out, T *j_out,
                    double *v_out, T *rs, int64_t *is) {
    const int64_t nb2 = 2 * nb, nt = ns * 6 * nb, nw2 = ns * 2 * nb;
    T *u = rs, *vm2 = u + b * nb2, *abc = vm2 + b * nb, *lo2 = abc + b * 6 * nb;
    T *hi2 = lo2 + b * nb, *nw = hi2 + b * nb, *jb = nw + b * nb2, *w = jb + b * nb2;
    T *drop = w + b * nw2, *err2 = drop + b * 2 * nc, *prev = err2 + b, *beta = prev + b;
    T *nxt = beta + b, *vm2n = nxt + nb2, *are = vm2n + nb, *aim = are + (nc > nb ? nc : nb);
    int64_t *count = is, *act = is + 4, *n_grow = act + b, *n_refresh = n_grow + b;
    int64_t *calm = n_refresh + b, *done = calm + b, *grow = done + b;
    uint8_t *stale = (uint8_t *)(grow + b);
    int changed = 0, allocated = 0, created = 0, compacted = 0;
    for (int64_t r = 0; r < b; r++)
        if (sel[r] < 0 || sel[r] >= n_set) return -1;
    for (int c = 0; c < 4; c++) count[c] = 0;  /* halvings, refreshes before / in the loop, compactions */
    /* The start: coefficients (LoadModels.coefficients), squared bounds, and the tables of the
       entries outside their intervals (a row that failed last time keeps another iterate's). */
    for (int64_t r = 0; r < b; r++) {
        const T *tr = tables + r * nt;
        T *ar = abc + r * 6 * nb, *wr = w + r * nw2;
        for (int64_t e = 0; e < nw2; e++) wr[e] = power[r * np2 + owner2[e]] * scale2[e];
        for (int c = 0; c < 6; c++)
            for (int64_t k = 0; k < nb; k++) {
                T a = tr[c * nb + k] * wr[(c & 1) * nb + k];
                for (int64_t s = 1; s < ns; s++)
                    a = fma##SUF(tr[(s * 6 + c) * nb + k], wr[(s * 2 + (c & 1)) * nb + k], a);
                ar[c * nb + k] = a;
            }
        for (int64_t k = 0; k < nb; k++) {
            const T *ui = u_in + 2 * (r * nb + k);  /* (uu NULL: torch's vectorised product, a^2 + b^2) */
            T l = lo[r * nb + k], h = hi[r * nb + k], q = uu ? uu[2 * (r * nb + k)] : ui[0] * ui[0] + ui[1] * ui[1];
            vm2[r * nb + k] = q;
            lo2[r * nb + k] = l * fabs##SUF(l);
            hi2[r * nb + k] = h * h;
            if ((q <= lo2[r * nb + k]) | (q > hi2[r * nb + k])) {
                refresh_##SUF(nb, ns, k, q, mtab, t_low, t_min, t_max, wr, tables + r * nt, lo + r * nb,
                              hi + r * nb, lo2 + r * nb, hi2 + r * nb, ar);
                count[1]++;
                changed = 1;
            }
        }
        for (int64_t k = 0; k < nb2; k++) u[r * nb2 + k] = u_in[r * nb2 + k];
        act[r] = r;
        prev[r] = INFINITY;
        beta[r] = (T)1;  /* (an undamped row: the Python loop's beta = None) */
        n_grow[r] = n_refresh[r] = calm[r] = 0;
    }
    int64_t na = b, it = 0;
    while (it < max_it) {
        it++;
        int any_done = 0, any_finite = 0, halved = 0;
        for (int64_t ia = 0; ia < na; ia++) {
            const int64_t r = act[ia];
            T *ur = u + r * nb2, *v = vm2 + r * nb, *jr = jb + r * nb2, *nr = nw + r * nb2;
            /* One row's iteration by the per-iteration kernels themselves (the same code, so
               the same bits: also the spelling of a NaN, which depends on the operand order
               the compiler gives each instruction). */
            current_##SUF(1, nb, ur, v, abc + r * 6 * nb, jr);
            gather_mm_##SUF(1, nb, nb, u0 + r * nb2, jr, zbt, sel + r, nr, are, aim);
            uint8_t dn, gr;
            const int st = check_##SUF(1, nb, nr, ur, v, prev + r, lo2 + r * nb, hi2 + r * nb, tol2,
                                       allocated ? beta + r : 0, err2 + r, &dn, &gr, nxt, vm2n, stale) >> 2;
            const T e2 = err2[r], *x = allocated ? nxt : nr;  /* (check's nxt is new while undamped) */
            for (int64_t k = 0; k < nb2; k++) ur[k] = x[k];
            for (int64_t k = 0; k < nb; k++) {
                v[k] = vm2n[k];
                if (stale[k]) {  /* TorchBackend._refresh */
                    refresh_##SUF(nb, ns, k, v[k], mtab, t_low, t_min, t_max, w + r * ns * 2 * nb,
                                  tables + r * nt, lo + r * nb, hi + r * nb, lo2 + r * nb, hi2 + r * nb,
                                  abc + r * 6 * nb);
                    count[2]++;
                }
            }
            /* new regions: a fresh start of the growth test, not a growth sign */
            prev[r] = st ? (T)INFINITY : e2;
            if (st) { gr = 0; changed = 1; }
            /* Damping.update (per row; the calm counts below, once any row has halved) */
            n_grow[r] = gr ? n_grow[r] + 1 : 0;
            if (n_grow[r] >= DAMP_AFTER) {
                beta[r] = fmax##SUF(beta[r] * (T)0.5, (T)0.125);
                n_grow[r] = 0;
                calm[r] = 0;  /* (the calm steps count from the row's own last halving) */
                halved = 1;
                count[0]++;
            }
            if (st && ++n_refresh[r] >= HOP_AFTER) {
                beta[r] = fmax##SUF(beta[r] * (T)0.5, (T)0.125);
                calm[r] = 0;
                halved = 1;
                count[0]++;
            }
            done[r] = dn;
            grow[r] = gr;
            any_done |= dn;
            any_finite |= isfinite(e2);
        }
        allocated |= halved;
        if (allocated)
            for (int64_t ia = 0; ia < na; ia++) {
                const int64_t r = act[ia];
                calm[r] = grow[r] ? 0 : calm[r] + 1;
                if (calm[r] >= UNDAMP_AFTER) {
                    beta[r] = fmin##SUF(beta[r] * (T)2, (T)1);
                    calm[r] = 0;
                }
            }
        if (!any_done) {
            if (it % 8 == 0 && !any_finite) break;  /* every row diverged */
            continue;
        }
        /* Accepted rows keep their first accepted iterate (new, and j it came from); the first
           acceptance of any row records every row's (as the Python loop's acc). */
        int64_t n_fin = 0;
        for (int64_t ia = 0; ia < na; ia++) {
            const int64_t r = act[ia];
            if (!created || (done[r] && !conv[r])) {
                conv[r] = (uint8_t)done[r];
                for (int64_t k = 0; k < nb2; k++) {
                    u_out[r * nb2 + k] = nw[r * nb2 + k];
                    j_out[r * nb2 + k] = jb[r * nb2 + k];
                }
            }
            n_fin += conv[r] || !isfinite(err2[r]);
        }
        created = 1;
        if (n_fin == na) break;
        if (na < 64 || n_fin < na / 2) continue;  /* everyone iterates until half of a large batch can leave */
        /* Compaction: finished rows leave (their tables stay as they are now). */
        int64_t m = 0;
        for (int64_t ia = 0; ia < na; ia++) {
            const int64_t r = act[ia];
            if (!(conv[r] || !isfinite(err2[r]))) act[m++] = r;
        }
        na = m;
        compacted = 1;
        count[3]++;
    }
    if (!created) {  /* nobody converged: the last iterate and its currents */
        for (int64_t r = 0; r < b; r++) {
            conv[r] = 0;
            for (int64_t k = 0; k < nb2; k++) {
                u_out[r * nb2 + k] = u[r * nb2 + k];
                j_out[r * nb2 + k] = jb[r * nb2 + k];
            }
        }
    } else if (compacted) {  /* the rows still iterating that never converged: zero */
        for (int64_t ia = 0; ia < na; ia++) {
            const int64_t r = act[ia];
            if (!conv[r])
                for (int64_t k = 0; k < nb2; k++) u_out[r * nb2 + k] = j_out[r * nb2 + k] = (T)0;
        }
    }
    gather_mm_##SUF(b, nb, nc, 0, j_out, xt, sel, drop, are, aim);
    for (int64_t e = 0; e < b * 2 * nc; e++) v_out[e] = v0[e] - (double)drop[e];
    int all = 1;
    for (int64_t r = 0; r < b; r++) all &= conv[r] != 0;
    return 4 * it + 2 * all + changed;
}
"""


def _source() -> str:
    lines = _BODY.strip("\n").split("\n")
    width = max(map(len, lines)) + 1
    macro = "\n".join(f"{line:<{width}}\\" for line in ["#define DEF(T, SUF)", *lines]) + "\n"
    head = (_PROTOTYPES + fused._SOURCE + f"#undef DEF\n#define NREG {N_REGIONS}\n#define DAMP_AFTER {DAMP_AFTER}\n"
            f"#define HOP_AFTER {HOP_AFTER}\n#define UNDAMP_AFTER {UNDAMP_AFTER}\n")
    return head + macro + "\nDEF(double, )\nDEF(float, f)\n"


_FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-shared", "-fPIC"]


def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    for suffix, real in (("", ctypes.c_double), ("f", ctypes.c_float)):
        fn = getattr(lib, f"solve_{suffix}")
        fn.argtypes, fn.restype = [i64] * 7 + [real] + [p] * 23, i64


_LIBRARY = cbuild.LazyLibrary(_source(), _FLAGS, "TorchBackend(fuse=True)'s fused solve", _declare)
available = cbuild.available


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
        # complex entries per step of torch's vectorised loop (two vectors): its doubles per vector
        self._lanes = 8 if torch.backends.cpu.get_cpu_capability().startswith("AVX512") else 4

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
        # The start's |U|^2 as the Python loop computes it: torch's vectorised complex product
        # gives a^2 + b^2, which the kernel computes itself (uu None) when every entry is in a
        # full vector step; its scalar tail loop rounds otherwise, so then torch's product.
        uu = None if real == torch.float64 and (b * nb) % self._lanes == 0 else u * u.conj()
        conv, out = torch.empty(b, dtype=torch.bool), torch.empty(2, b, nb, dtype=self.cdtype)
        v = torch.empty(b, nc, dtype=torch.complex128)
        ptr = out.data_ptr()
        ret = self._solve(b, nb, ns, zbt.shape[0], nc, power.shape[1], max_iterations, tol2, power.data_ptr(),
                          *self._ptrs[:2], u.data_ptr(), None if uu is None else uu.data_ptr(), u0.data_ptr(),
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
