// Fused plane-sweep warp + group-wise correlation for ZipMVS inference on the CPU.
//
// For reference pixel p with projection terms (ray_p, offset) and hypothesis depth d_j:
//   X = ray_p * d_j + offset,  (u, v) = (X_x / X_z, X_y / X_z)  (source pixel, centres at integers)
//   V^g(p, j) = (G / C) * sum_{c in g} ref[c](p) * bilinear(src[c], u, v)
// Bilinear sampling follows grid_sample(align_corners=True, padding_mode="zeros"): a corner
// outside the source image contributes nothing, a point behind the camera (X_z <= min_z) gives 0.
// The (C, D, H, W) warped volume is never materialised. No autograd: training keeps the eager
// warp + correlation (cost_volume.py), which this kernel is tested against.
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstring>
#include <vector>

namespace {

constexpr int64_t kPixelBlock = 32;

// One block of reference pixels at a time: results go to a (groups, D, block) buffer first, so
// the output is written in contiguous runs instead of G * D scattered floats per pixel.
// REDUCE: the mean over the groups (the cost of levels 2 and 1) instead of every group.
template <int C, int G, bool REDUCE>
void sweep(const float* ref, const float* src, const float* rays, const float* offset,
           const float* depth, float* out, int64_t B, int64_t D, int64_t HW, int64_t Hs,
           int64_t Ws, float min_z) {
  constexpr int Cg = C / G;
  constexpr int OG = REDUCE ? 1 : G;
  const float scale = 1.0f / static_cast<float>(Cg);
  const float wx = static_cast<float>(Ws > 1 ? Ws - 1 : 1), wy = static_cast<float>(Hs > 1 ? Hs - 1 : 1);
  const float nx = static_cast<float>(2.0 / static_cast<double>(Ws > 1 ? Ws - 1 : 1));
  const float ny = static_cast<float>(2.0 / static_cast<double>(Hs > 1 ? Hs - 1 : 1));
  const int64_t n_blocks = (HW + kPixelBlock - 1) / kPixelBlock;
  at::parallel_for(0, B * n_blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> buf(static_cast<size_t>(OG * D * kPixelBlock));
    float acc[C];
    float gsum[G];
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t b = blk / n_blocks, p0 = (blk % n_blocks) * kPixelBlock;
      const int64_t np = HW - p0 < kPixelBlock ? HW - p0 : kPixelBlock;
      const float* sb = src + b * Hs * Ws * C;
      const float* ray = rays + b * 3 * HW;
      const float ox = offset[b * 3], oy = offset[b * 3 + 1], oz = offset[b * 3 + 2];
      for (int64_t q = 0; q < np; ++q) {
        const int64_t p = p0 + q;
        const float* r = ref + (b * HW + p) * C;
        const float rx = ray[p], ry = ray[HW + p], rz = ray[2 * HW + p];
        const float* dep = depth + b * D * HW + p;
        for (int64_t j = 0; j < D; ++j) {
          const float d = dep[j * HW];
          const float z = rz * d + oz;
          bool any = false;
          if (z > min_z) {
            // Same float operations as the eager path (normalised grid, then grid_sample's
            // un-normalisation), so both sample at the same positions.
            const float gx = (rx * d + ox) / z * nx - 1.0f;
            const float gy = (ry * d + oy) / z * ny - 1.0f;
            const float u = (gx + 1.0f) / 2.0f * wx;
            const float v = (gy + 1.0f) / 2.0f * wy;
            if (u > -1.0f && v > -1.0f && u < static_cast<float>(Ws) && v < static_cast<float>(Hs)) {
              const float fx = std::floor(u), fy = std::floor(v);
              const int64_t x0 = static_cast<int64_t>(fx), y0 = static_cast<int64_t>(fy);
              const float ax = u - fx, ay = v - fy;
              const float w[4] = {(1.f - ax) * (1.f - ay), ax * (1.f - ay), (1.f - ax) * ay, ax * ay};
              const int64_t xs[4] = {x0, x0 + 1, x0, x0 + 1};
              const int64_t ys[4] = {y0, y0, y0 + 1, y0 + 1};
              for (int c = 0; c < C; ++c) acc[c] = 0.f;
              for (int k = 0; k < 4; ++k) {
                if (xs[k] < 0 || xs[k] >= Ws || ys[k] < 0 || ys[k] >= Hs) continue;
                any = true;
                const float wk = w[k];
                const float* s = sb + (ys[k] * Ws + xs[k]) * C;
                for (int c = 0; c < C; ++c) acc[c] += wk * s[c];
              }
            }
          }
          for (int g = 0; g < G; ++g) {
            float sum = 0.f;
            if (any) {
              for (int c = 0; c < Cg; ++c) sum += r[g * Cg + c] * acc[g * Cg + c];
            }
            gsum[g] = sum * scale;
          }
          if (REDUCE) {
            float total = 0.f;
            for (int g = 0; g < G; ++g) total += gsum[g];
            buf[j * kPixelBlock + q] = total / static_cast<float>(G);
          } else {
            for (int g = 0; g < G; ++g) buf[(g * D + j) * kPixelBlock + q] = gsum[g];
          }
        }
      }
      for (int64_t row = 0; row < OG * D; ++row) {
        std::memcpy(out + (b * OG * D + row) * HW + p0, buf.data() + row * kPixelBlock, sizeof(float) * np);
      }
    }
  });
}

