/* The compiled engine's run loop (derbench/envs/run_loop.py): a stretch of simulated seconds of
   FeederSimulator.run in one call, on the training configuration (tap control with the whole
   dense solve, central observers, no re-arming). It calls the kernels of the per-call path
   (their sources are compiled in here, one copy of each) in the per-call order, so each
   second's bits are the per-call path's. A tap move to a setting met before is made here
   (tap_move). It returns at what Python must handle: a second where not every row is active,
   a row whose power flow fails, a tap move to a new setting, an attack launch or stop; that
   second is rolled back (the tables the solve refreshes in place, the tap state and the rows'
   settings are restored; the switch of due settings and the attack record it wrote are
   idempotent) and Python runs it on the per-call path. */
#include "fused_second.c"
#include "tap_control.c"
#include "attack_record.c"
#include "fused_solve.c"
#include <string.h>

/* the pointer block (run_loop.py's _POINTERS, same order) */
enum {
    P_START, P_T, P_LOAD_BASE, P_LOAD_SHAPE, P_Q_RATIO, P_PV_BASE, P_PV_SHAPE,
    P_S_RATED, P_SHARE, P_ETA, P_FA, P_FB, P_BANK_COEF, P_KERNEL, P_OBS_COEF,
    P_TABLES, P_LO, P_HI, P_U0, P_V0, P_SEL, P_ZBT, P_XT, P_OWNER2, P_SCALE2, P_MTAB, P_T_LOW,
    P_T_MIN, P_T_MAX, P_REAL, P_INTS, P_CH_INDEX, P_CH_WEIGHT, P_AV_INDEX, P_AV_WEIGHT,
    P_SENSE, P_TAP, P_PENDING, P_ARMED, P_DUE, P_KIND, P_LAUNCHED, P_A_START, P_A_END, P_V_HIST,
    P_IMB, P_SWITCH_AT, P_ETA_PENDING, P_VO_MAX, P_VI_MAX, P_VO_SUM, P_RATIO_SUM, P_COST,
    P_REMAINING, P_DONE_S, P_FAILED, P_RATIO_COEF, P_PW, P_CONV, P_J, P_BACKUP, P_TAPSAVE,
    P_VSENSED, P_TMP, P_MOVED, P_ONES, P_SLOT_OF, P_SLOT_U0, P_SLOT_V0, P_GATHER, P_SETS
};
/* a set of the state a second reads and writes (the Python state, and two buffers) */
enum {
    S_WIN, S_REJ, S_X, S_PSI, S_S, S_LP, S_V_IN, S_V_HAT, S_U_P, S_U_Q, S_P, S_Q, S_U, S_V,
    S_VMAG, S_V_INV, S_VO, S_VI_BUS, S_VO_WORST, S_VI_WORST, S_WORST_BUS, S_PAV, S_FIELDS
};
/* the sizes (run_loop.py's _SIZES) */
enum {
    I_N, I_U, I_DEVICE, I_NVO, I_NL, I_LEN, I_WARM, I_FREEZE, I_K, I_CW, I_NMON, I_AW, I_NBI,
    I_NB, I_NS, I_NSET, I_NC, I_NP2, I_MAXIT, I_WINDOW, I_DELAY, I_STEPS, I_TAP_DELAY,
    I_SWITCH, I_SECONDS
};
enum { D_TOL2, D_VREG, D_HALF_BAND, D_PTRATIO, D_BASE_V, D_RANGE_LO, D_RANGE_HI };
/* why a stretch ended (run_loop.py's events) */
enum { EV_END, EV_NONE_ACTIVE, EV_MASK, EV_FAIL, EV_TAP, EV_ATTACK, EV_INDEX };

#define PD(i) ((double *)p[i])
#define PL(i) ((int64_t *)p[i])
#define PB(i) ((uint8_t *)p[i])

