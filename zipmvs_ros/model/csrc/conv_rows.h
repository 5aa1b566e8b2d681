// The source rows of one output row of a 3x3 (KD = 1) or 3x3x3 (KD = 3) convolution with stride 1
// and zero padding 1, shared by the row-wise convolution kernels.
#pragma once

#include <cstdint>

constexpr int kMaxSourceRows = 9;  // (kd, ky) pairs

// Output row r = (b, d, y) of a (B, D, H, W) volume. For every (kd, ky) whose source row lies in
// the volume: rows[n] = x + ((b D + d + kd - 1) H + y + ky - 1) * row_len (d itself when KD is 1)
// and taps[n] = w + (kd 3 + ky) * tap_len. Returns n (rows outside are the zero padding).
inline int source_rows(int64_t r, int64_t D, int64_t H, int64_t KD, const float* x, int64_t row_len, const float* w,
                       int64_t tap_len, const float** rows, const float** taps) {
  const int64_t b = r / (D * H), d = (r / H) % D, y = r % H;
  int n = 0;
  for (int64_t kd = 0; kd < KD; ++kd) {
    const int64_t ds = KD == 1 ? d : d + kd - 1;
    if (ds < 0 || ds >= D) continue;
    for (int64_t ky = 0; ky < 3; ++ky) {
      const int64_t ys = y + ky - 1;
      if (ys < 0 || ys >= H) continue;
      rows[n] = x + ((b * D + ds) * H + ys) * row_len;
      taps[n] = w + (kd * 3 + ky) * tap_len;
      ++n;
    }
  }
  return n;
}
