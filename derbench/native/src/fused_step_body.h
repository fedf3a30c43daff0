/* One dense Z-bus iteration's elementwise loops and the per-row tap products
   (derbench/grid/fused.py), for one real type: included once per type with T and SUF defined
   (template.h). STEP_API (default: nothing) prefixes each function; fused_solve.c sets it. */
#ifndef STEP_API
#define STEP_API
#endif
STEP_API
void FN(current)(int64_t b, int64_t nb, const T *u, const T *vm2, const T *abc, T *j) {
    for (int64_t r = 0; r < b; r++) {
        const T *a = abc + r * 6 * nb, *ur = u + r * 2 * nb, *v = vm2 + r * nb;
        T *jr = j + r * 2 * nb;
        for (int64_t k = 0; k < nb; k++) {
            T inv = (T)1 / SQRT(v[k]);
            T g = FMA(FMA(a[4 * nb + k], inv, a[2 * nb + k]), inv, a[k]);
            T s = FMA(FMA(a[5 * nb + k], inv, a[3 * nb + k]), inv, a[nb + k]);
            T x = ur[2 * k], y = ur[2 * k + 1];
            jr[2 * k] = g * x - s * y;
            jr[2 * k + 1] = g * y + s * x;
        }
    }
}
STEP_API
int FN(check)(int64_t b, int64_t nb, const T *nw, const T *u, const T *vm2, const T *prev,
              const T *lo2, const T *hi2, T tol2, const T *beta, T *err2, uint8_t *done,
              uint8_t *grow, T *nxt, T *vm2n, uint8_t *stale) {
    int flags = 0;
    for (int64_t r = 0; r < b; r++) {
        const T *nr = nw + r * 2 * nb, *ur = u + r * 2 * nb, *v = vm2 + r * nb;
        T m = -INFINITY;
        for (int64_t k = 0; k < nb; k++) {
            T sr = nr[2 * k] - ur[2 * k], si = nr[2 * k + 1] - ur[2 * k + 1];
            T e = (sr * sr + si * si) / v[k];
            if (e > m || e != e) m = (m != m) ? m : e;  /* amax: NaN propagates */
        }
        err2[r] = m;
        done[r] = m <= tol2;
        grow[r] = m > prev[r];
        flags |= done[r] | (grow[r] << 1);
        const T *x = nr;
        if (beta != 0) {  /* u + beta step (as addcmul with a complex beta) where beta < 1 */
            T bt = beta[r], *o = nxt + r * 2 * nb;
            int damp = bt < (T)1;
            for (int64_t k = 0; k < 2 * nb; k += 2) {
                if (damp) {
                    T sr = nr[k] - ur[k], si = nr[k + 1] - ur[k + 1];
                    o[k] = ur[k] + (sr * bt - si * (T)0);
                    o[k + 1] = ur[k + 1] + (sr * (T)0 + si * bt);
                } else {
                    o[k] = nr[k];
                    o[k + 1] = nr[k + 1];
                }
            }
            x = o;
        }
        T *w = vm2n + r * nb;
        uint8_t *st = stale + r * nb;
        const T *l = lo2 + r * nb, *h = hi2 + r * nb;
        int any = 0;
        for (int64_t k = 0; k < nb; k++) {
            T q = x[2 * k] * x[2 * k] + x[2 * k + 1] * x[2 * k + 1];
            w[k] = q;
            st[k] = (q <= l[k]) | (q > h[k]);
            any |= st[k];
        }
        flags |= any << 2;
    }
    return flags;
}
/* out[r] = base[r] + j[r] @ M[sel[r]] (base may be NULL): table [S, nb, 2, nc] (each matrix row
   as a real plane then an imaginary plane), j / base / out interleaved complex. The sum runs
   over k = 0..nb-1 in order for every output element, with explicit FMAs, so a row's bits
   depend only on its j, its matrix and its base: not on the other rows or on b. */
STEP_API
void FN(gather_mm)(int64_t b, int64_t nb, int64_t nc, const T *base, const T *j,
                   const T *table, const int64_t *sel, T *out, T *restrict are,
                   T *restrict aim) {
    for (int64_t r = 0; r < b; r++) {
        const T *m = table + sel[r] * nb * 2 * nc, *jr = j + r * 2 * nb;
        for (int64_t c = 0; c < nc; c++) { are[c] = (T)0; aim[c] = (T)0; }
        int64_t k = 0;
        for (; k + 4 <= nb; k += 4) {  /* four k per pass (the same order per element) */
            const T x0 = jr[2 * k], y0 = jr[2 * k + 1], x1 = jr[2 * k + 2], y1 = jr[2 * k + 3];
            const T x2 = jr[2 * k + 4], y2 = jr[2 * k + 5], x3 = jr[2 * k + 6], y3 = jr[2 * k + 7];
            const T n0 = -y0, n1 = -y1, n2 = -y2, n3 = -y3;
            const T *restrict r0 = m + k * 2 * nc, *restrict i0 = r0 + nc;
            const T *restrict r1 = i0 + nc, *restrict i1 = r1 + nc;
            const T *restrict r2 = i1 + nc, *restrict i2 = r2 + nc;
            const T *restrict r3 = i2 + nc, *restrict i3 = r3 + nc;
            for (int64_t c = 0; c < nc; c++) {
                T p = are[c], q = aim[c];
                p = FMA(n0, i0[c], FMA(x0, r0[c], p));
                q = FMA(y0, r0[c], FMA(x0, i0[c], q));
                p = FMA(n1, i1[c], FMA(x1, r1[c], p));
                q = FMA(y1, r1[c], FMA(x1, i1[c], q));
                p = FMA(n2, i2[c], FMA(x2, r2[c], p));
                q = FMA(y2, r2[c], FMA(x2, i2[c], q));
                p = FMA(n3, i3[c], FMA(x3, r3[c], p));
                q = FMA(y3, r3[c], FMA(x3, i3[c], q));
                are[c] = p; aim[c] = q;
            }
        }
        for (; k < nb; k++) {
            const T x = jr[2 * k], y = jr[2 * k + 1], ny = -y;
            const T *restrict mr = m + k * 2 * nc, *restrict mi = mr + nc;
            for (int64_t c = 0; c < nc; c++) {
                are[c] = FMA(ny, mi[c], FMA(x, mr[c], are[c]));
                aim[c] = FMA(y, mr[c], FMA(x, mi[c], aim[c]));
            }
        }
        T *o = out + r * 2 * nc;
        if (base != 0) {
            const T *br = base + r * 2 * nc;
            for (int64_t c = 0; c < nc; c++) {
                o[2 * c] = br[2 * c] + are[c];
                o[2 * c + 1] = br[2 * c + 1] + aim[c];
            }
        } else {
            for (int64_t c = 0; c < nc; c++) { o[2 * c] = are[c]; o[2 * c + 1] = aim[c]; }
        }
    }
}