/* bytes of each set field */
static void field_bytes(const int64_t *I, int64_t *size) {
    const int64_t n = I[I_N], u = I[I_U], nvo = I[I_NVO], d = sizeof(double);
    const int64_t nmon = I[I_NMON];
    size[S_WIN] = I[I_DEVICE] ? n * u * 15 * d : 0;
    size[S_REJ] = I[I_DEVICE] ? n * u : 0;
    size[S_X] = I[I_DEVICE] ? 0 : n * nmon * d;
    size[S_PSI] = size[S_S] = size[S_LP] = n * nvo * d;
    size[S_V_IN] = size[S_V_HAT] = size[S_V_INV] = size[S_PAV] = n * u * d;
    size[S_U_P] = size[S_U_Q] = size[S_P] = size[S_Q] = 2 * n * u * d;
    size[S_U] = 2 * n * I[I_NB] * d;
    size[S_V] = 2 * n * I[I_NC] * d;
    size[S_VMAG] = n * I[I_K] * d;
    size[S_VO] = n * nvo * d;
    size[S_VI_BUS] = n * I[I_NBI] * d;
    size[S_VO_WORST] = size[S_VI_WORST] = size[S_WORST_BUS] = n * d;
}

/* The per-call path's tap move at this second (FeederSimulator._regulate): the moved rows take
   their setting's tables (TorchBackend.set_taps; slot_of: -1 for a setting not met yet, Python
   makes it), are solved again from this second's iterate (a batch of the moved rows, or every
   row: TorchBackend.solve_power) and sampled once more. Returns EV_END, or the event to roll
   back for (the caller restores sel, u0, v0 from the first n (1 + 2 nb + 2 nc) doubles of g). */
