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

#include "target_clones.h"

#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr int64_t kPixelBlock = 32;

struct Camera {
  float ox, oy, oz;  // K_src t
  float nx, ny;      // 2 / (W_s - 1), 2 / (H_s - 1): grid normalisation
  float wx, wy;      // W_s - 1, H_s - 1: grid_sample's un-normalisation
  int32_t ws, hs, channels;
  float min_z;
};

// Projection of a run of n pixels under one hypothesis, branch-free so it vectorises: the four
// bilinear corners' element offsets into the channels-last source (clamped into the image) and
// their weights, zero for a corner outside the image or a point behind the camera. The float
// operations are the eager path's (normalised grid, then grid_sample's un-normalisation). The
// camera is copied into locals and the pointers are restrict: with the struct read through a
// reference that might alias the outputs, GCC had kept this loop scalar.
ZIPMVS_CLONES
void project_run(const float* __restrict rx, const float* __restrict ry, const float* __restrict rz,
                 const float* __restrict d, int n, const Camera& cam, int32_t* __restrict corner,
                 float* __restrict weight) {
  const float ox = cam.ox, oy = cam.oy, oz = cam.oz, nx = cam.nx, ny = cam.ny, wx = cam.wx, wy = cam.wy;
  const float min_z = cam.min_z;
  const int32_t ws = cam.ws, hs = cam.hs, channels = cam.channels;
  const float umax = static_cast<float>(ws) + 1.0f, vmax = static_cast<float>(hs) + 1.0f;
  for (int q = 0; q < n; ++q) {
    const float z = rz[q] * d[q] + oz;
    const bool front = z > min_z;
    const float zs = front ? z : 1.0f;
    const float gx = (rx[q] * d[q] + ox) / zs * nx - 1.0f;
    const float gy = (ry[q] * d[q] + oy) / zs * ny - 1.0f;
    float u = (gx + 1.0f) / 2.0f * wx;
    float v = (gy + 1.0f) / 2.0f * wy;
    // Far outside (or NaN-free garbage behind the camera): pin to just outside the image. Max,
    // then min, as separate statements: the form GCC turns into vector max/min.
    u = u > -2.0f ? u : -2.0f;
    u = u < umax ? u : umax;
    v = v > -2.0f ? v : -2.0f;
    v = v < vmax ? v : vmax;
    const int32_t x0 = static_cast<int32_t>(u + 2.0f) - 2;  // floor for u >= -2
    const int32_t y0 = static_cast<int32_t>(v + 2.0f) - 2;
    const float ax = u - static_cast<float>(x0), ay = v - static_cast<float>(y0);
    const int32_t x1 = x0 + 1, y1 = y0 + 1;
    // Bitwise & on the conditions: && would branch (short-circuit) and keep the loop scalar.
    const bool in_x0 = (x0 >= 0) & (x0 < ws), in_x1 = (x1 >= 0) & (x1 < ws);
    const bool in_y0 = (y0 >= 0) & (y0 < hs), in_y1 = (y1 >= 0) & (y1 < hs);
    int32_t cx0 = x0 > 0 ? x0 : 0, cx1 = x1 > 0 ? x1 : 0, cy0 = y0 > 0 ? y0 : 0, cy1 = y1 > 0 ? y1 : 0;
    cx0 = cx0 < ws - 1 ? cx0 : ws - 1;
    cx1 = cx1 < ws - 1 ? cx1 : ws - 1;
    cy0 = cy0 < hs - 1 ? cy0 : hs - 1;
    cy1 = cy1 < hs - 1 ? cy1 : hs - 1;
    corner[0 * kPixelBlock + q] = (cy0 * ws + cx0) * channels;
    corner[1 * kPixelBlock + q] = (cy0 * ws + cx1) * channels;
    corner[2 * kPixelBlock + q] = (cy1 * ws + cx0) * channels;
    corner[3 * kPixelBlock + q] = (cy1 * ws + cx1) * channels;
    weight[0 * kPixelBlock + q] = (front & in_x0 & in_y0) ? (1.f - ax) * (1.f - ay) : 0.0f;
    weight[1 * kPixelBlock + q] = (front & in_x1 & in_y0) ? ax * (1.f - ay) : 0.0f;
    weight[2 * kPixelBlock + q] = (front & in_x0 & in_y1) ? (1.f - ax) * ay : 0.0f;
    weight[3 * kPixelBlock + q] = (front & in_x1 & in_y1) ? ax * ay : 0.0f;
  }
}