// ref_hwc (B, H*W, C) and src_hwc (B, Hs, Ws, C) channels-last float32; rays (B, 3, H*W);
// offset (B, 3); depth (B, D, H*W). Returns (B, G, D, H*W), or (B, 1, D, H*W) with
// reduce_groups (the mean over the groups).
at::Tensor warp_group_correlation(const at::Tensor& ref_hwc, const at::Tensor& src_hwc,
                                  const at::Tensor& rays, const at::Tensor& offset,
                                  const at::Tensor& depth, int64_t groups, double min_z,
                                  bool reduce_groups) {
  TORCH_CHECK(ref_hwc.dim() == 3 && src_hwc.dim() == 4 && rays.dim() == 3 && offset.dim() == 2 &&
                  depth.dim() == 3, "warp_group_correlation: wrong ranks");
  for (const auto* t : {&ref_hwc, &src_hwc, &rays, &offset, &depth}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), "float32 CPU tensors only");
  }
  const auto ref = ref_hwc.contiguous(), src = src_hwc.contiguous(), ry = rays.contiguous();
  const auto off = offset.contiguous(), dep = depth.contiguous();
  const int64_t B = ref.size(0), HW = ref.size(1), C = ref.size(2);
  const int64_t Hs = src.size(1), Ws = src.size(2), D = dep.size(1);
  TORCH_CHECK(src.size(0) == B && src.size(3) == C, "src must be (B, Hs, Ws, C)");
  TORCH_CHECK(ry.size(0) == B && ry.size(1) == 3 && ry.size(2) == HW, "rays must be (B, 3, HW)");
  TORCH_CHECK(off.size(0) == B && off.size(1) == 3, "offset must be (B, 3)");
  TORCH_CHECK(dep.size(0) == B && dep.size(2) == HW, "depth must be (B, D, HW)");
  auto out = at::empty({B, reduce_groups ? 1 : groups, D, HW}, ref.options());
  const float mz = static_cast<float>(min_z);
#define ZIPMVS_SWEEP(CC, GG)                                                                       \
  if (C == CC && groups == GG) {                                                                   \
    auto run = reduce_groups ? &sweep<CC, GG, true> : &sweep<CC, GG, false>;                       \
    run(ref.data_ptr<float>(), src.data_ptr<float>(), ry.data_ptr<float>(), off.data_ptr<float>(), \
        dep.data_ptr<float>(), out.data_ptr<float>(), B, D, HW, Hs, Ws, mz);                       \
    return out;                                                                                    \
  }
  ZIPMVS_SWEEP(16, 8)
  ZIPMVS_SWEEP(32, 8)
  ZIPMVS_SWEEP(64, 8)
  ZIPMVS_SWEEP(16, 4)
  ZIPMVS_SWEEP(32, 4)
  ZIPMVS_SWEEP(64, 4)
  ZIPMVS_SWEEP(8, 8)
  ZIPMVS_SWEEP(8, 4)
#undef ZIPMVS_SWEEP
  TORCH_CHECK(false, "warp_group_correlation: no kernel for ", C, " channels in ", groups, " groups");
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(zipmvs, m) {
  m.def(
      "warp_group_correlation(Tensor ref_hwc, Tensor src_hwc, Tensor rays, Tensor offset, "
      "Tensor depth, int groups, float min_z, bool reduce_groups) -> Tensor");
}

TORCH_LIBRARY_IMPL(zipmvs, CPU, m) { m.impl("warp_group_correlation", &warp_group_correlation); }
