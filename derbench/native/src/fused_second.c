/* The simulator's per-second work outside the power flow (derbench/der/fused.py, the compiled
   engine): the observers, the inverter bank, VI and the worst values, the run loop's
   accumulators and clock, the channel products, the profile inputs and power rows. float64
   only. The torch engine's expressions, in C's own order and rounding: they agree with it to a
   tolerance, not bit for bit (tests/der/test_fused_second.py). Each row is computed alone in
   one fixed order, so a row's result does not depend on the batch. */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* x[0] + x[stride] + ... in sequence: one fixed order per row, whatever the batch */
static double sum(const double *x, int64_t stride, int64_t size) {
    double acc = 0.0;
    for (int64_t i = 0; i < size; i++) acc += x[i * stride];
    return acc;
}

/* amax / amin / maximum as torch's: a NaN wins */
static inline double nmax(double m, double x) { return (x > m || x != x) ? x : m; }
static inline double nmin(double m, double x) { return (x < m || x != x) ? x : m; }
static inline double maximum(double a, double b) { return (a != a || b != b) ? a + b : (a > b ? a : b); }

/* co: high-pass a, b; c; low-pass a, b; gain; step range; step correlation */
void device_vo(int64_t n, int64_t u, const double *win, const uint8_t *rej, const double *psi,
               const double *s, const double *lp, const double *v, const double *K,
               const uint8_t *active, const double *co, double *win_o, uint8_t *rej_o,
               double *psi_o, double *s_o, double *lp_o, double *vo) {
    const double ha = co[0], hb = co[1], c = co[2], la = co[3], lb = co[4], g = co[5];
    for (int64_t r = 0; r < n; r++) {
        int on = active == 0 || active[r];
        for (int64_t e = r * u; e < (r + 1) * u; e++) {
            const double *wo = win + 15 * e;
            double *w = win_o + 15 * e;
            if (!on) {
                memcpy(w, wo, 15 * sizeof(double));
                rej_o[e] = rej[e]; psi_o[e] = psi[e]; s_o[e] = s[e]; lp_o[e] = lp[e];
                vo[e] = g * lp[e];
                continue;
            }
            for (int i = 0; i < 14; i++) w[i] = wo[i + 1];
            w[14] = v[e];
            /* step_mask: the middle seven samples' range, the normalised window's template
               correlation (small_matmul's products, summed as sum(-2) does) */
            double mx = w[4], mn = w[4];
            for (int i = 5; i < 11; i++) { mx = nmax(mx, w[i]); mn = nmin(mn, w[i]); }
            int big = (mx - mn) > co[6];
            double hi = w[0], lo = w[0];
            for (int i = 1; i < 15; i++) { hi = nmax(hi, w[i]); lo = nmin(lo, w[i]); }
            double span = hi - lo, sc = span < 1e-300 ? 1e-300 : span, x[15], y[15];
            int reject = 0;
            if (big && span > 0.0) {  /* (otherwise no step whatever the correlation: skip it) */
                for (int i = 0; i < 15; i++) x[i] = 2.0 * (w[i] - lo) / sc + -1.0;
                /* the template correlation y = x K, K row-major [15, 15] */
                for (int j = 0; j < 15; j++) {
                    double acc = 0.0;
                    for (int i = 0; i < 15; i++) acc += x[i] * K[15 * i + j];
                    y[j] = acc;
                }
                double corr = fabs(y[0]);
                for (int j = 1; j < 15; j++) corr = nmax(corr, fabs(y[j]));
                reject = corr > co[7];
            }
            double d = reject ? 0.0 : w[10] - w[9];
            double ps = psi[e] * hb + d * ha;
            double sq = ps * ps * c;
            double l = (sq + s[e]) * la + lp[e] * lb;
            rej_o[e] = (uint8_t)reject; psi_o[e] = ps; s_o[e] = sq; lp_o[e] = l;
            vo[e] = g * l;
        }
    }
}

