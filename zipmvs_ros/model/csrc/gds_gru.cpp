// The GDS convolutional GRU (1x1 gates) over one direction's samples, per pixel, CPU inference.
//
// For every pixel n = (b, y, x) the kernel first samples the previous level's normalised inverse
// depth along the direction, as the eager path does with grid_sample(align_corners=True,
// padding_mode="border"): sample t sits at offset outer(n) * frac_t from the pixel, outermost
// first. Then:
//   h = tanh(fx_init[:, n] + w_init_d * s_0)
//   for t = 1..S-1:
//     g   = fx_gates[:, n] + w_gate_d * s_t                  (3 hd rows: z, r, candidate)
//     zr  = sigmoid(g[:2hd] + W_zr h)
//     c   = tanh(g[2hd:] + W_c (r * h))
//     h   = h + z * (c - h)
// which is the eager loop in gds.py (addcmul / addmm / sigmoid / tanh / lerp on (rows, pixels)
// matrices), computed block by block so the state stays in cache instead of ~20 passes over
// (rows, pixels) arrays per direction, and without the eager grid, grid_sample and re-layout
// passes. exp is a Cephes-style polynomial (relative error ~2e-7) written as plain loops the
// compiler vectorises; one version per ISA is dispatched at load. With GCC, hidden sizes 8 and 16
// run L pixels at a time (the ISA's vector width, vec.h) with the whole state in vector
// registers (about 1.3x the block arrays at 256 x 368, the same float operations). The last hidden state comes back as (hd, N)
// planes, what the fused depth head (gds_head.cpp) reads.
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "target_clones.h"
#include "vec.h"

#include <cstdint>
#include <cstring>

