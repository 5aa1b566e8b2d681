// Per-ISA code on x86, picked at load time: the library stays portable (no -march=native) and
// still vectorises wide.
// - ZIPMVS_CLONES: GCC target_clones of a function whose loops the compiler vectorises, one
//   clone per level (AVX-512, AVX2, baseline).
// - ZIPMVS_LANE_VERSIONS(name, (params), body...): a function written on vectors of L floats
//   (vec.h), one version per level with that level's width as the constant L (16 AVX-512, 8 AVX2,
//   4 baseline; GCC function multiversioning). Off x86 (aarch64) one function with L = 16.
// ZIPMVS_ISA_CAP (set by the loader from ZIPMVS_CPU_ISA) leaves out the code above a level, so an
// AVX-512 machine can run, test and time the AVX2 or the baseline code: 2 (default) every level,
// 1 AVX2 and baseline, 0 baseline only.
#pragma once

#ifndef ZIPMVS_ISA_CAP
#define ZIPMVS_ISA_CAP 2
#endif

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)

#if ZIPMVS_ISA_CAP >= 2
#define ZIPMVS_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#define ZIPMVS_VERSION_AVX512(name, params, ...) \
  __attribute__((target("avx512f"))) void name params {   \
    constexpr int L = 16;                                 \
    __VA_ARGS__;                                          \
  }
#else
#define ZIPMVS_VERSION_AVX512(name, params, ...)
#endif

#if ZIPMVS_ISA_CAP >= 1
#if ZIPMVS_ISA_CAP == 1
#define ZIPMVS_CLONES __attribute__((target_clones("avx2", "default")))
#endif
#define ZIPMVS_VERSION_AVX2(name, params, ...) \
  __attribute__((target("avx2"))) void name params {   \
    constexpr int L = 8;                               \
    __VA_ARGS__;                                       \
  }
#else
#define ZIPMVS_CLONES
#define ZIPMVS_VERSION_AVX2(name, params, ...)
#endif

#define ZIPMVS_LANE_VERSIONS(name, params, ...)        \
  ZIPMVS_VERSION_AVX512(name, params, __VA_ARGS__)     \
  ZIPMVS_VERSION_AVX2(name, params, __VA_ARGS__)       \
  __attribute__((target("default"))) void name params { \
    constexpr int L = 4;                               \
    __VA_ARGS__;                                       \
  }

#else

#define ZIPMVS_CLONES
#define ZIPMVS_LANE_VERSIONS(name, params, ...) \
  void name params {                            \
    constexpr int L = 16;                       \
    __VA_ARGS__;                                \
  }

#endif