/* OscillationObserver.step; x_o (NULL: no mask, the caller keeps v) */
void channel_vo(int64_t n, int64_t u, const double *x, const double *psi, const double *s,
                const double *lp, const double *v, const uint8_t *active, const double *co,
                double *x_o, double *psi_o, double *s_o, double *lp_o, double *vo) {
    const double ha = co[0], hb = co[1], c = co[2], la = co[3], lb = co[4], g = co[5];
    for (int64_t r = 0; r < n; r++) {
        int on = active == 0 || active[r];
        for (int64_t e = r * u; e < (r + 1) * u; e++) {
            if (!on) {
                x_o[e] = x[e]; psi_o[e] = psi[e]; s_o[e] = s[e]; lp_o[e] = lp[e];
                vo[e] = g * lp[e];
                continue;
            }
            double ps = psi[e] * hb + (v[e] - x[e]) * ha;
            double sq = ps * ps * c;
            double l = (sq + s[e]) * la + lp[e] * lb;
            if (x_o) x_o[e] = v[e];
            psi_o[e] = ps; s_o[e] = sq; lp_o[e] = l;
            vo[e] = g * l;
        }
    }
}

/* curves.py's _ramp: clamp((v - lo) / max(hi - lo, 1e-12), 0, 1), NaN kept */
static inline double ramp(double v, double lo, double hi) {
    double w = hi - lo;
    w = w < 1e-12 ? 1e-12 : w;
    double t = (v - lo) / w;
    t = t < 0.0 ? 0.0 : t;
    return t > 1.0 ? 1.0 : t;
}

/* InverterBank.step over [n, 2, u]; co: measurement low-pass a, b; no-sun share.
   v_in_o NULL: no mask, the caller keeps v as the filter memory. */
void bank(int64_t n, int64_t u, const double *v, const double *pav, const double *srat,
          const double *share, const double *eta, const double *fa, const double *fb,
          const double *co, const double *v_in, const double *v_hat, const double *u_p,
          const double *u_q, const double *p, const double *q, const uint8_t *active,
          double *v_in_o, double *v_hat_o, double *u_p_o, double *u_q_o, double *p_o, double *q_o) {
    const double ma = co[0], mb = co[1], nosun = co[2];
    for (int64_t r = 0; r < n; r++) {
        const int64_t o1 = r * u, o2 = 2 * r * u;
        if (!(active == 0 || active[r])) {
            memcpy(v_in_o + o1, v_in + o1, u * sizeof(double));
            memcpy(v_hat_o + o1, v_hat + o1, u * sizeof(double));
            memcpy(u_p_o + o2, u_p + o2, 2 * u * sizeof(double));
            memcpy(u_q_o + o2, u_q + o2, 2 * u * sizeof(double));
            memcpy(p_o + o2, p + o2, 2 * u * sizeof(double));
            memcpy(q_o + o2, q + o2, 2 * u * sizeof(double));
            continue;
        }
        for (int64_t k = o1; k < o1 + u; k++) {
            v_hat_o[k] = (v[k] + v_in[k]) * ma + v_hat[k] * mb;
            if (v_in_o) v_in_o[k] = v[k];
        }
        for (int j = 0; j < 2; j++) {
            const double sh = share[2 * r + j];
            for (int64_t k = 0; k < u; k++) {
                const int64_t e = o2 + j * u + k;
                const double vh = v_hat_o[o1 + k], pa = pav[o1 + k] * sh, sr = srat[o1 + k] * sh;
                const double *et = eta + 5 * e;
                /* Volt-Watt first, Volt-VAR within what it leaves of the rating */
                double pp = -pa * (1.0 - ramp(vh, et[3], et[4]));
                double q2 = sr * sr - pp * pp;
                double qa = sqrt(q2 < 0.0 ? 0.0 : q2);
                double qq = qa * (ramp(vh, et[2], et[3]) - (1.0 - ramp(vh, et[0], et[1])));
                int sun = pa > nosun * sr;
                double up = sun ? pp : 0.0, uq = sun ? qq : 0.0;
                u_p_o[e] = up; u_q_o[e] = uq;
                p_o[e] = (up + u_p[e]) * fa[e] + p[e] * fb[e];
                q_o[e] = (uq + u_q[e]) * fa[e] + q[e] * fb[e];
            }
        }
    }
}

