// 3x3 (2D) or 3x3x3 (3D) convolution, stride 1, zero padding 1, from a few input channels stored
// as planes (B, C_in, D, H, W) (C_in 1, 3 or 8) to 8 or 16 output channels, with bias, an
// optional channels-last residual added and optional ReLU, written channels-last or as planes,
// for CPU inference. It serves the layers where oneDNN has few input channels to vectorise over:
// the first layer of each U-Net (the group-averaged cost, 1 -> 8), of ARNet (confidence) and of
// the refinement's depth branch (~9 GMAC/s in oneDNN on this project's Xeon, which also leaves
// the output in the plain layout the next layers copy), and the full-resolution layers of the
// pyramid's stem and of the refinement (3 -> 8 and 8 -> 8, ~45 GMAC/s in oneDNN, half its rate
// on 16+ channels). Here the lanes run along x: each output row is computed in chunks of L
// voxels (the ISA's vector width, vec.h), one accumulator vector per output channel,
//   acc[o] += W[kd, ky, kx, c, o] * x[c, d+kd-1, y+ky-1, x0+kx-1 .. x0+kx+L-2]
// over the valid source rows (kd, ky), the input channels and the three kx taps; then the
// residual (de-interleaved from channels-last), ReLU, and whole-vector stores (planes) or a
// perfect-shuffle interleave (channels-last). The sum runs in a different order from oneDNN's
// (and as FMAs), so results agree to float rounding (the tests compare).
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "conv_rows.h"
#include "target_clones.h"
#include "vec.h"

#include <cstdint>
#include <cstring>

// The build turns fp contraction off for the sweep's sake; here the sum's order already differs
// from oneDNN's, so each multiply-add may be one FMA.
#pragma GCC optimize("fp-contract=fast")