static int tap_move(void **p, const int64_t *I, const double *D, double *vmag, double *u, double *v,
                    int64_t *iterations) {
    const int64_t n = I[I_N], nb = I[I_NB], nc = I[I_NC], np2 = I[I_NP2], nt = I[I_NS] * 6 * nb;
    const int64_t k = I[I_K], off = I[I_STEPS];
    const uint8_t *moved = PB(P_MOVED);
    int64_t *sel = PL(P_SEL), *tap = PL(P_TAP), m = 0;
    double *u0 = PD(P_U0), *v0 = PD(P_V0), *tables = PD(P_TABLES), *lo = PD(P_LO), *hi = PD(P_HI);
    double *g = PD(P_GATHER), *save_u0 = g + n, *save_v0 = save_u0 + 2 * n * nb;
    memcpy(g, sel, n * sizeof(int64_t));
    memcpy(save_u0, u0, 2 * n * nb * sizeof(double));
    memcpy(save_v0, v0, 2 * n * nc * sizeof(double));
    for (int64_t r = 0; r < n; r++)
        if (moved[r]) {
            if (tap[r] + off < 0 || tap[r] > off || PL(P_SLOT_OF)[tap[r] + off] < 0) return EV_TAP;
            m++;
        }
    double *pw = save_v0 + 2 * n * nc, *gu = pw + n * np2, *gt = gu + 2 * n * nb, *glo = gt + n * nt;
    double *ghi = glo + n * nb, *gu0 = ghi + n * nb, *gv0 = gu0 + 2 * n * nb, *uo = gv0 + 2 * n * nc;
    double *vo = uo + 2 * n * nb, *j = vo + 2 * n * nc, *gsel_d = j + 2 * n * nb, *gconv_d = gsel_d + n;
    int64_t *gsel = (int64_t *)gsel_d;
    uint8_t *gconv = (uint8_t *)gconv_d;
    for (int64_t r = 0; r < n; r++)
        if (moved[r]) {
            const int64_t sl = PL(P_SLOT_OF)[tap[r] + off];
            sel[r] = sl;
            memcpy(u0 + 2 * r * nb, PD(P_SLOT_U0) + 2 * sl * nb, 2 * nb * sizeof(double));
            memcpy(v0 + 2 * r * nc, PD(P_SLOT_V0) + 2 * sl * nc, 2 * nc * sizeof(double));
        }
    int64_t ret;
    if (m == n) {  /* every row: the whole solve, tables in place */
        ret = solve_(n, nb, I[I_NS], I[I_NSET], nc, np2, I[I_MAXIT], D[D_TOL2], PD(P_PW), PL(P_OWNER2),
                     PD(P_SCALE2), u, u0, v0, PD(P_ZBT), PD(P_XT), sel, PD(P_MTAB), PD(P_T_LOW), PD(P_T_MIN),
                     PD(P_T_MAX), tables, lo, hi, gconv, uo, j, vo, PD(P_REAL), PL(P_INTS));
        if (ret < 0) return EV_INDEX;
        if (!(ret & 2)) return EV_TAP;
        memcpy(u, uo, 2 * n * nb * sizeof(double));
        memcpy(v, vo, 2 * n * nc * sizeof(double));
    } else {  /* the moved rows' batch (index_select), its converged rows written back */
        int64_t i = 0;
        for (int64_t r = 0; r < n; r++)
            if (moved[r]) {
                memcpy(pw + i * np2, PD(P_PW) + r * np2, np2 * sizeof(double));
                memcpy(gu + 2 * i * nb, u + 2 * r * nb, 2 * nb * sizeof(double));
                memcpy(gt + i * nt, tables + r * nt, nt * sizeof(double));
                memcpy(glo + i * nb, lo + r * nb, nb * sizeof(double));
                memcpy(ghi + i * nb, hi + r * nb, nb * sizeof(double));
                memcpy(gu0 + 2 * i * nb, u0 + 2 * r * nb, 2 * nb * sizeof(double));
                memcpy(gv0 + 2 * i * nc, v0 + 2 * r * nc, 2 * nc * sizeof(double));
                gsel[i++] = sel[r];
            }
        ret = solve_(m, nb, I[I_NS], I[I_NSET], nc, np2, I[I_MAXIT], D[D_TOL2], pw, PL(P_OWNER2), PD(P_SCALE2),
                     gu, gu0, gv0, PD(P_ZBT), PD(P_XT), gsel, PD(P_MTAB), PD(P_T_LOW), PD(P_T_MIN), PD(P_T_MAX),
                     gt, glo, ghi, gconv, uo, j, vo, PD(P_REAL), PL(P_INTS));
        if (ret < 0) return EV_INDEX;
        if (!(ret & 2)) return EV_TAP;  /* (a moved row fails: the per-call path) */
        i = 0;
        for (int64_t r = 0; r < n; r++)
            if (moved[r]) {
                memcpy(u + 2 * r * nb, uo + 2 * i * nb, 2 * nb * sizeof(double));
                memcpy(v + 2 * r * nc, vo + 2 * i * nc, 2 * nc * sizeof(double));
                memcpy(tables + r * nt, gt + i * nt, nt * sizeof(double));
                memcpy(lo + r * nb, glo + i * nb, nb * sizeof(double));
                memcpy(hi + r * nb, ghi + i * nb, nb * sizeof(double));
                i++;
            }
    }
    *iterations = ret >> 2;
    for (int64_t r = 0; r < n; r++)
        if (moved[r]) {
            magnitudes(1, nc, v + 2 * r * nc, k, I[I_CW], PL(P_CH_INDEX), PD(P_CH_WEIGHT), vmag + r * k);
            if (pick_abs(1, nc, v + 2 * r * nc, PL(P_SENSE) + r, PD(P_VSENSED) + r) < 0) return EV_INDEX;
        }
    tap_sample(n, PL(P_T), PD(P_VSENSED), moved, PB(P_ONES), D[D_VREG], D[D_HALF_BAND], D[D_PTRATIO],
               D[D_BASE_V], I[I_DELAY], I[I_STEPS], tap, PL(P_PENDING), PB(P_ARMED), PL(P_DUE));
    return EV_END;
}