/* imbalance(v_mon[:, imb]) (vmag rows ld apart), its max and first argmax, vo.amax(-1) */
void stats(int64_t n, int64_t nvo, const double *vo, int64_t ld, const double *vmag, int64_t nb,
           const int64_t *imb, double *vi_bus, double *vi_worst, int64_t *worst_bus,
           double *vo_worst) {
    for (int64_t r = 0; r < n; r++) {
        const double *x = vmag + r * ld, *y = vo + r * nvo;
        double m = y[0];
        for (int64_t k = 1; k < nvo; k++) m = nmax(m, y[k]);
        vo_worst[r] = nvo > 0 ? m : -INFINITY;
        double best = 0.0;
        int64_t at = 0;
        for (int64_t b = 0; b < nb; b++) {
            double a0 = x[imb[3 * b]], a1 = x[imb[3 * b + 1]], a2 = x[imb[3 * b + 2]];
            double mean = (a0 + a1 + a2) / 3.0;
            double dev = nmax(nmax(fabs(a0 - mean), fabs(a1 - mean)), fabs(a2 - mean));
            double vi = dev / mean;
            vi = vi != vi ? 0.0 : vi > DBL_MAX ? DBL_MAX : vi < -DBL_MAX ? -DBL_MAX : vi;  /* nan_to_num */
            vi_bus[r * nb + b] = vi;
            if (b == 0 || vi > best) { best = vi; at = b; }
        }
        vi_worst[r] = best;
        worst_bus[r] = at;
    }
}

/* derbench.rowwise.SparseRows: out[r, c] = sum_w x[r, index[c, w]] w[c, w], summed in w's
   order; x[r, j] at x[r * rs + j * es], out[r, c] at out[r * ors + c] (es = 2 reads one part of
   a complex tensor's storage) */
void sparse_rows(int64_t n, const double *x, int64_t rs, int64_t es, int64_t k, int64_t width,
                 const int64_t *index, const double *weight, double *out, int64_t ors) {
    for (int64_t r = 0; r < n; r++) {
        const double *xr = x + r * rs;
        for (int64_t c = 0; c < k; c++) {
            const int64_t *ix = index + c * width;
            const double *wc = weight + c * width;
            double acc = 0.0;
            for (int64_t w = 0; w < width; w++) acc += xr[ix[w] * es] * wc[w];
            out[r * ors + c] = acc;
        }
    }
}

/* the run loop's accumulators, in place: vo_max, vi_max, vo_sum (+ vo.mean(-1)), ratio_sum
   (+ _p_ratio: |u_p| / p_max over the sunny defending parts); co: sun threshold, clamp */
void accumulate(int64_t n, int64_t nvo, int64_t u, const double *vo, const double *vo_worst,
                const double *vi_worst, const double *pav, const double *share, const double *u_p,
                const uint8_t *active, const double *co, double *vo_max, double *vi_max,
                double *vo_sum, double *ratio_sum, double *tmp) {
    for (int64_t r = 0; r < n; r++) {
        if (!(active == 0 || active[r])) continue;
        vo_max[r] = maximum(vo_max[r], vo_worst[r]);
        vi_max[r] = maximum(vi_max[r], vi_worst[r]);
        vo_sum[r] = vo_sum[r] + sum(vo + r * nvo, 1, nvo) / (double)nvo;
        const double sh = share[2 * r];
        int64_t n_sun = 0;
        for (int64_t k = 0; k < u; k++) {
            double pm = pav[r * u + k] * sh;
            int sun = pm > co[0];
            n_sun += sun;
            tmp[k] = fabs(u_p[2 * r * u + k]) / (pm < co[1] ? co[1] : pm) * (sun ? 1.0 : 0.0);
        }
        double ratio = n_sun > 0 ? sum(tmp, 1, u) / (double)n_sun : 1.0;
        ratio_sum[r] = ratio_sum[r] + ratio;
    }
}
/* FeederSimulator._inputs of row r: profile row idx = clamp(start + warm + t, 0, T - 1) (t
   NULL: the frozen profile, offset 0; the sum wraps as torch's int64 adds), the row's kW and
   kvar of the loads and available PV written at kw, kvar, pav */
static void inputs_row(int64_t r, int64_t nl, int64_t nu, int64_t T, const int64_t *start, const int64_t *t,
                       int64_t warm, const double *load_base, const double *load_shape, const double *q_ratio,
                       const double *pv_base, const double *pv_shape, double *kw, double *kvar, double *pav) {
    int64_t i = t ? (int64_t)((uint64_t)start[r] + ((uint64_t)warm + (uint64_t)t[r])) : start[r];
    i = i < 0 ? 0 : i > T - 1 ? T - 1 : i;
    const double *ls = load_shape + i * nl, *ps = pv_shape + i * nu;
    for (int64_t k = 0; k < nl; k++) {
        const double x = load_base[r * nl + k] * ls[k];
        kw[k] = x;
        kvar[k] = x * q_ratio[k];
    }
    for (int64_t k = 0; k < nu; k++) pav[k] = pv_base[r * nu + k] * ps[k];
}

