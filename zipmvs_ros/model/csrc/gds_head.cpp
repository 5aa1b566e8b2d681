// The GDS depth head of one direction in one pass, CPU inference: 3x3 conv (hd -> 8, padding 1)
// + ReLU, 1x1 conv (8 -> 8) + ReLU, 1x1 conv (8 -> 2), from the GRU's last hidden state as (hd, B,
// H, W) planes (what gds_gru returns) to the (B, 2, H, W) output the selection reads. oneDNN ran
// these as three calls with 8-channel maps written and read in between plus a layout copy;
// here the lanes run along x (L pixels, the ISA's vector width), the 8 intermediate channels stay in vector registers
// and only the two output planes are written:
//   a[o]  = relu(b1[o] + sum over c, valid (ky), kx of W1[o, c, ky, kx] * h[c, y+ky-1, x+kx-1])
//   m[k]  = relu(b2[k] + sum_o W2[k, o] a[o])
//   out[j] = b3[j] + sum_k W3[j, k] m[k]
// The sums run in a different order from oneDNN's (and as FMAs), so results agree to float
// rounding (the tests compare).
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "target_clones.h"
#include "vec.h"

#include <cstdint>
#include <cstring>

#pragma GCC optimize("fp-contract=fast")

namespace {

constexpr int kMid = 8;  // the head's intermediate channels
constexpr int kOut = 2;  // residual and direction score

struct HeadWeights {
  const float* w1;  // (3, 3, C, kMid): (ky, kx, c, o)
  const float* b1;  // (kMid)
  const float* w2;  // (kMid, kMid): (k, o)
  const float* b2;  // (kMid)
  const float* w3;  // (kOut, kMid)
  const float* b3;  // (kOut)
};

// L output pixels from the valid source rows: rows[i] is channel 0 of the source row with
// kernel row kys[i], channel c at + c * plane; readable for x in [x0 - 1, x0 + L].
template <int C, int L>
__attribute__((always_inline)) inline void head_chunk(const float* const* rows, const int* kys, int n, int64_t plane,
                                                      int64_t x0, const HeadWeights& wt, VecL<L>* out) {
  typedef VecL<L> V;
  V a[kMid];
  for (int o = 0; o < kMid; ++o) a[o] = V{} + wt.b1[o];
  for (int i = 0; i < n; ++i) {
    for (int kx = 0; kx < 3; ++kx) {
      const float* w = wt.w1 + (kys[i] * 3 + kx) * C * kMid;
      for (int c = 0; c < C; ++c) {
        const V v = load<L>(rows[i] + c * plane + x0 - 1 + kx);
        for (int o = 0; o < kMid; ++o) a[o] += w[c * kMid + o] * v;
      }
    }
  }
  for (int o = 0; o < kMid; ++o) a[o] = relu(a[o]);
  V m[kMid];
  for (int k = 0; k < kMid; ++k) {
    V s = V{} + wt.b2[k];
    for (int o = 0; o < kMid; ++o) s += wt.w2[k * kMid + o] * a[o];
    m[k] = relu(s);
  }
  for (int j = 0; j < kOut; ++j) {
    V s = V{} + wt.b3[j];
    for (int k = 0; k < kMid; ++k) s += wt.w3[j * kMid + k] * m[k];
    out[j] = s;
  }
}

// One output row of W pixels: out0 / out1 the rows of the two output planes.
template <int C, int L>
__attribute__((always_inline)) inline void head_row(const float* const* rows, const int* kys, int n, int64_t plane,
                                                    int64_t W, const HeadWeights& wt, float* out0, float* out1) {
  float edge[3][C][L + 2];
  const float* local[3];
  VecL<L> res[kOut];
  float part[kOut][L];
  for (int64_t x0 = 0; x0 < W; x0 += L) {
    const int m = static_cast<int>(W - x0 < L ? W - x0 : L);
    if (x0 >= 1 && x0 + L + 1 <= W) {
      head_chunk<C, L>(rows, kys, n, plane, x0, wt, res);
    } else {
      pad_border_chunk<C, L>(rows, n, plane, x0, W, edge, local);  // a chunk at an image border
      head_chunk<C, L>(local, kys, n, L + 2, 1, wt, res);
    }
    if (m == L) {
      store(out0 + x0, res[0]);
      store(out1 + x0, res[1]);
    } else {
      store(part[0], res[0]);
      store(part[1], res[1]);
      std::memcpy(out0 + x0, part[0], sizeof(float) * m);
      std::memcpy(out1 + x0, part[1], sizeof(float) * m);
    }
  }
}

ZIPMVS_LANE_VERSIONS(head_rows_8,
                     (const float* const* rows, const int* kys, int n, int64_t plane, int64_t W, const HeadWeights& wt,
                      float* out0, float* out1),
                     head_row<8, L>(rows, kys, n, plane, W, wt, out0, out1))

ZIPMVS_LANE_VERSIONS(head_rows_16,
                     (const float* const* rows, const int* kys, int n, int64_t plane, int64_t W, const HeadWeights& wt,
                      float* out0, float* out1),
                     head_row<16, L>(rows, kys, n, plane, W, wt, out0, out1))

// hidden (C, B, H, W) contiguous, C 8 or 16; w1 (3, 3, C, 8), b1 (8), w2 (8, 8), b2 (8), w3 (2, 8),
// b3 (2), all contiguous. Returns (B, 2, H, W).
at::Tensor gds_head(const at::Tensor& hidden, const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& w2,
                    const at::Tensor& b2, const at::Tensor& w3, const at::Tensor& b3) {
  for (const auto* t : {&hidden, &w1, &b1, &w2, &b2, &w3, &b3}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu() && t->is_contiguous(),
                "gds_head: contiguous float32 CPU tensors only");
  }
  TORCH_CHECK(hidden.dim() == 4, "gds_head: hidden must be (C, B, H, W)");
  const int64_t C = hidden.size(0), B = hidden.size(1), H = hidden.size(2), W = hidden.size(3);
  TORCH_CHECK(C == 8 || C == 16, "gds_head: 8 or 16 hidden channels");
  TORCH_CHECK(w1.dim() == 4 && w1.size(0) == 3 && w1.size(1) == 3 && w1.size(2) == C && w1.size(3) == kMid,
              "gds_head: w1 must be (3, 3, C, 8)");
  TORCH_CHECK(b1.numel() == kMid && w2.numel() == kMid * kMid && b2.numel() == kMid,
              "gds_head: b1 (8), w2 (8, 8), b2 (8)");
  TORCH_CHECK(w3.numel() == kOut * kMid && b3.numel() == kOut, "gds_head: w3 (2, 8), b3 (2)");
  auto out = at::empty({B, kOut, H, W}, hidden.options());
  const HeadWeights wt{w1.data_ptr<float>(), b1.data_ptr<float>(), w2.data_ptr<float>(),
                       b2.data_ptr<float>(), w3.data_ptr<float>(), b3.data_ptr<float>()};
  const float* ph = hidden.data_ptr<float>();
  float* po = out.data_ptr<float>();
  const int64_t plane = B * H * W;
  at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
    const float* rows[3];
    int kys[3];
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, y = r % H;
      int n = 0;
      for (int ky = 0; ky < 3; ++ky) {
        const int64_t ys = y + ky - 1;
        if (ys < 0 || ys >= H) continue;
        rows[n] = ph + (b * H + ys) * W;
        kys[n] = ky;
        ++n;
      }
      float* out0 = po + ((b * kOut) * H + y) * W;
      float* out1 = out0 + H * W;
      if (C == 8) {
        head_rows_8(rows, kys, n, plane, W, wt, out0, out1);
      } else {
        head_rows_16(rows, kys, n, plane, W, wt, out0, out1);
      }
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) {
  m.def("gds_head(Tensor hidden, Tensor w1, Tensor b1, Tensor w2, Tensor b2, Tensor w3, Tensor b3) -> Tensor");
}

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("gds_head", &gds_head); }