namespace {

constexpr int kBlock = 128;
constexpr int kMaxHidden = 32;
constexpr int kMaxSteps = 16;

// exp on a block: Cephes expf (range reduction by ln 2, degree-5 polynomial, 2^n from exponent
// bits), |r| <= ln 2 / 2. Three plain loops so each vectorises (the bit reinterpretation is one block memcpy).
inline void exp_block(float* x, int n) {
  int32_t bits[kBlock];
  float scale[kBlock];
  for (int i = 0; i < n; ++i) {
    float v = x[i];
    v = v > 88.0f ? 88.0f : v;
    v = v < -87.0f ? -87.0f : v;
    // Round to nearest by the 1.5 * 2^23 trick (floorf would keep the loop scalar).
    const float fn = (v * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
    float r = v - fn * 0.693359375f;
    r = r + fn * 2.12194440e-4f;
    const float r2 = r * r;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    x[i] = p * r2 + r + 1.0f;
    bits[i] = (static_cast<int32_t>(fn) + 127) << 23;
  }
  std::memcpy(scale, bits, sizeof(float) * n);
  for (int i = 0; i < n; ++i) x[i] *= scale[i];
}

inline void sigmoid_block(float* x, int n) {
  for (int i = 0; i < n; ++i) x[i] = -x[i];
  exp_block(x, n);
  for (int i = 0; i < n; ++i) x[i] = 1.0f / (1.0f + x[i]);
}

// tanh(x) = 1 - 2 / (exp(2x) + 1), saturating for large |x|.
inline void tanh_block(float* x, int n) {
  for (int i = 0; i < n; ++i) x[i] = 2.0f * x[i];
  exp_block(x, n);
  for (int i = 0; i < n; ++i) x[i] = 1.0f - 2.0f / (x[i] + 1.0f);
}

// a = (g + w * s) + W_row . state, for one gate row over a block of pixels.
inline void preactivation(float* a, const float* g, float w, const float* s, const float* w_row,
                          const float (*state)[kBlock], int64_t hd, int nb) {
  for (int p = 0; p < nb; ++p) a[p] = 0.0f;
  for (int64_t j = 0; j < hd; ++j) {
    const float wj = w_row[j];
    for (int p = 0; p < nb; ++p) a[p] += wj * state[j][p];
  }
  for (int p = 0; p < nb; ++p) a[p] = (g[p] + w * s[p]) + a[p];
}

#if defined(__GNUC__) && !defined(__clang__)
#define ZIPMVS_GRU_IN_REGISTERS 1

// exp_block's operations on one vector of L lanes.
template <int L>
__attribute__((always_inline)) inline VecL<L> exp_vec(VecL<L> v) {
  typedef VecL<L> Vec;
  const Vec hi = Vec{} + 88.0f, lo = Vec{} - 87.0f;
  v = v > hi ? hi : v;
  v = v < lo ? lo : v;
  const Vec fn = (v * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  Vec r = v - fn * 0.693359375f;
  r = r + fn * 2.12194440e-4f;
  const Vec r2 = r * r;
  Vec p = Vec{} + 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  const IVecL<L> bits = (__builtin_convertvector(fn, IVecL<L>) + 127) << 23;
  Vec scale;
  std::memcpy(&scale, &bits, sizeof(Vec));
  return (p * r2 + r + 1.0f) * scale;
}

template <int L>
__attribute__((always_inline)) inline VecL<L> sigmoid_vec(VecL<L> x) { return 1.0f / (1.0f + exp_vec<L>(-x)); }

template <int L>
__attribute__((always_inline)) inline VecL<L> tanh_vec(VecL<L> x) { return 1.0f - 2.0f / (exp_vec<L>(2.0f * x) + 1.0f); }

// preactivation() for one gate row on L pixels whose state sits in registers.
template <int HD, int L>
__attribute__((always_inline)) inline VecL<L> preactivation_vec(const float* g, float w, const VecL<L>& s,
                                                                const float* w_row, const VecL<L>* state) {
  VecL<L> a = VecL<L>{};
  for (int j = 0; j < HD; ++j) a += w_row[j] * state[j];
  return (load<L>(g) + w * s) + a;
}

// The GRU of gru_range on L pixels (global index p, offset q in the block's samples) with the
// hidden state, gates and candidate held in vector registers (HD vectors each) instead of
// block arrays: the same float operations in the same order, a fraction of the loads and stores.
// Writes the last hidden state to out[i * n_pix + p .. + L - 1] (the (hd, N) rows).
template <int HD, int L>
__attribute__((always_inline)) inline void gru_group(const float* fx_init, const float* fx_gates, const float* w_init_d,
                                                     const float* w_gate_d, const float* w_zr, const float* w_c,
                                                     int64_t n_pix, int64_t p, const float (*samp)[kBlock], int q,
                                                     int64_t steps, float* out) {
  typedef VecL<L> Vec;
  Vec h[HD], a[HD], c[HD];
  const Vec s0 = load<L>(samp[0] + q);
  for (int i = 0; i < HD; ++i) h[i] = tanh_vec<L>(load<L>(fx_init + i * n_pix + p) + w_init_d[i] * s0);
  for (int64_t t = 1; t < steps; ++t) {
    const Vec st = load<L>(samp[t] + q);
    // r, then r * h in the same registers.
    for (int i = 0; i < HD; ++i) {
      const int64_t row = HD + i;
      a[i] = sigmoid_vec<L>(preactivation_vec<HD, L>(fx_gates + row * n_pix + p, w_gate_d[row], st, w_zr + row * HD, h));
    }
    for (int i = 0; i < HD; ++i) a[i] = a[i] * h[i];
    for (int i = 0; i < HD; ++i) {
      const int64_t row = 2 * HD + i;
      c[i] = tanh_vec<L>(preactivation_vec<HD, L>(fx_gates + row * n_pix + p, w_gate_d[row], st, w_c + i * HD, a));
    }
    // z from the old state (all of it before any update), then the update.
    for (int i = 0; i < HD; ++i) {
      a[i] = sigmoid_vec<L>(preactivation_vec<HD, L>(fx_gates + i * n_pix + p, w_gate_d[i], st, w_zr + i * HD, h));
    }
    for (int i = 0; i < HD; ++i) h[i] = h[i] + a[i] * (c[i] - h[i]);
  }
  for (int i = 0; i < HD; ++i) store(out + i * n_pix + p, h[i]);
}
#endif

// The direction's samples for pixels p0 .. p0 + nb - 1 into samp[t][p]. The float operations
// are the eager path's: offset = outer * frac, grid = (pixel + offset) * 2 / (size - 1) - 1, then
// grid_sample's un-normalisation, border clamp and bilinear weights (nw, ne, sw, se order).
// Pixel coordinates are stepped through the block (one division per block); the per-sample
// loop is branch-free over the block so it vectorises (gathers on AVX-512 / AVX2).
ZIPMVS_CLONES
void sample_block(const float* __restrict depth, const float* __restrict outer, const float* __restrict frac,
                  int64_t steps, int64_t H, int64_t W, float nx, float ny, int64_t p0, int nb,
                  float (*__restrict samp)[kBlock]) {
  const int64_t HW = H * W;
  const float wm1 = static_cast<float>(W - 1), hm1 = static_cast<float>(H - 1);
  const int32_t w32 = static_cast<int32_t>(W), h32 = static_cast<int32_t>(H);
  float px[kBlock], py[kBlock], ox[kBlock], oy[kBlock];
  int32_t base[kBlock];  // element offset of the pixel's depth map (b H W)
  int64_t b = p0 / HW, r = p0 - b * HW, y = r / W, x = r - y * W;
  for (int p = 0; p < nb; ++p) {
    px[p] = static_cast<float>(x);
    py[p] = static_cast<float>(y);
    ox[p] = outer[b * 2 * HW + y * W + x];
    oy[p] = outer[b * 2 * HW + HW + y * W + x];
    base[p] = static_cast<int32_t>(b * HW);
    if (++x == W) {
      x = 0;
      if (++y == H) {
        y = 0;
        ++b;
      }
    }
  }
  for (int64_t t = 0; t < steps; ++t) {
    const float ft = frac[t];
    float* __restrict st = samp[t];
    for (int p = 0; p < nb; ++p) {
      const float gx = (px[p] + ox[p] * ft) * nx - 1.0f;
      const float gy = (py[p] + oy[p] * ft) * ny - 1.0f;
      float u = (gx + 1.0f) / 2.0f * wm1;
      float v = (gy + 1.0f) / 2.0f * hm1;
      // Border padding clamps into the image (a NaN lands on 0 instead of an invalid index).
      // Max, then min, as two statements: the form GCC turns into vector max/min.
      u = u > 0.0f ? u : 0.0f;
      u = u < wm1 ? u : wm1;
      v = v > 0.0f ? v : 0.0f;
      v = v < hm1 ? v : hm1;
      const int32_t x0 = static_cast<int32_t>(u), y0 = static_cast<int32_t>(v);
      const float ax = u - static_cast<float>(x0), ay = v - static_cast<float>(y0);
      // On the last row/column the second corner's weight is 0: clamp its index.
      const int32_t dx = x0 + 1 < w32 ? 1 : 0, dy = y0 + 1 < h32 ? w32 : 0;
      const int32_t i00 = base[p] + y0 * w32 + x0;
      st[p] = depth[i00] * ((1.0f - ax) * (1.0f - ay)) + depth[i00 + dx] * (ax * (1.0f - ay)) +
              depth[i00 + dy] * ((1.0f - ax) * ay) + depth[i00 + dy + dx] * (ax * ay);
    }
  }
}

// The GRU over pixels begin .. end - 1 in blocks; whole blocks of hidden size 8 or 16 in groups of
// L pixels held in registers (gru_group), the rest through the block arrays.
template <int L>
__attribute__((always_inline)) inline void gru_range_lanes(const float* fx_init, const float* fx_gates,
                                                           const float* w_init_d, const float* w_gate_d,
                                                           const float* w_zr, const float* w_c, const float* depth,
                                                           const float* outer, const float* frac, float nx, float ny,
                                                           int64_t H, int64_t W, float* out, int64_t hd,
                                                           int64_t steps, int64_t n_pix, int64_t begin, int64_t end) {
  float samp[kMaxSteps][kBlock];
  float h[kMaxHidden][kBlock];
  float zr[2 * kMaxHidden][kBlock];
  float rh[kMaxHidden][kBlock];
  float c[kMaxHidden][kBlock];
  for (int64_t p0 = begin; p0 < end; p0 += kBlock) {
    const int nb = static_cast<int>(end - p0 < kBlock ? end - p0 : kBlock);
    sample_block(depth, outer, frac, steps, H, W, nx, ny, p0, nb, samp);
#ifdef ZIPMVS_GRU_IN_REGISTERS
    if (nb == kBlock && (hd == 8 || hd == 16)) {
      for (int q = 0; q < kBlock; q += L) {
        if (hd == 8) {
          gru_group<8, L>(fx_init, fx_gates, w_init_d, w_gate_d, w_zr, w_c, n_pix, p0 + q, samp, q, steps, out);
        } else {
          gru_group<16, L>(fx_init, fx_gates, w_init_d, w_gate_d, w_zr, w_c, n_pix, p0 + q, samp, q, steps, out);
        }
      }
      continue;
    }
#endif
    for (int64_t i = 0; i < hd; ++i) {
      const float* f = fx_init + i * n_pix + p0;
      const float w = w_init_d[i];
      for (int p = 0; p < nb; ++p) h[i][p] = f[p] + w * samp[0][p];
      tanh_block(h[i], nb);
    }
    for (int64_t t = 1; t < steps; ++t) {
      const float* st = samp[t];
      for (int64_t i = 0; i < 2 * hd; ++i) {
        preactivation(zr[i], fx_gates + i * n_pix + p0, w_gate_d[i], st, w_zr + i * hd, h, hd, nb);
        sigmoid_block(zr[i], nb);
      }
      for (int64_t i = 0; i < hd; ++i) {
        for (int p = 0; p < nb; ++p) rh[i][p] = zr[hd + i][p] * h[i][p];
      }
      for (int64_t i = 0; i < hd; ++i) {
        preactivation(c[i], fx_gates + (2 * hd + i) * n_pix + p0, w_gate_d[2 * hd + i], st, w_c + i * hd, rh, hd, nb);
        tanh_block(c[i], nb);
      }
      for (int64_t i = 0; i < hd; ++i) {
        for (int p = 0; p < nb; ++p) h[i][p] = h[i][p] + zr[i][p] * (c[i][p] - h[i][p]);
      }
    }
    for (int64_t i = 0; i < hd; ++i) std::memcpy(out + i * n_pix + p0, h[i], sizeof(float) * nb);
  }
}

ZIPMVS_LANE_VERSIONS(gru_range,
                     (const float* fx_init, const float* fx_gates, const float* w_init_d, const float* w_gate_d,
                      const float* w_zr, const float* w_c, const float* depth, const float* outer, const float* frac,
                      float nx, float ny, int64_t H, int64_t W, float* out, int64_t hd, int64_t steps, int64_t n_pix,
                      int64_t begin, int64_t end),
                     gru_range_lanes<L>(fx_init, fx_gates, w_init_d, w_gate_d, w_zr, w_c, depth, outer, frac, nx, ny,
                                        H, W, out, hd, steps, n_pix, begin, end))

// fx_init (hd, N), fx_gates (3hd, N), w_init_d (hd), w_gate_d (3hd), w_zr (2hd, hd), w_c (hd, hd);
// depth (B, H, W) normalised inverse depth, outer (B, 2, H, W) the outermost sample's offset
// (dx, dy) in pixels, frac (S) the samples' fractions of it (outermost first), nx / ny the grid
// normalisation 2 / max(W - 1, 1), 2 / max(H - 1, 1); N = B H W. Returns the last hidden state
// (hd, N), the layout of fx_init (planes of the (B, H, W) pixels, what the depth head reads).
at::Tensor gds_gru(const at::Tensor& fx_init, const at::Tensor& fx_gates, const at::Tensor& w_init_d,
                   const at::Tensor& w_gate_d, const at::Tensor& w_zr, const at::Tensor& w_c,
                   const at::Tensor& depth, const at::Tensor& outer, const at::Tensor& frac, double nx,
                   double ny) {
  for (const auto* t : {&fx_init, &fx_gates, &w_init_d, &w_gate_d, &w_zr, &w_c, &depth, &outer, &frac}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), "gds_gru: float32 CPU tensors only");
  }
  const auto fi = fx_init.contiguous(), fg = fx_gates.contiguous(), wi = w_init_d.contiguous();
  const auto wg = w_gate_d.contiguous(), wzr = w_zr.contiguous(), wc = w_c.contiguous();
  const auto dep = depth.contiguous(), out_off = outer.contiguous(), fr = frac.contiguous();
  const int64_t hd = fi.size(0), n_pix = fi.size(1), steps = fr.numel();
  TORCH_CHECK(hd >= 1 && hd <= kMaxHidden, "gds_gru: hidden size must be 1..", kMaxHidden);
  TORCH_CHECK(steps >= 1 && steps <= kMaxSteps, "gds_gru: samples must be 1..", kMaxSteps);
  TORCH_CHECK(fg.size(0) == 3 * hd && fg.size(1) == n_pix, "gds_gru: fx_gates must be (3hd, N)");
  TORCH_CHECK(wi.numel() == hd && wg.numel() == 3 * hd, "gds_gru: depth weights must have hd and 3hd entries");
  TORCH_CHECK(wzr.numel() == 2 * hd * hd && wc.numel() == hd * hd, "gds_gru: W_zr (2hd, hd), W_c (hd, hd)");
  TORCH_CHECK(dep.dim() == 3 && dep.size(0) * dep.size(1) * dep.size(2) == n_pix, "gds_gru: depth must be (B, H, W), B H W = N");
  TORCH_CHECK(out_off.dim() == 4 && out_off.size(0) == dep.size(0) && out_off.size(1) == 2 &&
                  out_off.size(2) == dep.size(1) && out_off.size(3) == dep.size(2),
              "gds_gru: outer must be (B, 2, H, W)");
  const int64_t H = dep.size(1), W = dep.size(2);
  auto out = at::empty({hd, n_pix}, fi.options());
  const float *pfi = fi.data_ptr<float>(), *pfg = fg.data_ptr<float>(), *pwi = wi.data_ptr<float>();
  const float *pwg = wg.data_ptr<float>(), *pwzr = wzr.data_ptr<float>(), *pwc = wc.data_ptr<float>();
  const float *pd = dep.data_ptr<float>(), *po_off = out_off.data_ptr<float>(), *pfr = fr.data_ptr<float>();
  const float fnx = static_cast<float>(nx), fny = static_cast<float>(ny);
  float* po = out.data_ptr<float>();
  at::parallel_for(0, n_pix, 4 * kBlock, [&](int64_t begin, int64_t end) {
    gru_range(pfi, pfg, pwi, pwg, pwzr, pwc, pd, po_off, pfr, fnx, fny, H, W, po, hd, steps, n_pix, begin, end);
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) {
  m.def(
      "gds_gru(Tensor fx_init, Tensor fx_gates, Tensor w_init_d, Tensor w_gate_d, Tensor w_zr, "
      "Tensor w_c, Tensor depth, Tensor outer, Tensor frac, float nx, float ny) -> Tensor");
}

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("gds_gru", &gds_gru); }
