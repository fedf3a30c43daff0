/* The attacks' per-second record and launch / stop test (derbench/der/attacks.py, the compiled engine). */
#include <stdint.h>
/* Record the active rows' voltages in their history slot; whether any active row launches or
   stops its attack at this second (the eager test, row by row). */
int attack_record(int64_t n, int64_t n_inv, int64_t window, const int64_t *t, const double *v,
                  const uint8_t *active, const int64_t *kind, const uint8_t *launched,
                  const int64_t *start, const int64_t *end, double *v_hist) {
    int any = 0;
    for (int64_t r = 0; r < n; r++) {
        if (!active[r]) continue;
        int64_t slot = ((t[r] % window) + window) % window;  /* (torch.remainder: never negative) */
        double *h = v_hist + (r * window + slot) * n_inv;
        const double *x = v + r * n_inv;
        for (int64_t k = 0; k < n_inv; k++) h[k] = x[k];
        int in_window = t[r] >= start[r] && t[r] < end[r];
        any |= (kind[r] != 0 && !launched[r] && in_window) || (launched[r] && t[r] >= end[r]);
    }
    return any;
}
#include "source_key.h"