namespace {

struct Output {
  const float* bias;      // (CO)
  const float* residual;  // channels-last row of the residual (W x CO) or nullptr
  bool relu;
  bool channels_last;
  float* out;             // channels-last: the row (W x CO); planes: channel 0's row
  int64_t plane;          // planes: the output's channel stride
};

// One chunk of L output voxels starting at x0 from the valid source rows into acc (one vector
// per output channel). src[i] is channel 0 of a source row, channel c at + c * plane, readable
// for x in [x0 - 1, x0 + L]; taps[i] holds the row's weights laid out (kx, c, o).
template <int CI, int CO, int L>
__attribute__((always_inline)) inline void chunk(const float* const* src, const float* const* taps, int n, int64_t plane,
                                                 int64_t x0, const float* bias, VecL<L>* acc) {
  for (int o = 0; o < CO; ++o) acc[o] = VecL<L>{} + bias[o];
  for (int i = 0; i < n; ++i) {
    for (int kx = 0; kx < 3; ++kx) {
      const float* w = taps[i] + kx * CI * CO;
      for (int c = 0; c < CI; ++c) {
        const VecL<L> v = load<L>(src[i] + c * plane + x0 - 1 + kx);
        for (int o = 0; o < CO; ++o) acc[o] += w[c * CO + o] * v;
      }
    }
  }
}

// Residual, ReLU and the store of a chunk's m voxels (m < L at the row's end).
template <int CO, int L>
__attribute__((always_inline)) inline void finish(VecL<L>* acc, const Output& o, int64_t x0, int m) {
  float part[CO * L];
  if (o.residual != nullptr) {
    VecL<L> res[CO];
    const float* r = o.residual + x0 * CO;
    if (m < L) {
      std::memset(part, 0, sizeof(part));
      std::memcpy(part, r, sizeof(float) * m * CO);
      r = part;
    }
    load_deinterleaved<CO, L>(r, res);
    for (int c = 0; c < CO; ++c) acc[c] += res[c];
  }
  if (o.relu) {
    for (int c = 0; c < CO; ++c) acc[c] = relu(acc[c]);
  }
  if (o.channels_last) {
    if (m == L) {
      store_interleaved<CO, L>(acc, o.out + x0 * CO);
    } else {
      store_interleaved<CO, L>(acc, part);
      std::memcpy(o.out + x0 * CO, part, sizeof(float) * m * CO);
    }
    return;
  }
  for (int c = 0; c < CO; ++c) {
    if (m == L) {
      store(o.out + c * o.plane + x0, acc[c]);
    } else {
      store(part, acc[c]);
      std::memcpy(o.out + c * o.plane + x0, part, sizeof(float) * m);
    }
  }
}

// One output row of W voxels from its valid source rows.
template <int CI, int CO, int L>
__attribute__((always_inline)) inline void row_kernel(const float* const* rows, const float* const* taps, int n,
                                                      int64_t plane, int64_t W, const Output& o) {
  VecL<L> acc[CO];
  float edge[kMaxSourceRows][CI][L + 2];
  const float* local[kMaxSourceRows];
  for (int64_t x0 = 0; x0 < W; x0 += L) {
    const int m = static_cast<int>(W - x0 < L ? W - x0 : L);
    if (x0 >= 1 && x0 + L + 1 <= W) {
      chunk<CI, CO, L>(rows, taps, n, plane, x0, o.bias, acc);
    } else {
      pad_border_chunk<CI, L>(rows, n, plane, x0, W, edge, local);  // a chunk at an image border
      chunk<CI, CO, L>(local, taps, n, L + 2, 1, o.bias, acc);
    }
    finish<CO, L>(acc, o, x0, m);
  }
}

typedef void (*RowFn)(const float* const*, const float* const*, int, int64_t, int64_t, const Output&);

#define ZIPMVS_ROWS(CI, CO)                                                                                   \
  ZIPMVS_LANE_VERSIONS(rows_##CI##_##CO,                                                                      \
                       (const float* const* rows, const float* const* taps, int n, int64_t plane, int64_t W, \
                        const Output& o),                                                                    \
                       row_kernel<CI, CO, L>(rows, taps, n, plane, W, o))
ZIPMVS_ROWS(1, 8)
ZIPMVS_ROWS(1, 16)
ZIPMVS_ROWS(3, 8)
ZIPMVS_ROWS(8, 8)
#undef ZIPMVS_ROWS

RowFn row_function(int64_t ci, int64_t co) {
  if (ci == 1 && co == 8) return &rows_1_8;
  if (ci == 1 && co == 16) return &rows_1_16;
  if (ci == 3 && co == 8) return &rows_3_8;
  if (ci == 8 && co == 8) return &rows_8_8;
  return nullptr;
}

// x (B, CI, D, H, W) contiguous (D = 1 for an image); weight (KD, 3, 3, CI, CO) contiguous with
// KD 1 or 3; bias (CO) or undefined; residual (B, D, H, W, CO) contiguous or undefined. Returns
// (B, D, H, W, CO) (channels_last) or (B, CO, D, H, W).
at::Tensor planar_conv(const at::Tensor& x, const at::Tensor& weight, const c10::optional<at::Tensor>& bias,
                       const c10::optional<at::Tensor>& residual, bool relu, bool channels_last) {
  TORCH_CHECK(x.scalar_type() == at::kFloat && x.device().is_cpu() && x.dim() == 5 && x.is_contiguous(),
              "planar_conv: x must be a contiguous float32 CPU (B, C_in, D, H, W) tensor");
  TORCH_CHECK(weight.scalar_type() == at::kFloat && weight.dim() == 5 && weight.is_contiguous(),
              "planar_conv: weight must be a contiguous float32 (KD, 3, 3, C_in, C_out) tensor");
  const int64_t B = x.size(0), CI = x.size(1), D = x.size(2), H = x.size(3), W = x.size(4);
  const int64_t KD = weight.size(0), CO = weight.size(4);
  TORCH_CHECK((KD == 1 || KD == 3) && weight.size(1) == 3 && weight.size(2) == 3 && weight.size(3) == CI,
              "planar_conv: weight must be (1 or 3, 3, 3, C_in, C_out)");
  const RowFn fn = row_function(CI, CO);
  TORCH_CHECK(fn != nullptr, "planar_conv: (C_in, C_out) must be (1, 8), (1, 16), (3, 8) or (8, 8)");
  auto b = bias.has_value() && bias->defined() ? bias->to(at::kFloat).contiguous() : at::zeros({CO}, x.options());
  TORCH_CHECK(b.numel() == CO, "planar_conv: bias must have C_out values");
  const bool has_res = residual.has_value() && residual->defined();
  at::Tensor res;
  if (has_res) {
    res = residual->contiguous();
    TORCH_CHECK(res.scalar_type() == at::kFloat && res.dim() == 5 && res.size(0) == B && res.size(1) == D &&
                    res.size(2) == H && res.size(3) == W && res.size(4) == CO,
                "planar_conv: residual must be (B, D, H, W, C_out)");
  }
  auto out = channels_last ? at::empty({B, D, H, W, CO}, x.options()) : at::empty({B, CO, D, H, W}, x.options());
  const float* px = x.data_ptr<float>();
  const float* pw = weight.data_ptr<float>();
  const float* pb = b.data_ptr<float>();
  const float* pr = has_res ? res.data_ptr<float>() : nullptr;
  float* po = out.data_ptr<float>();
  const int64_t volume = D * H * W;
  at::parallel_for(0, B * D * H, 1, [&](int64_t begin, int64_t end) {
    const float* rows[kMaxSourceRows];
    const float* taps[kMaxSourceRows];
    for (int64_t r = begin; r < end; ++r) {
      const int64_t bi = r / (D * H), rr = r % (D * H);
      const int n = source_rows(rr, D, H, KD, px + bi * CI * volume, W, pw, 3 * CI * CO, rows, taps);
      Output o{pb, pr != nullptr ? pr + r * W * CO : nullptr, relu, channels_last,
               channels_last ? po + r * W * CO : po + bi * CO * volume + rr * W, volume};
      fn(rows, taps, n, volume, W, o);
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) {
  m.def("planar_conv(Tensor x, Tensor weight, Tensor? bias, Tensor? residual, bool relu, bool channels_last) -> Tensor");
}

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("planar_conv", &planar_conv); }
