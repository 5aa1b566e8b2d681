// Vectors of L floats (GCC/Clang vector extension) and the helpers the row-wise kernels share
// (static: each translation unit inlines its own copy under its own flags). The kernels that hold
// their work in such vectors are templates on L, and each x86 ISA runs its own instance at its own
// width (ZIPMVS_LANE_VERSIONS, target_clones.h): 16 lanes with AVX-512 (one zmm register), 8 with
// AVX2 (one ymm), 4 on the SSE2 baseline (one xmm); 16 elsewhere (NEON: four q registers). One
// 16-lane vector on AVX2 is two ymm registers, which GCC handled badly: compares, selects and
// shuffles of it became scalar code, and the many vectors of a block spilled to the stack.
#pragma once

#include <cstdint>
#include <cstring>
#include <utility>

template <int L>
struct Lanes {
  static_assert(L == 4 || L == 8 || L == 16, "vectors of 4, 8 or 16 floats");
  typedef float V __attribute__((vector_size(L * sizeof(float))));
  typedef int32_t I __attribute__((vector_size(L * sizeof(int32_t))));
};

template <int L>
using VecL = typename Lanes<L>::V;
template <int L>
using IVecL = typename Lanes<L>::I;

template <int L>
__attribute__((always_inline)) static inline VecL<L> load(const float* p) {
  VecL<L> v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

template <class V>
__attribute__((always_inline)) static inline void store(float* p, const V& v) {
  std::memcpy(p, &v, sizeof(V));
}

// max(v, 0) lane by lane (0 where v <= 0 or NaN).
template <class V>
__attribute__((always_inline)) static inline V relu(const V& v) {
  return v > 0.0f ? v : V{};
}

#if defined(__GNUC__) && !defined(__clang__)
// Shuffle masks for two L-lane vectors a, b (lanes of b numbered L .. 2L - 1): the interleave of
// their lanes Offset .. Offset + L/2 - 1 (a_k, b_k, a_k+1, b_k+1, ...), and every second lane of
// a then b starting at Odd.
template <int L, int Offset, int... k>
__attribute__((always_inline)) static inline IVecL<L> interleave_mask(std::integer_sequence<int, k...>) {
  return IVecL<L>{((k % 2) ? L : 0) + Offset + k / 2 ...};
}

template <int L, int Odd, int... k>
__attribute__((always_inline)) static inline IVecL<L> stride2_mask(std::integer_sequence<int, k...>) {
  return IVecL<L>{2 * k + Odd...};
}
#endif

// The CO x L block acc[o][l] written channels-last, out[l * CO + o]. With GCC: log2(CO) rounds
// of pairwise lane interleaving (vector i with vector i + CO / 2, low and high halves; a perfect
// shuffle, whose CO-fold application is the transpose for any L), then whole-vector stores.
template <int CO, int L>
__attribute__((always_inline)) static inline void store_interleaved(VecL<L>* acc, float* out) {
#if defined(__GNUC__) && !defined(__clang__)
  const IVecL<L> lo = interleave_mask<L, 0>(std::make_integer_sequence<int, L>{});
  const IVecL<L> hi = interleave_mask<L, L / 2>(std::make_integer_sequence<int, L>{});
  for (int round = 1; round < CO; round *= 2) {
    VecL<L> next[CO];
    for (int i = 0; i < CO / 2; ++i) {
      next[2 * i] = __builtin_shuffle(acc[i], acc[i + CO / 2], lo);
      next[2 * i + 1] = __builtin_shuffle(acc[i], acc[i + CO / 2], hi);
    }
    for (int i = 0; i < CO; ++i) acc[i] = next[i];
  }
  for (int i = 0; i < CO; ++i) store(out + i * L, acc[i]);
#else
  float tmp[CO][L];
  for (int o = 0; o < CO; ++o) std::memcpy(tmp[o], &acc[o], sizeof(VecL<L>));
  for (int l = 0; l < L; ++l) {
    for (int o = 0; o < CO; ++o) out[l * CO + o] = tmp[o][l];
  }
#endif
}

// The inverse of store_interleaved: L channels-last voxels of CO channels (in[l * CO + o]) into
// CO vectors of L lanes. Each round splits pairs of vectors into their even and odd lanes.
template <int CO, int L>
__attribute__((always_inline)) static inline void load_deinterleaved(const float* in, VecL<L>* out) {
  for (int i = 0; i < CO; ++i) out[i] = load<L>(in + i * L);
#if defined(__GNUC__) && !defined(__clang__)
  const IVecL<L> even = stride2_mask<L, 0>(std::make_integer_sequence<int, L>{});
  const IVecL<L> odd = stride2_mask<L, 1>(std::make_integer_sequence<int, L>{});
  for (int round = 1; round < CO; round *= 2) {
    VecL<L> next[CO];
    for (int i = 0; i < CO / 2; ++i) {
      next[i] = __builtin_shuffle(out[2 * i], out[2 * i + 1], even);
      next[i + CO / 2] = __builtin_shuffle(out[2 * i], out[2 * i + 1], odd);
    }
    for (int i = 0; i < CO; ++i) out[i] = next[i];
  }
#else
  float tmp[CO][L];
  for (int l = 0; l < L; ++l) {
    for (int o = 0; o < CO; ++o) tmp[o][l] = in[l * CO + o];
  }
  for (int o = 0; o < CO; ++o) out[o] = load<L>(tmp[o]);
#endif
}

// An L-voxel chunk at x0 that touches an image border: copies the span [x0 - 1, x0 + L] of each
// of n source rows' CI planes (row i's plane c at rows[i] + c * plane) into edge with the zero
// padding, and points local[i] at the copies (their plane stride is L + 2, x0 becomes 1).
template <int CI, int L>
__attribute__((always_inline)) static inline void pad_border_chunk(const float* const* rows, int n, int64_t plane,
                                                                  int64_t x0, int64_t W, float (*edge)[CI][L + 2],
                                                                  const float** local) {
  for (int i = 0; i < n; ++i) {
    for (int c = 0; c < CI; ++c) {
      for (int j = 0; j < L + 2; ++j) {
        const int64_t xs = x0 - 1 + j;
        edge[i][c][j] = (xs >= 0 && xs < W) ? rows[i][c * plane + xs] : 0.0f;
      }
    }
    local[i] = edge[i][0];
  }
}
