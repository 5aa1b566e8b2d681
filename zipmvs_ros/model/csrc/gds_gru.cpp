// The GDS convolutional GRU (1x1 gates) over one direction's samples, per pixel, CPU inference.
//
// For every pixel n with samples s_0..s_{S-1} (outermost first) of normalised inverse depth:
//   h = tanh(fx_init[:, n] + w_init_d * s_0)
//   for t = 1..S-1:
//     g   = fx_gates[:, n] + w_gate_d * s_t                  (3 hd rows: z, r, candidate)
//     zr  = sigmoid(g[:2hd] + W_zr h)
//     c   = tanh(g[2hd:] + W_c (r * h))
//     h   = h + z * (c - h)
// which is the eager loop in gds.py (addcmul / addmm / sigmoid / tanh / lerp on (rows, pixels)
// matrices), computed block by block so the state stays in cache instead of ~20 passes over
// (rows, pixels) arrays per direction. exp is a Cephes-style polynomial (relative error
// ~2e-7) written as plain loops the compiler vectorises; one clone per ISA is dispatched at load.
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "target_clones.h"

#include <cstdint>
#include <cstring>

namespace {

constexpr int kBlock = 64;
constexpr int kMaxHidden = 32;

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

ZIPMVS_CLONES
void gru_range(const float* fx_init, const float* fx_gates, const float* w_init_d, const float* w_gate_d,
               const float* w_zr, const float* w_c, const float* sampled, float* out, int64_t hd,
               int64_t steps, int64_t n_pix, int64_t begin, int64_t end) {
  float h[kMaxHidden][kBlock];
  float zr[2 * kMaxHidden][kBlock];
  float rh[kMaxHidden][kBlock];
  float c[kMaxHidden][kBlock];
  for (int64_t p0 = begin; p0 < end; p0 += kBlock) {
    const int nb = static_cast<int>(end - p0 < kBlock ? end - p0 : kBlock);
    const float* s0 = sampled + p0;
    for (int64_t i = 0; i < hd; ++i) {
      const float* f = fx_init + i * n_pix + p0;
      const float w = w_init_d[i];
      for (int p = 0; p < nb; ++p) h[i][p] = f[p] + w * s0[p];
      tanh_block(h[i], nb);
    }
    for (int64_t t = 1; t < steps; ++t) {
      const float* st = sampled + t * n_pix + p0;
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
    for (int64_t i = 0; i < hd; ++i) {
      std::memcpy(out + i * n_pix + p0, h[i], sizeof(float) * nb);
    }
  }
}

// fx_init (hd, N), fx_gates (3hd, N), w_init_d (hd), w_gate_d (3hd), w_zr (2hd, hd), w_c (hd, hd),
// sampled (S, N); returns the last hidden state (hd, N).
at::Tensor gds_gru(const at::Tensor& fx_init, const at::Tensor& fx_gates, const at::Tensor& w_init_d,
                   const at::Tensor& w_gate_d, const at::Tensor& w_zr, const at::Tensor& w_c,
                   const at::Tensor& sampled) {
  for (const auto* t : {&fx_init, &fx_gates, &w_init_d, &w_gate_d, &w_zr, &w_c, &sampled}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), "gds_gru: float32 CPU tensors only");
  }
  const auto fi = fx_init.contiguous(), fg = fx_gates.contiguous(), wi = w_init_d.contiguous();
  const auto wg = w_gate_d.contiguous(), wzr = w_zr.contiguous(), wc = w_c.contiguous();
  const auto sp = sampled.contiguous();
  const int64_t hd = fi.size(0), n_pix = fi.size(1), steps = sp.size(0);
  TORCH_CHECK(hd >= 1 && hd <= kMaxHidden, "gds_gru: hidden size must be 1..", kMaxHidden);
  TORCH_CHECK(fg.size(0) == 3 * hd && fg.size(1) == n_pix, "gds_gru: fx_gates must be (3hd, N)");
  TORCH_CHECK(wi.numel() == hd && wg.numel() == 3 * hd, "gds_gru: depth weights must have hd and 3hd entries");
  TORCH_CHECK(wzr.numel() == 2 * hd * hd && wc.numel() == hd * hd, "gds_gru: W_zr (2hd, hd), W_c (hd, hd)");
  TORCH_CHECK(sp.dim() == 2 && sp.size(1) == n_pix && steps >= 1, "gds_gru: sampled must be (S, N)");
  auto out = at::empty({hd, n_pix}, fi.options());
  const float *pfi = fi.data_ptr<float>(), *pfg = fg.data_ptr<float>(), *pwi = wi.data_ptr<float>();
  const float *pwg = wg.data_ptr<float>(), *pwzr = wzr.data_ptr<float>(), *pwc = wc.data_ptr<float>();
  const float* psp = sp.data_ptr<float>();
  float* po = out.data_ptr<float>();
  at::parallel_for(0, n_pix, 4 * kBlock, [&](int64_t begin, int64_t end) {
    gru_range(pfi, pfg, pwi, pwg, pwzr, pwc, psp, po, hd, steps, n_pix, begin, end);
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) {
  m.def(
      "gds_gru(Tensor fx_init, Tensor fx_gates, Tensor w_init_d, Tensor w_gate_d, Tensor w_zr, "
      "Tensor w_c, Tensor sampled) -> Tensor");
}

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("gds_gru", &gds_gru); }
