/* Kernels written once for both real types: a *_body.h file is included once per type with
   T (double or float) and SUF (empty or f) defined. FN(name) is name_ or name_f; FMA, SQRT,
   FABS, FMAX, FMIN are the <math.h> functions of T. */
#ifndef DERBENCH_TEMPLATE_H
#define DERBENCH_TEMPLATE_H
#define DERBENCH_CAT_(a, b) a##b
#define DERBENCH_CAT(a, b) DERBENCH_CAT_(a, b)
#define FN(name) DERBENCH_CAT(name##_, SUF)
#define FMA DERBENCH_CAT(fma, SUF)
#define SQRT DERBENCH_CAT(sqrt, SUF)
#define FABS DERBENCH_CAT(fabs, SUF)
#define FMAX DERBENCH_CAT(fmax, SUF)
#define FMIN DERBENCH_CAT(fmin, SUF)
#endif
