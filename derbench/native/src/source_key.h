/* In a library that setup.py builds (it defines DERBENCH_SOURCE_KEY): the key of the sources and
   flags it was built from (derbench.native.libraries.source_key), so that the loader can tell a
   stale build from the sources beside it. */
#ifdef DERBENCH_SOURCE_KEY
const char derbench_source_key[] = DERBENCH_SOURCE_KEY;
#endif
