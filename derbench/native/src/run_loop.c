/* The compiled engine's run loop (derbench/envs/run_loop.py): a stretch of simulated seconds of
   FeederSimulator.run in one call, on the training configuration (tap control with the whole
   dense solve, central observers, no re-arming). It calls the kernels of the per-call path
   (their sources are compiled in here, one copy of each) in the per-call order, so each
   second's bits are the per-call path's. It returns at what Python must handle: a second
   where not every row is active, a row whose power flow fails, a tap move, an attack launch
   or stop; that second is rolled back (the tables the solve refreshes in place and the tap
   state are restored; the switch of due settings and the attack record it wrote are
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
    P_VSENSED, P_TMP, P_MOVED, P_ONES, P_SETS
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
            if (tap_act(n, t, ones, conv, I[I_TAP_DELAY], I[I_STEPS], tap, pending, armed, due, PB(P_MOVED)))
                roll = EV_TAP;
            else {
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
