/* SuperLU's factors solved for a batch of right-hand sides, rows innermost
   (derbench/grid/sparse_solve.py). The results agree with SuperLU's to rounding, not bit for
   bit; each right-hand side is computed in one fixed order, whatever m. */
#include <stdint.h>

/* z -= a y on one unknown's planes (real zr, zi; ar + i ai times yr + i yi), m values. */
static inline void axpy(int64_t m, double ar, double ai, const double *restrict yr,
                        const double *restrict yi, double *restrict zr, double *restrict zi) {
    for (int64_t c = 0; c < m; c++) {
        zr[c] -= ar * yr[c] - ai * yi[c];
        zi[c] -= ar * yi[c] + ai * yr[c];
    }
}

/* A x = b for m right-hand sides. b, x: [n][m] interleaved complex (row-major); z: the
   [n][2][m] workspace; lower (lp, li, lv): the strictly lower part of L in CSR, upper (up,
   ui, uv): the strictly upper part of U, dinv: 1 / diag(U), all values interleaved complex;
   row i of Pr b is b[src[i]], and z's row i is x's row dst[i]. */
void lu_solve(int64_t n, int64_t m, const int64_t *lp, const int64_t *li, const double *lv,
              const int64_t *up, const int64_t *ui, const double *uv, const double *dinv,
              const int64_t *src, const int64_t *dst, const double *b, double *z, double *x) {
    for (int64_t i = 0; i < n; i++) {  /* L y = Pr b */
        double *restrict zr = z + i * 2 * m, *restrict zi = zr + m;
        const double *restrict bi = b + src[i] * 2 * m;
        for (int64_t c = 0; c < m; c++) {
            zr[c] = bi[2 * c];
            zi[c] = bi[2 * c + 1];
        }
        for (int64_t k = lp[i]; k < lp[i + 1]; k++) {
            const double *y = z + li[k] * 2 * m;
            axpy(m, lv[2 * k], lv[2 * k + 1], y, y + m, zr, zi);
        }
    }
    for (int64_t i = n - 1; i >= 0; i--) {  /* U z = y, then x = Pc z */
        double *restrict zr = z + i * 2 * m, *restrict zi = zr + m;
        for (int64_t k = up[i]; k < up[i + 1]; k++) {
            const double *y = z + ui[k] * 2 * m;
            axpy(m, uv[2 * k], uv[2 * k + 1], y, y + m, zr, zi);
        }
        double dr = dinv[2 * i], di = dinv[2 * i + 1];
        double *restrict xi = x + dst[i] * 2 * m;
        for (int64_t c = 0; c < m; c++) {
            double re = zr[c] * dr - zi[c] * di, im = zr[c] * di + zi[c] * dr;
            zr[c] = re;
            zi[c] = im;
            xi[2 * c] = re;
            xi[2 * c + 1] = im;
        }
    }
}
#include "source_key.h"
