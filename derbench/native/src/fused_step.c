/* The compiled engine's per-iteration kernels (derbench/grid/fused.py): the load currents,
   an iterate's check and damping mix, and the per-row product with a table of tap settings'
   matrices, in float64 and float32. The only fused multiply-adds are the explicit ones. */
#include <math.h>
#include <stdint.h>
/* 0 when every sel[r] indexes one of the n_set matrices, else -1 (gather_mm reads sel blind) */
int64_t sel_in_range(int64_t b, const int64_t *sel, int64_t n_set) {
    for (int64_t r = 0; r < b; r++)
        if (sel[r] < 0 || sel[r] >= n_set) return -1;
    return 0;
}
#include "template.h"

#define T double
#define SUF
#include "fused_step_body.h"
#undef T
#undef SUF
#define T float
#define SUF f
#include "fused_step_body.h"
#undef T
#undef SUF
#include "source_key.h"