void inputs(int64_t n, int64_t nl, int64_t nu, int64_t T, const int64_t *start, const int64_t *t,
            int64_t warm, const double *load_base, const double *load_shape, const double *q_ratio,
            const double *pv_base, const double *pv_shape, double *kw, double *kvar, double *pav) {
    for (int64_t r = 0; r < n; r++)
        inputs_row(r, nl, nu, T, start, t, warm, load_base, load_shape, q_ratio, pv_base, pv_shape,
                   kw + r * nl, kvar + r * nl, pav + r * nu);
}

/* inputs as TorchBackend.solve's power rows: [kW of the loads | of the inverters | kvar of the
   loads | of the inverters] (row stride 2 (nl + nu)), the inverters' the sums of their parts
   [n, 2, nu] */
void power(int64_t n, int64_t nl, int64_t nu, int64_t T, const int64_t *start, const int64_t *t,
           int64_t warm, const double *load_base, const double *load_shape, const double *q_ratio,
           const double *pv_base, const double *pv_shape, const double *bp, const double *bq,
           double *pw, double *pav) {
    const int64_t w = 2 * (nl + nu);
    for (int64_t r = 0; r < n; r++) {
        double *kw = pw + r * w, *ip = kw + nl, *kvar = ip + nu, *iq = kvar + nl;
        inputs_row(r, nl, nu, T, start, t, warm, load_base, load_shape, q_ratio, pv_base, pv_shape,
                   kw, kvar, pav + r * nu);
        for (int64_t k = 0; k < nu; k++) {
            ip[k] = bp[2 * r * nu + k] + bp[(2 * r + 1) * nu + k];
            iq[k] = bq[2 * r * nu + k] + bq[(2 * r + 1) * nu + k];
        }
    }
}

/* out[r] = v[r, index[r]] of a complex [n, m] (doubles in pairs); returns -1 for an index
   outside [0, m) (nothing written), else 0 */
int64_t pick(int64_t n, int64_t m, const double *v, const int64_t *index, double *out) {
    for (int64_t r = 0; r < n; r++)
        if (index[r] < 0 || index[r] >= m) return -1;
    for (int64_t r = 0; r < n; r++) {
        out[2 * r] = v[2 * (r * m + index[r])];
        out[2 * r + 1] = v[2 * (r * m + index[r]) + 1];
    }
    return 0;
}

/* the run loop's clock: active = done_s < remaining & !failed (out); returns how many */
int64_t tick(int64_t n, const int64_t *done_s, const int64_t *remaining, const uint8_t *failed, uint8_t *active) {
    int64_t on = 0;
    for (int64_t r = 0; r < n; r++) {
        active[r] = done_s[r] < remaining[r] && !failed[r];
        on += active[r];
    }
    return on;
}

/* ... and its end of a second, in place: t += active, done_s += active */
void advance(int64_t n, const uint8_t *active, int64_t *t, int64_t *done_s) {
    for (int64_t r = 0; r < n; r++) { t[r] += active[r]; done_s[r] += active[r]; }
}
/* |m V| per channel of complex node voltages [n, nn]: sparse_rows' sums of the real and the
   imaginary parts, then C's hypot (torch.hypot's bits depend on an element's position in its
   vectorised loop, so a C loop could not match them) */
void magnitudes(int64_t n, int64_t nn, const double *v, int64_t k, int64_t width, const int64_t *index,
                const double *weight, double *out) {
    for (int64_t r = 0; r < n; r++) {
        const double *vr = v + 2 * r * nn;
        for (int64_t c = 0; c < k; c++) {
            const int64_t *ix = index + c * width;
            const double *wc = weight + c * width;
            double re = 0.0, im = 0.0;
            for (int64_t w = 0; w < width; w++) re += vr[2 * ix[w]] * wc[w];
            for (int64_t w = 0; w < width; w++) im += vr[2 * ix[w] + 1] * wc[w];
            out[r * k + c] = hypot(re, im);
        }
    }
}

/* |v[r, index[r]]| of a complex [n, m] with C's hypot; -1 for an index outside [0, m) */
int64_t pick_abs(int64_t n, int64_t m, const double *v, const int64_t *index, double *out) {
    for (int64_t r = 0; r < n; r++)
        if (index[r] < 0 || index[r] >= m) return -1;
    for (int64_t r = 0; r < n; r++) out[r] = hypot(v[2 * (r * m + index[r])], v[2 * (r * m + index[r]) + 1]);
    return 0;
}
#include "source_key.h"