// One block of reference pixels at a time: the block's projections first (project_run), then
// per pixel the bilinear sample and the group dot products; results go to a (groups, D, block)
// buffer, so the output is written in contiguous runs instead of G * D scattered floats per pixel.
// REDUCE: the mean over the groups (the cost of levels 2 and 1) instead of every group.
template <int C, int G, bool REDUCE>
void sweep(const float* ref, const float* src, const float* rays, const float* offset,
           const float* depth, float* out, int64_t B, int64_t D, int64_t HW, int64_t Hs,
           int64_t Ws, float min_z) {
  constexpr int Cg = C / G;
  constexpr int OG = REDUCE ? 1 : G;
  const float scale = 1.0f / static_cast<float>(Cg);
  const int64_t n_blocks = (HW + kPixelBlock - 1) / kPixelBlock;
  at::parallel_for(0, B * n_blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> buf(static_cast<size_t>(OG * D * kPixelBlock));
    int32_t corner[4 * kPixelBlock];
    float weight[4 * kPixelBlock];
    float acc[C];
    float gsum[G];
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t b = blk / n_blocks, p0 = (blk % n_blocks) * kPixelBlock;
      const int n = static_cast<int>(HW - p0 < kPixelBlock ? HW - p0 : kPixelBlock);
      const float* sb = src + b * Hs * Ws * C;
      const float* ray = rays + b * 3 * HW + p0;
      const Camera cam{offset[b * 3], offset[b * 3 + 1], offset[b * 3 + 2],
                       static_cast<float>(2.0 / static_cast<double>(Ws > 1 ? Ws - 1 : 1)),
                       static_cast<float>(2.0 / static_cast<double>(Hs > 1 ? Hs - 1 : 1)),
                       static_cast<float>(Ws > 1 ? Ws - 1 : 1), static_cast<float>(Hs > 1 ? Hs - 1 : 1),
                       static_cast<int32_t>(Ws), static_cast<int32_t>(Hs), C, min_z};
      for (int64_t j = 0; j < D; ++j) {
        project_run(ray, ray + HW, ray + 2 * HW, depth + (b * D + j) * HW + p0, n, cam, corner, weight);
        for (int q = 0; q < n; ++q) {
          const float* r = ref + (b * HW + p0 + q) * C;
          const float* s0 = sb + corner[q];
          const float* s1 = sb + corner[kPixelBlock + q];
          const float* s2 = sb + corner[2 * kPixelBlock + q];
          const float* s3 = sb + corner[3 * kPixelBlock + q];
          const float w0 = weight[q], w1 = weight[kPixelBlock + q];
          const float w2 = weight[2 * kPixelBlock + q], w3 = weight[3 * kPixelBlock + q];
          // Same accumulation order as grid_sample: nw, ne, sw, se.
          for (int c = 0; c < C; ++c) acc[c] = w0 * s0[c];
          for (int c = 0; c < C; ++c) acc[c] += w1 * s1[c];
          for (int c = 0; c < C; ++c) acc[c] += w2 * s2[c];
          for (int c = 0; c < C; ++c) acc[c] += w3 * s3[c];
          for (int g = 0; g < G; ++g) {
            float sum = 0.f;
            for (int c = 0; c < Cg; ++c) sum += r[g * Cg + c] * acc[g * Cg + c];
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
        std::memcpy(out + (b * OG * D + row) * HW + p0, buf.data() + row * kPixelBlock, sizeof(float) * n);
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
