/* In a library that setup.py builds (it defines DERBENCH_SOURCE_KEY): the key of the sources and
   flags it was built from (derbench.native.libraries.source_key), so that the loader can tell a
   stale build from the sources beside it. */
#if defined(DERBENCH_SOURCE_KEY) && !defined(DERBENCH_SOURCE_KEY_H)
#define DERBENCH_SOURCE_KEY_H  /* (once: run_loop.c includes other libraries' sources) */
const char derbench_source_key[] = DERBENCH_SOURCE_KEY;
#endif