/* out: seconds done, event, switch seconds left, the last solve's iterations (-1: none) */
void run_seconds(void **p, const int64_t *I, const double *D, int64_t *out) {
    const int64_t n = I[I_N], u = I[I_U], nvo = I[I_NVO], k = I[I_K], nmon = I[I_NMON];
    const int64_t nb = I[I_NB], nc = I[I_NC], ntab = n * I[I_NS] * 6 * nb;
    void **in = p + P_SETS, **f = in + S_FIELDS, **sb = f + S_FIELDS;
    int64_t *t = PL(P_T), *done_s = PL(P_DONE_S), sw = I[I_SWITCH], iterations = -1, s = 0;
    const int64_t *remaining = PL(P_REMAINING);
    const uint8_t *failed = PB(P_FAILED);
    uint8_t *ones = PB(P_ONES), *conv = PB(P_CONV);
    double *tables = PD(P_TABLES), *lo = PD(P_LO), *hi = PD(P_HI), *backup = PD(P_BACKUP);
    int64_t *tap = PL(P_TAP), *pending = PL(P_PENDING), *due = PL(P_DUE), *save = PL(P_TAPSAVE);
    uint8_t *armed = PB(P_ARMED), *armed_save = (uint8_t *)(save + 3 * n);
    int ev = EV_END;
    memset(ones, 1, n);
    for (; s < I[I_SECONDS]; s++) {
        int64_t on = 0;
        for (int64_t r = 0; r < n; r++) on += done_s[r] < remaining[r] && !failed[r];
        if (on == 0) { ev = EV_NONE_ACTIVE; break; }
        if (on < n) { ev = EV_MASK; break; }  /* (masked seconds: the per-call path) */
        void **cur = s == 0 ? in : (s % 2 ? f : sb), **nxt = s % 2 ? sb : f;
#define C(i) ((double *)cur[i])
#define N(i) ((double *)nxt[i])
        const int64_t sw0 = sw;  /* (an event second is run again by Python, switch included) */
        if (sw > 0) {  /* the defending settings that are due switch */
            for (int64_t r = 0; r < n; r++)
                for (int64_t e = 0; e < u; e++)
                    if (t[r] >= PL(P_SWITCH_AT)[r * u + e])
                        memcpy(PD(P_ETA) + 5 * (2 * r * u + e), PD(P_ETA_PENDING) + 5 * (r * u + e), 5 * sizeof(double));
            sw--;
        }
        power(n, I[I_NL], u, I[I_LEN], PL(P_START), I[I_FREEZE] ? 0 : t, I[I_WARM], PD(P_LOAD_BASE),
              PD(P_LOAD_SHAPE), PD(P_Q_RATIO), PD(P_PV_BASE), PD(P_PV_SHAPE), C(S_P), C(S_Q), PD(P_PW), N(S_PAV));
        /* the solve refreshes the tables in place: kept to roll an event second back */
        memcpy(backup, tables, ntab * sizeof(double));
        memcpy(backup + ntab, lo, n * nb * sizeof(double));
        memcpy(backup + ntab + n * nb, hi, n * nb * sizeof(double));
        int64_t ret = solve_(n, nb, I[I_NS], I[I_NSET], nc, I[I_NP2], I[I_MAXIT], D[D_TOL2], PD(P_PW),
                             PL(P_OWNER2), PD(P_SCALE2), C(S_U), PD(P_U0), PD(P_V0), PD(P_ZBT), PD(P_XT),
                             PL(P_SEL), PD(P_MTAB), PD(P_T_LOW), PD(P_T_MIN), PD(P_T_MAX), tables, lo, hi,
                             conv, N(S_U), PD(P_J), N(S_V), PD(P_REAL), PL(P_INTS));
        int roll = ret < 0 ? EV_INDEX : (ret & 2) ? EV_END : EV_FAIL;
        if (roll == EV_END) {
            magnitudes(n, nc, N(S_V), k, I[I_CW], PL(P_CH_INDEX), PD(P_CH_WEIGHT), N(S_VMAG));
            if (pick_abs(n, nc, N(S_V), PL(P_SENSE), PD(P_VSENSED)) < 0) roll = EV_INDEX;
        }
        if (roll == EV_END) {  /* tap control: sample, then the due actions */
            memcpy(save, tap, n * sizeof(int64_t));
            memcpy(save + n, pending, n * sizeof(int64_t));
            memcpy(save + 2 * n, due, n * sizeof(int64_t));
            memcpy(armed_save, armed, n);
            tap_sample(n, t, PD(P_VSENSED), ones, conv, D[D_VREG], D[D_HALF_BAND], D[D_PTRATIO], D[D_BASE_V],
                       I[I_DELAY], I[I_STEPS], tap, pending, armed, due);
            int64_t its = ret >> 2;
            int moves = tap_act(n, t, ones, conv, I[I_TAP_DELAY], I[I_STEPS], tap, pending, armed, due, PB(P_MOVED));
            if (moves) {
                roll = tap_move(p, I, D, N(S_VMAG), N(S_U), N(S_V), &its);
                if (roll != EV_END) {  /* (set_taps undone) */
                    const double *g = PD(P_GATHER);
                    memcpy(PL(P_SEL), g, n * sizeof(int64_t));
                    memcpy(PD(P_U0), g + n, 2 * n * nb * sizeof(double));
                    memcpy(PD(P_V0), g + n + 2 * n * nb, 2 * n * nc * sizeof(double));
                }
            }
            ret = (its << 2) | (ret & 3);
            if (roll == EV_END) {
                sparse_rows(n, N(S_VMAG), k, 1, u, I[I_AW], PL(P_AV_INDEX), PD(P_AV_WEIGHT), N(S_V_INV), u);
                if (attack_record(n, u, I[I_WINDOW], t, N(S_V_INV), ones, PL(P_KIND), PB(P_LAUNCHED),
                                  PL(P_A_START), PL(P_A_END), PD(P_V_HIST)))
                    roll = EV_ATTACK;  /* (recorded before the observers: they do not read it) */
            }
            if (roll != EV_END) {
                memcpy(tap, save, n * sizeof(int64_t));
                memcpy(pending, save + n, n * sizeof(int64_t));
                memcpy(due, save + 2 * n, n * sizeof(int64_t));
                memcpy(armed, armed_save, n);
            }
        }
        if (roll != EV_END) {
            memcpy(tables, backup, ntab * sizeof(double));
            memcpy(lo, backup + ntab, n * nb * sizeof(double));
            memcpy(hi, backup + ntab + n * nb, n * nb * sizeof(double));
            sw = sw0;
            ev = roll;
            break;
        }
        iterations = ret >> 2;
        if (I[I_DEVICE]) {
            device_vo(n, u, C(S_WIN), (uint8_t *)cur[S_REJ], C(S_PSI), C(S_S), C(S_LP), N(S_V_INV), PD(P_KERNEL), 0,
                      PD(P_OBS_COEF), N(S_WIN), (uint8_t *)nxt[S_REJ], N(S_PSI), N(S_S), N(S_LP), N(S_VO));
        } else {  /* the new x is v_mon itself (contiguous) */
            for (int64_t r = 0; r < n; r++) memcpy(N(S_X) + r * nmon, N(S_VMAG) + r * k, nmon * sizeof(double));
            channel_vo(n, nmon, C(S_X), C(S_PSI), C(S_S), C(S_LP), N(S_X), 0, PD(P_OBS_COEF), 0, N(S_PSI), N(S_S),
                       N(S_LP), N(S_VO));
        }
        stats(n, nvo, N(S_VO), k, N(S_VMAG), I[I_NBI], PL(P_IMB), N(S_VI_BUS), N(S_VI_WORST),
              (int64_t *)nxt[S_WORST_BUS], N(S_VO_WORST));
        bank(n, u, N(S_V_INV), N(S_PAV), PD(P_S_RATED), PD(P_SHARE), PD(P_ETA), PD(P_FA), PD(P_FB),
             PD(P_BANK_COEF), C(S_V_IN), C(S_V_HAT), C(S_U_P), C(S_U_Q), C(S_P), C(S_Q), 0, N(S_V_IN), N(S_V_HAT),
             N(S_U_P), N(S_U_Q), N(S_P), N(S_Q));
        accumulate(n, nvo, u, N(S_VO), N(S_VO_WORST), N(S_VI_WORST), N(S_PAV), PD(P_SHARE), N(S_U_P), 0,
                   PD(P_RATIO_COEF), PD(P_VO_MAX), PD(P_VI_MAX), PD(P_VO_SUM), PD(P_RATIO_SUM), PD(P_TMP));
        for (int64_t r = 0; r < n; r++) {  /* node-seconds outside range A */
            int64_t outside = 0;
            for (int64_t c = 0; c < nmon; c++) {
                const double x = N(S_VMAG)[r * k + c];
                outside += (x < D[D_RANGE_LO]) | (x > D[D_RANGE_HI]);
            }
            PD(P_COST)[r] = PD(P_COST)[r] + (double)outside;
        }
        for (int64_t r = 0; r < n; r++) { t[r] += 1; done_s[r] += 1; }
#undef C
#undef N
    }
    if (s > 0 && (s - 1) % 2) {  /* the last whole second wrote the scratch set: into the outputs */
        int64_t size[S_FIELDS];
        field_bytes(I, size);
        for (int i = 0; i < S_FIELDS; i++)
            if (size[i]) memcpy(f[i], sb[i], size[i]);
    }
    out[0] = s; out[1] = ev; out[2] = sw; out[3] = iterations;
}
