// A 16-float vector (GCC/Clang vector extension: one zmm register with AVX-512, two ymm with
// AVX2, four xmm / NEON registers elsewhere) and the helpers the kernels share (static: each
// translation unit inlines its own copy under its own flags).
#pragma once

#include <cstdint>
#include <cstring>

constexpr int kLanes = 16;
typedef float Vec __attribute__((vector_size(kLanes * sizeof(float))));

__attribute__((always_inline)) static inline Vec load(const float* p) {
  Vec v;
  std::memcpy(&v, p, sizeof(Vec));
  return v;
}

__attribute__((always_inline)) static inline void store(float* p, const Vec& v) { std::memcpy(p, &v, sizeof(Vec)); }

// The CO x 16 block acc[o][l] written channels-last, out[l * CO + o]. With GCC: log2(CO) rounds
// of pairwise lane interleaving (vector i with vector i + CO / 2, low and high halves; a perfect
// shuffle, whose CO-fold application is the transpose), then whole-vector stores.
template <int CO>
__attribute__((always_inline)) static inline void store_interleaved(Vec* acc, float* out) {
#if defined(__GNUC__) && !defined(__clang__)
  typedef int Index __attribute__((vector_size(kLanes * sizeof(int))));
  const Index lo = {0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23};
  const Index hi = {8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31};
  for (int round = 1; round < CO; round *= 2) {
    Vec next[CO];
    for (int i = 0; i < CO / 2; ++i) {
      next[2 * i] = __builtin_shuffle(acc[i], acc[i + CO / 2], lo);
      next[2 * i + 1] = __builtin_shuffle(acc[i], acc[i + CO / 2], hi);
    }
    for (int i = 0; i < CO; ++i) acc[i] = next[i];
  }
  for (int i = 0; i < CO; ++i) store(out + i * kLanes, acc[i]);
#else
  float tmp[CO][kLanes];
  for (int o = 0; o < CO; ++o) std::memcpy(tmp[o], &acc[o], sizeof(Vec));
  for (int l = 0; l < kLanes; ++l) {
    for (int o = 0; o < CO; ++o) out[l * CO + o] = tmp[o][l];
  }
#endif
}


// The inverse of store_interleaved: 16 channels-last voxels of CO channels (in[l * CO + o]) into
// CO vectors of 16 lanes. Each round splits pairs of vectors into their even and odd lanes.
template <int CO>
__attribute__((always_inline)) static inline void load_deinterleaved(const float* in, Vec* out) {
  for (int i = 0; i < CO; ++i) out[i] = load(in + i * kLanes);
#if defined(__GNUC__) && !defined(__clang__)
  typedef int Index __attribute__((vector_size(kLanes * sizeof(int))));
  const Index even = {0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30};
  const Index odd = {1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31};
  for (int round = 1; round < CO; round *= 2) {
    Vec next[CO];
    for (int i = 0; i < CO / 2; ++i) {
      next[i] = __builtin_shuffle(out[2 * i], out[2 * i + 1], even);
      next[i + CO / 2] = __builtin_shuffle(out[2 * i], out[2 * i + 1], odd);
    }
    for (int i = 0; i < CO; ++i) out[i] = next[i];
  }
#else
  float tmp[CO][kLanes];
  for (int l = 0; l < kLanes; ++l) {
    for (int o = 0; o < CO; ++o) tmp[o][l] = in[l * CO + o];
  }
  for (int o = 0; o < CO; ++o) out[o] = load(tmp[o]);
#endif
}

// A 16-voxel chunk at x0 that touches an image border: copies the span [x0 - 1, x0 + 16] of each
// of n source rows' CI planes (row i's plane c at rows[i] + c * plane) into edge with the zero
// padding, and points local[i] at the copies (their plane stride is kLanes + 2, x0 becomes 1).
template <int CI>
__attribute__((always_inline)) static inline void pad_border_chunk(const float* const* rows, int n, int64_t plane,
                                                                  int64_t x0, int64_t W, float (*edge)[CI][kLanes + 2],
                                                                  const float** local) {
  for (int i = 0; i < n; ++i) {
    for (int c = 0; c < CI; ++c) {
      for (int j = 0; j < kLanes + 2; ++j) {
        const int64_t xs = x0 - 1 + j;
        edge[i][c][j] = (xs >= 0 && xs < W) ? rows[i][c * plane + xs] : 0.0f;
      }
    }
    local[i] = edge[i][0];
  }
}
