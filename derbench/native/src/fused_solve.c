/* The compiled engine's whole dense solve under tap control (derbench/grid/fused_solve.py),
   in float64 and float32. */
#include <math.h>
#include <stdint.h>
#include "constants.h"
#include "template.h"

/* The per-iteration kernels of fused_step.c are compiled into this library from their own
   source and called one row at a time: noipa keeps each as it is compiled there (no inlining
   or cloning into the solve, which could change the operand order of an instruction and so the
   spelling of a NaN); hidden, so that the calls bind to these copies (not through the PLT to a
   same-named global symbol). */
#if defined(__clang__)
#define STEP_API __attribute__((noinline, visibility("hidden")))
#else
#define STEP_API __attribute__((noipa, visibility("hidden")))
#endif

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

#define T double
#define SUF
#include "fused_solve_body.h"
#undef T
#undef SUF
#define T float
#define SUF f
#include "fused_solve_body.h"
#undef T
#undef SUF
#include "source_key.h"
