// One clone of the marked function per x86 ISA level (AVX-512, AVX2, baseline), picked by the
// loader at run time: the library stays portable (no -march=native) and still vectorises wide.
#pragma once

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define ZIPMVS_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define ZIPMVS_CLONES
#endif
