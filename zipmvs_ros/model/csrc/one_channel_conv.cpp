// 3x3 (2D) or 3x3x3 (3D) convolution with a single output channel, stride 1, zero padding 1, on a
// channels-last input, for CPU inference: the U-Nets' probability heads (8 -> 1 channels on the
// cost volumes) and the refinement's residual (8 -> 1 at full resolution). oneDNN runs these at a
// few GFLOP/s (one output channel leaves its vector lanes idle); here every output voxel is
//   out = bias + sum over the valid taps (kd, ky, kx) of  W[:, kd, ky, kx] . x[d+kd-1, y+ky-1, x+kx-1, :]
// with the channel dot products kept as C per-lane partial sums (one vector FMA per tap, the
// lanes summed once at the end). The summation order differs from oneDNN's, so results agree to
// float rounding (the tests compare).
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "conv_rows.h"
#include "target_clones.h"

#include <cstdint>

namespace {


// One output voxel at x from the valid source rows, taps kx0 .. kx1 - 1 (the image borders).
template <int C>
__attribute__((always_inline)) inline float voxel(const float* const* rows, const float* const* taps, int n_rows,
                                                  int64_t x, int kx0, int kx1, float bias) {
  float part[C];
  for (int c = 0; c < C; ++c) part[c] = 0.0f;
  for (int i = 0; i < n_rows; ++i) {
    const float* p = rows[i] + x * C;  // the centre tap's voxel
    for (int kx = kx0; kx < kx1; ++kx) {
      for (int c = 0; c < C; ++c) part[c] += taps[i][kx * C + c] * p[(kx - 1) * C + c];
    }
  }
  float sum = 0.0f;
  for (int c = 0; c < C; ++c) sum += part[c];
  return bias + sum;
}

// One output row of W voxels from its valid source rows. rows[i] points at a channels-last
// source row (W x C floats), taps[i] at the matching weights laid out (kx, c): 3 x C floats.
// Interior voxels go kBatch at a time, each with its own partial sums: independent chains of
// vector adds instead of one chain of 27 (the add latency, not the arithmetic, bounded a single
// voxel). Always inlined: each ISA clone below compiles it for its own vector width.
constexpr int kBatch = 8;

template <int C>
__attribute__((always_inline)) inline void row_kernel(const float* const* rows, const float* const* taps, int n_rows,
                                                      int64_t W, float bias, float* out) {
  if (W == 1) {
    out[0] = voxel<C>(rows, taps, n_rows, 0, 1, 2, bias);
    return;
  }
  out[0] = voxel<C>(rows, taps, n_rows, 0, 1, 3, bias);
  int64_t x = 1;
  for (; x + kBatch <= W - 1; x += kBatch) {
    float part[kBatch][C];
    for (int q = 0; q < kBatch; ++q) {
      for (int c = 0; c < C; ++c) part[q][c] = 0.0f;
    }
    for (int i = 0; i < n_rows; ++i) {
      const float* w = taps[i];
      const float* p = rows[i] + (x - 1) * C;
      for (int k = 0; k < 3 * C; k += C) {
        for (int q = 0; q < kBatch; ++q) {
          for (int c = 0; c < C; ++c) part[q][c] += w[k + c] * p[q * C + k + c];
        }
      }
    }
    for (int q = 0; q < kBatch; ++q) {
      float sum = 0.0f;
      for (int c = 0; c < C; ++c) sum += part[q][c];
      out[x + q] = bias + sum;
    }
  }
  for (; x < W - 1; ++x) out[x] = voxel<C>(rows, taps, n_rows, x, 0, 3, bias);
  out[W - 1] = voxel<C>(rows, taps, n_rows, W - 1, 0, 2, bias);
}

ZIPMVS_CLONES
void rows_8(const float* const* rows, const float* const* taps, int n, int64_t W, float bias, float* out) {
  row_kernel<8>(rows, taps, n, W, bias, out);
}

ZIPMVS_CLONES
void rows_16(const float* const* rows, const float* const* taps, int n, int64_t W, float bias, float* out) {
  row_kernel<16>(rows, taps, n, W, bias, out);
}

// x (B, D, H, W, C) contiguous (a channels-last volume, D = 1 for an image); weight (KD, 3, 3, C)
// contiguous with KD 1 or 3; bias a 1-element tensor or undefined. Returns (B, D, H, W).
at::Tensor one_channel_conv(const at::Tensor& x, const at::Tensor& weight, const c10::optional<at::Tensor>& bias) {
  TORCH_CHECK(x.scalar_type() == at::kFloat && x.device().is_cpu() && x.dim() == 5 && x.is_contiguous(),
              "one_channel_conv: x must be a contiguous float32 CPU (B, D, H, W, C) tensor");
  TORCH_CHECK(weight.scalar_type() == at::kFloat && weight.dim() == 4 && weight.is_contiguous(),
              "one_channel_conv: weight must be a contiguous float32 (KD, 3, 3, C) tensor");
  const int64_t B = x.size(0), D = x.size(1), H = x.size(2), W = x.size(3), C = x.size(4);
  const int64_t KD = weight.size(0);
  TORCH_CHECK((KD == 1 || KD == 3) && weight.size(1) == 3 && weight.size(2) == 3 && weight.size(3) == C,
              "one_channel_conv: weight must be (1 or 3, 3, 3, C)");
  TORCH_CHECK(C == 8 || C == 16, "one_channel_conv: 8 or 16 input channels");
  float b0 = 0.0f;
  if (bias.has_value() && bias->defined()) {
    TORCH_CHECK(bias->numel() == 1, "one_channel_conv: one bias value");
    b0 = bias->to(at::kFloat).item<float>();
  }
  auto out = at::empty({B, D, H, W}, x.options());
  const float* px = x.data_ptr<float>();
  const float* pw = weight.data_ptr<float>();
  float* po = out.data_ptr<float>();
  const int64_t row_len = W * C;
  at::parallel_for(0, B * D * H, 1, [&](int64_t begin, int64_t end) {
    const float* rows[kMaxSourceRows];
    const float* taps[kMaxSourceRows];
    for (int64_t r = begin; r < end; ++r) {
      const int n = source_rows(r, D, H, KD, px, row_len, pw, 3 * C, rows, taps);
      float* o = po + r * W;
      if (C == 8) {
        rows_8(rows, taps, n, W, b0, o);
      } else {
        rows_16(rows, taps, n, W, b0, o);
      }
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) { m.def("one_channel_conv(Tensor x, Tensor weight, Tensor? bias) -> Tensor"); }

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("one_channel_conv", &one_channel_conv); }
