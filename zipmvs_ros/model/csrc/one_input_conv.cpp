// 3x3 (2D) or 3x3x3 (3D) convolution from a single input channel, stride 1, zero padding 1, with
// bias and optional ReLU, written channels-last, for CPU inference: the first layer of each
// U-Net (the group-averaged cost, 1 -> 8 channels), of ARNet (confidence) and of the
// refinement's depth branch. oneDNN runs these at ~9 GMAC/s on this project's Xeon (one input
// channel gives its kernels nothing to vectorise over) and leaves the output in the plain layout,
// which the next layers then copy to channels-last. Here the lanes run along x: each output row
// is computed in chunks of 16 voxels, one accumulator vector per output channel,
//   acc[o] += W[o, kd, ky, kx] * x[d+kd-1, y+ky-1, x0+kx-1 .. x0+kx+14]
// over the valid source rows (kd, ky) and the three kx taps, then interleaved into the
// channels-last output. The sum runs in a different order from oneDNN's, so results agree to
// float rounding (the tests compare).
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "conv_rows.h"
#include "target_clones.h"
#include "vec16.h"

#include <cstdint>
#include <cstring>

// The build turns fp contraction off for the sweep's sake; here the sum's order already differs
// from oneDNN's, so each multiply-add may be one FMA.
#pragma GCC optimize("fp-contract=fast")

namespace {

// One chunk of 16 output voxels starting at x0 from the valid source rows into acc (one vector
// per output channel). src[i][x] must be readable for x in [x0 - 1, x0 + 16]; taps[i] holds the
// row's weights laid out (kx, o).
template <int CO>
__attribute__((always_inline)) inline void chunk(const float* const* src, const float* const* taps, int n, int64_t x0,
                                                 const float* bias, bool relu, Vec* acc) {
  for (int o = 0; o < CO; ++o) acc[o] = Vec{} + bias[o];
  for (int i = 0; i < n; ++i) {
    const float* s = src[i] + x0 - 1;
    const float* w = taps[i];
    for (int kx = 0; kx < 3; ++kx) {
      const Vec v = load(s + kx);
      for (int o = 0; o < CO; ++o) acc[o] += w[kx * CO + o] * v;
    }
  }
  if (relu) {
    for (int o = 0; o < CO; ++o) acc[o] = acc[o] > 0.0f ? acc[o] : Vec{};
  }
}

// One output row of W voxels (CO channels each, interleaved) from its valid source rows.
template <int CO>
__attribute__((always_inline)) inline void row_kernel(const float* const* rows, const float* const* taps, int n,
                                                      int64_t W, const float* bias, bool relu, float* out) {
  Vec acc[CO];
  float edge[kMaxSourceRows][kLanes + 2];
  const float* local[kMaxSourceRows];
  float partial[CO * kLanes];
  for (int64_t x0 = 0; x0 < W; x0 += kLanes) {
    const int m = static_cast<int>(W - x0 < kLanes ? W - x0 : kLanes);
    if (x0 >= 1 && x0 + kLanes + 1 <= W) {
      chunk<CO>(rows, taps, n, x0, bias, relu, acc);
    } else {
      // A chunk at an image border: copy its source span with the zero padding.
      for (int i = 0; i < n; ++i) {
        for (int j = 0; j < kLanes + 2; ++j) {
          const int64_t xs = x0 - 1 + j;
          edge[i][j] = (xs >= 0 && xs < W) ? rows[i][xs] : 0.0f;
        }
        local[i] = edge[i];
      }
      chunk<CO>(local, taps, n, 1, bias, relu, acc);
    }
    if (m == kLanes) {
      store_interleaved<CO>(acc, out + x0 * CO);
    } else {
      store_interleaved<CO>(acc, partial);
      std::memcpy(out + x0 * CO, partial, sizeof(float) * m * CO);
    }
  }
}

ZIPMVS_CLONES
void rows_out8(const float* const* rows, const float* const* taps, int n, int64_t W, const float* bias, bool relu,
               float* out) {
  row_kernel<8>(rows, taps, n, W, bias, relu, out);
}

ZIPMVS_CLONES
void rows_out16(const float* const* rows, const float* const* taps, int n, int64_t W, const float* bias, bool relu,
                float* out) {
  row_kernel<16>(rows, taps, n, W, bias, relu, out);
}

// x (B, D, H, W) contiguous (D = 1 for an image); weight (KD, 3, 3, CO) contiguous with KD 1 or
// 3; bias (CO) or undefined. Returns (B, D, H, W, CO): the channels-last output.
at::Tensor one_input_conv(const at::Tensor& x, const at::Tensor& weight, const c10::optional<at::Tensor>& bias,
                          bool relu) {
  TORCH_CHECK(x.scalar_type() == at::kFloat && x.device().is_cpu() && x.dim() == 4 && x.is_contiguous(),
              "one_input_conv: x must be a contiguous float32 CPU (B, D, H, W) tensor");
  TORCH_CHECK(weight.scalar_type() == at::kFloat && weight.dim() == 4 && weight.is_contiguous(),
              "one_input_conv: weight must be a contiguous float32 (KD, 3, 3, C_out) tensor");
  const int64_t B = x.size(0), D = x.size(1), H = x.size(2), W = x.size(3);
  const int64_t KD = weight.size(0), CO = weight.size(3);
  TORCH_CHECK((KD == 1 || KD == 3) && weight.size(1) == 3 && weight.size(2) == 3,
              "one_input_conv: weight must be (1 or 3, 3, 3, C_out)");
  TORCH_CHECK(CO == 8 || CO == 16, "one_input_conv: 8 or 16 output channels");
  auto b = bias.has_value() && bias->defined() ? bias->to(at::kFloat).contiguous() : at::zeros({CO}, x.options());
  TORCH_CHECK(b.numel() == CO, "one_input_conv: bias must have C_out values");
  auto out = at::empty({B, D, H, W, CO}, x.options());
  const float* px = x.data_ptr<float>();
  const float* pw = weight.data_ptr<float>();
  const float* pb = b.data_ptr<float>();
  float* po = out.data_ptr<float>();
  at::parallel_for(0, B * D * H, 1, [&](int64_t begin, int64_t end) {
    const float* rows[kMaxSourceRows];
    const float* taps[kMaxSourceRows];
    for (int64_t r = begin; r < end; ++r) {
      const int n = source_rows(r, D, H, KD, px, W, pw, 3 * CO, rows, taps);
      float* o = po + r * W * CO;
      if (CO == 8) {
        rows_out8(rows, taps, n, W, pb, relu, o);
      } else {
        rows_out16(rows, taps, n, W, pb, relu, o);
      }
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) { m.def("one_input_conv(Tensor x, Tensor weight, Tensor? bias, bool relu) -> Tensor"); }

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("one_input_conv", &one_input_conv); }
