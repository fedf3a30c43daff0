/* Constants of derbench's Python code that the kernels compile in; each comment names the
   Python constant it must equal (tests/test_native.py checks them). */
#ifndef DERBENCH_CONSTANTS_H
#define DERBENCH_CONSTANTS_H
#define NREG 4          /* derbench.grid.loadmodels.N_REGIONS */
#define DAMP_AFTER 2    /* derbench.grid.damping.DAMP_AFTER */
#define HOP_AFTER 6     /* derbench.grid.damping.HOP_AFTER */
#define UNDAMP_AFTER 16 /* derbench.grid.damping.UNDAMP_AFTER */
#endif
