// The pixel-wise view weight of one source view (ViewWeightNet, BatchNorm folded) and the group
// mean of its correlation volume, in one pass, for CPU inference at level 3. Per voxel (d, p):
//   h1 = relu(W1 c + b1),  h2 = relu(W2 h1 + b2),  o = w3 . h2 + b3     (c: the G group values)
// and per pixel weight = sigmoid(max_d o), mean[d, p] = (1 / G) sum_g c[g, d, p]. The eager path
// builds the (16, D, H, W) and (8, D, H, W) hidden volumes and reads the G-volume again for the
// mean; here a block of pixels goes through all depths in cache. The summation order differs from
// the eager matrix products, so results agree to float rounding (the tests compare).
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "target_clones.h"

#include <cmath>
#include <cstdint>
#include <limits>
#include <tuple>

namespace {

constexpr int kBlock = 64;
constexpr int kMaxGroups = 16;
constexpr int kMaxHidden = 32;

struct Mlp {
  const float *w1, *b1, *w2, *b2, *w3;
  float b3;
  int64_t g, h1, h2;
};

ZIPMVS_CLONES
void weight_block(const float* corr, const Mlp& net, int64_t D, int64_t HW, int64_t p0, int nb, bool want_mean,
                  float* weight, float* mean) {
  float h1[kMaxHidden][kBlock];
  float h2[kMaxHidden][kBlock];
  float best[kBlock];
  for (int p = 0; p < nb; ++p) best[p] = -std::numeric_limits<float>::infinity();
  const float inv_g = 1.0f / static_cast<float>(net.g);
  for (int64_t d = 0; d < D; ++d) {
    for (int64_t j = 0; j < net.h1; ++j) {
      float* a = h1[j];
      for (int p = 0; p < nb; ++p) a[p] = net.b1[j];
      for (int64_t g = 0; g < net.g; ++g) {
        const float w = net.w1[j * net.g + g];
        const float* c = corr + (g * D + d) * HW + p0;
        for (int p = 0; p < nb; ++p) a[p] += w * c[p];
      }
      for (int p = 0; p < nb; ++p) a[p] = a[p] > 0.0f ? a[p] : 0.0f;
    }
    for (int64_t k = 0; k < net.h2; ++k) {
      float* a = h2[k];
      for (int p = 0; p < nb; ++p) a[p] = net.b2[k];
      for (int64_t j = 0; j < net.h1; ++j) {
        const float w = net.w2[k * net.h1 + j];
        for (int p = 0; p < nb; ++p) a[p] += w * h1[j][p];
      }
      for (int p = 0; p < nb; ++p) a[p] = a[p] > 0.0f ? a[p] : 0.0f;
    }
    float o[kBlock];
    for (int p = 0; p < nb; ++p) o[p] = net.b3;
    for (int64_t k = 0; k < net.h2; ++k) {
      const float w = net.w3[k];
      for (int p = 0; p < nb; ++p) o[p] += w * h2[k][p];
    }
    for (int p = 0; p < nb; ++p) best[p] = o[p] > best[p] ? o[p] : best[p];
    if (want_mean) {
      float s[kBlock];
      for (int p = 0; p < nb; ++p) s[p] = 0.0f;
      for (int64_t g = 0; g < net.g; ++g) {
        const float* c = corr + (g * D + d) * HW + p0;
        for (int p = 0; p < nb; ++p) s[p] += c[p];
      }
      float* m = mean + d * HW + p0;
      for (int p = 0; p < nb; ++p) m[p] = s[p] * inv_g;
    }
  }
  for (int p = 0; p < nb; ++p) weight[p0 + p] = 1.0f / (1.0f + std::exp(-best[p]));
}

// corr (B, G, D, HW); w1 (H1, G), b1 (H1), w2 (H2, H1), b2 (H2), w3 (H2), b3. Returns the weight
// (B, HW) and, with want_mean, the group mean (B, D, HW) (else an empty tensor).
std::tuple<at::Tensor, at::Tensor> view_weights(const at::Tensor& corr, const at::Tensor& w1, const at::Tensor& b1,
                                                const at::Tensor& w2, const at::Tensor& b2, const at::Tensor& w3,
                                                double b3, bool want_mean) {
  for (const auto* t : {&corr, &w1, &b1, &w2, &b2, &w3}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu() && t->is_contiguous(),
                "view_weights: contiguous float32 CPU tensors only");
  }
  TORCH_CHECK(corr.dim() == 4, "view_weights: corr must be (B, G, D, HW)");
  const int64_t B = corr.size(0), G = corr.size(1), D = corr.size(2), HW = corr.size(3);
  const int64_t H1 = w1.size(0), H2 = w2.size(0);
  TORCH_CHECK(G >= 1 && G <= kMaxGroups && D >= 1, "view_weights: 1..", kMaxGroups, " groups, D >= 1");
  TORCH_CHECK(H1 >= 1 && H1 <= kMaxHidden && H2 >= 1 && H2 <= kMaxHidden, "view_weights: hidden sizes 1..", kMaxHidden);
  TORCH_CHECK(w1.dim() == 2 && w1.size(1) == G && b1.numel() == H1, "view_weights: w1 (H1, G), b1 (H1)");
  TORCH_CHECK(w2.dim() == 2 && w2.size(1) == H1 && b2.numel() == H2 && w3.numel() == H2,
              "view_weights: w2 (H2, H1), b2 (H2), w3 (H2)");
  auto weight = at::empty({B, HW}, corr.options());
  auto mean = want_mean ? at::empty({B, D, HW}, corr.options()) : at::empty({0}, corr.options());
  const Mlp net{w1.data_ptr<float>(), b1.data_ptr<float>(), w2.data_ptr<float>(), b2.data_ptr<float>(),
                w3.data_ptr<float>(), static_cast<float>(b3), G, H1, H2};
  const float* pc = corr.data_ptr<float>();
  float* pw = weight.data_ptr<float>();
  float* pm = want_mean ? mean.data_ptr<float>() : nullptr;
  const int64_t blocks = (HW + kBlock - 1) / kBlock;
  at::parallel_for(0, B * blocks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = i / blocks, p0 = (i % blocks) * kBlock;
      const int nb = static_cast<int>(HW - p0 < kBlock ? HW - p0 : kBlock);
      weight_block(pc + b * G * D * HW, net, D, HW, p0, nb, want_mean, pw + b * HW,
                   want_mean ? pm + b * D * HW : nullptr);
    }
  });
  return {weight, mean};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) {
  m.def(
      "view_weights(Tensor corr, Tensor w1, Tensor b1, Tensor w2, Tensor b2, Tensor w3, float b3, bool want_mean) "
      "-> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("view_weights", &view_weights); }
