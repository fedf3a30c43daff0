/* Time-mode regulator tap control over a batch of rows (derbench/grid/regulator.py,
   TapControl on the compiled engine). */
#include <math.h>
#include <stdint.h>
/* rows2: NULL, or a second mask the rows must also be in */
void tap_sample(int64_t n, const int64_t *t, const double *vs, const uint8_t *rows1, const uint8_t *rows2,
                double vreg, double half_band, double ptratio, double base_v, int64_t delay, int64_t steps,
                const int64_t *tap, int64_t *pending, uint8_t *armed, int64_t *due) {
    for (int64_t r = 0; r < n; r++) {
        const int on = rows1[r] && (rows2 == 0 || rows2[r]);
        double v = vs[r] / ptratio;
        int out = fabs(vreg - v) > half_band;
        double x = nearbyint((vreg - v) * ptratio / base_v / 0.00625);  /* half to even, as torch.round */
        int64_t p = out && x == x ? (int64_t)x : 0;  /* (a NaN voltage is never out of band) */
        int can = p > 0 ? tap[r] < steps : tap[r] > -steps;
        int arm = on && out && p != 0 && !armed[r] && can;
        if (arm) due[r] = t[r] + delay;
        if (on) { pending[r] = p; armed[r] = (armed[r] && out) || arm; }
    }
}
int tap_act(int64_t n, const int64_t *t, const uint8_t *rows1, const uint8_t *rows2, int64_t tap_delay,
            int64_t steps, int64_t *tap, int64_t *pending, uint8_t *armed, int64_t *due, uint8_t *moved) {
    int any = 0;
    for (int64_t r = 0; r < n; r++) {
        moved[r] = 0;
        if (!(rows1[r] && (rows2 == 0 || rows2[r]) && armed[r] && due[r] <= t[r])) continue;
        int64_t step = (pending[r] > 0) - (pending[r] < 0);
        if (step != 0) {
            int64_t nt = tap[r] + step;
            nt = nt < -steps ? -steps : (nt > steps ? steps : nt);
            moved[r] = nt != tap[r];
            any |= moved[r];
            tap[r] = nt;
            pending[r] -= step;
        }
        int more = step != 0 && pending[r] != 0;
        if (more) due[r] = t[r] + tap_delay;
        armed[r] = more;
    }
    return any;
}
#include "source_key.h"
