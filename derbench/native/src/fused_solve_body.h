/* The body of fused_solve.c for one real type: included once per type with T and SUF defined
   (template.h), after fused_step_body.h of the same type. */
/* One (row, branch) entry's tables re-read at |U|^2 = q: LoadModels.branch_tables (region =
   thresholds below |U|; lo / hi the tightest bounds over the slots), then the entry's
   coefficients as LoadModels.coefficients rounds them. Pointers at the row. */
static void FN(refresh)(int64_t nb, int64_t ns, int64_t k, T q, const T *mtab, const T *t_low,
                        const T *t_min, const T *t_max, const T *w, T *tab, T *lo, T *hi,
                        T *lo2, T *hi2, T *abc) {
    T vm = SQRT(q), l = 0, h = 0, a[6];
    for (int64_t s = 0; s < ns; s++) {
        int64_t e = s * nb + k;
        int64_t reg = (vm > t_low[e]) + (vm > t_min[e]) + (vm > t_max[e]);
        const T *row = mtab + (e * NREG + reg) * 8, *ws = w + s * 2 * nb + k;
        for (int c = 0; c < 6; c++) {
            tab[(s * 6 + c) * nb + k] = row[c];
            a[c] = s == 0 ? row[c] * ws[(c & 1) * nb] : FMA(row[c], ws[(c & 1) * nb], a[c]);
        }
        if (s == 0 || row[6] > l) l = row[6];
        if (s == 0 || row[7] < h) h = row[7];
    }
    lo[k] = l; hi[k] = h;
    lo2[k] = l * FABS(l); hi2[k] = h * h;
    for (int c = 0; c < 6; c++) abc[c * nb + k] = a[c];
}
/* The solve (see the module docstring): the slot weights w = power[owner2] scale2
   (LoadModels.weights), the iteration from u_in, then V = v0 - J @ X[sel] (xt: the settings' X^T,
   [S, nb, 2, nc]; v0, V complex128). Returns 4 * iterations + 2 * (every row converged) +
   (any table refreshed), or -1 for a setting index outside the tables. Real scratch rs: u,
   vm2, abc, lo2, hi2, new, j, w, drop per row, err2, prev, beta per row, check's nxt and
   vm2n for one row, gather_mm's accumulators; integer scratch is: 4 counters, act, n_grow,
   n_refresh, calm, done, grow per row, check's stale flags for one row (bytes). */
int64_t FN(solve)(int64_t b, int64_t nb, int64_t ns, int64_t n_set, int64_t nc, int64_t np2,
                  int64_t max_it, T tol2, const T *power, const int64_t *owner2, const T *scale2,
                  const T *u_in, const T *u0, const double *v0, const T *zbt,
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
                    a = FMA(tr[(s * 6 + c) * nb + k], wr[(s * 2 + (c & 1)) * nb + k], a);
                ar[c * nb + k] = a;
            }
        for (int64_t k = 0; k < nb; k++) {
            const T *ui = u_in + 2 * (r * nb + k);
            T l = lo[r * nb + k], h = hi[r * nb + k], q = ui[0] * ui[0] + ui[1] * ui[1];
            vm2[r * nb + k] = q;
            lo2[r * nb + k] = l * FABS(l);
            hi2[r * nb + k] = h * h;
            if ((q <= lo2[r * nb + k]) | (q > hi2[r * nb + k])) {
                FN(refresh)(nb, ns, k, q, mtab, t_low, t_min, t_max, wr, tables + r * nt, lo + r * nb,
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
            FN(current)(1, nb, ur, v, abc + r * 6 * nb, jr);
            FN(gather_mm)(1, nb, nb, u0 + r * nb2, jr, zbt, sel + r, nr, are, aim);
            uint8_t dn, gr;
            const int st = FN(check)(1, nb, nr, ur, v, prev + r, lo2 + r * nb, hi2 + r * nb, tol2,
                                     allocated ? beta + r : 0, err2 + r, &dn, &gr, nxt, vm2n, stale) >> 2;
            const T e2 = err2[r], *x = allocated ? nxt : nr;  /* (check's nxt is new while undamped) */
            for (int64_t k = 0; k < nb2; k++) ur[k] = x[k];
            for (int64_t k = 0; k < nb; k++) {
                v[k] = vm2n[k];
                if (stale[k]) {  /* TorchBackend._refresh */
                    FN(refresh)(nb, ns, k, v[k], mtab, t_low, t_min, t_max, w + r * ns * 2 * nb,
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
                beta[r] = FMAX(beta[r] * (T)0.5, (T)0.125);
                n_grow[r] = 0;
                calm[r] = 0;  /* (the calm steps count from the row's own last halving) */
                halved = 1;
                count[0]++;
            }
            if (st && ++n_refresh[r] >= HOP_AFTER) {
                beta[r] = FMAX(beta[r] * (T)0.5, (T)0.125);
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
                    beta[r] = FMIN(beta[r] * (T)2, (T)1);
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
    FN(gather_mm)(b, nb, nc, 0, j_out, xt, sel, drop, are, aim);
    for (int64_t e = 0; e < b * 2 * nc; e++) v_out[e] = v0[e] - (double)drop[e];
    int all = 1;
    for (int64_t r = 0; r < b; r++) all &= conv[r] != 0;
    return 4 * it + 2 * all + changed;
}
