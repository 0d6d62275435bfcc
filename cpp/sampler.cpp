// Bilinear sampling of (B, C, H, W) maps at (B, H', W', 2) pixel coordinates,
// forward and backward (gradients to the map and to the coordinates).
#include "kernels.h"

#include <algorithm>

#include "bilinear.h"
#include "buffer.h"
#include "parallel.h"

namespace cir {

template <typename T>
void bilinear_forward(py::array image_a, py::array coords_a, py::array out_a, int threads) {
  auto image = view<T>(image_a, "image", 4);
  auto coords = view<T>(coords_a, "coords", 4);
  auto out = view<T>(out_a, "out", 4, true);
  const int64_t B = image.dim(0), C = image.dim(1), H = image.dim(2), W = image.dim(3);
  const int64_t Ho = coords.dim(1), Wo = coords.dim(2);
  expect_shape(coords, "coords", {B, Ho, Wo, 2});
  expect_shape(out, "out", {B, C, Ho, Wo});
  const int64_t Q = Ho * Wo;
  py::gil_scoped_release release;
  // rows of the output grid, so the (b, q) indices need no division per sample
  parallel_for(B * Ho, 8, threads, [&](int64_t begin, int64_t end, int) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / Ho;
      const T* img = image.data + b * C * H * W;
      for (int64_t q = (row % Ho) * Wo, qe = q + Wo; q < qe; ++q) {
        const T* c = coords.data + 2 * (b * Q + q);
        const Bilinear s = Bilinear::at(c[0], c[1], W, H);
        T* o = out.data + b * C * Q + q;
        if (s.far_outside) {
          for (int64_t ch = 0; ch < C; ++ch) o[ch * Q] = T(0);
          continue;
        }
        const bool in_x0 = s.x0 >= 0 && s.x0 < W, in_x1 = s.x0 + 1 >= 0 && s.x0 + 1 < W;
        const bool in_y0 = s.y0 >= 0 && s.y0 < H, in_y1 = s.y0 + 1 >= 0 && s.y0 + 1 < H;
        const double w00 = (in_y0 && in_x0) ? (1 - s.fx) * (1 - s.fy) : 0.0;
        const double w01 = (in_y0 && in_x1) ? s.fx * (1 - s.fy) : 0.0;
        const double w10 = (in_y1 && in_x0) ? (1 - s.fx) * s.fy : 0.0;
        const double w11 = (in_y1 && in_x1) ? s.fx * s.fy : 0.0;
        // clamp the corner indices so masked corners read a valid (ignored) address
        const int64_t x0 = std::min<int64_t>(std::max<int64_t>(s.x0, 0), W - 1);
        const int64_t x1 = std::min<int64_t>(std::max<int64_t>(s.x0 + 1, 0), W - 1);
        const int64_t y0 = std::min<int64_t>(std::max<int64_t>(s.y0, 0), H - 1);
        const int64_t y1 = std::min<int64_t>(std::max<int64_t>(s.y0 + 1, 0), H - 1);
        for (int64_t ch = 0; ch < C; ++ch) {
          const T* m = img + ch * H * W;
          o[ch * Q] = static_cast<T>(w00 * m[y0 * W + x0] + w01 * m[y0 * W + x1] + w10 * m[y1 * W + x0] +
                                     w11 * m[y1 * W + x1]);
        }
      }
    }
  });
}

// grad_image must be zero-filled by the caller. Parallel over the batch: one
// batch element's scatter into its own map never races with another's.
template <typename T>
void bilinear_backward(py::array image_a, py::array coords_a, py::array grad_out_a, py::array grad_image_a,
                       py::array grad_coords_a, bool need_image, bool need_coords, int threads) {
  auto image = view<T>(image_a, "image", 4);
  auto coords = view<T>(coords_a, "coords", 4);
  auto gout = view<T>(grad_out_a, "grad_out", 4);
  auto gimg = view<T>(grad_image_a, "grad_image", 4, true);
  auto gcrd = view<T>(grad_coords_a, "grad_coords", 4, true);
  const int64_t B = image.dim(0), C = image.dim(1), H = image.dim(2), W = image.dim(3);
  const int64_t Ho = coords.dim(1), Wo = coords.dim(2);
  expect_shape(coords, "coords", {B, Ho, Wo, 2});
  expect_shape(gout, "grad_out", {B, C, Ho, Wo});
  if (need_image) expect_shape(gimg, "grad_image", {B, C, H, W});
  if (need_coords) expect_shape(gcrd, "grad_coords", {B, Ho, Wo, 2});
  const int64_t Q = Ho * Wo;
  py::gil_scoped_release release;
  parallel_for(B, 1, threads, [&](int64_t begin, int64_t end, int) {
    for (int64_t b = begin; b < end; ++b) {
      const T* img = image.data + b * C * H * W;
      T* gi = need_image ? gimg.data + b * C * H * W : nullptr;
      for (int64_t q = 0; q < Q; ++q) {
        const T* c = coords.data + 2 * (b * Q + q);
        const Bilinear s = Bilinear::at(c[0], c[1], W, H);
        double gx = 0, gy = 0;
        if (!s.far_outside) {
          const bool in_x0 = s.x0 >= 0 && s.x0 < W, in_x1 = s.x0 + 1 >= 0 && s.x0 + 1 < W;
          const bool in_y0 = s.y0 >= 0 && s.y0 < H, in_y1 = s.y0 + 1 >= 0 && s.y0 + 1 < H;
          const bool k00 = in_y0 && in_x0, k01 = in_y0 && in_x1, k10 = in_y1 && in_x0, k11 = in_y1 && in_x1;
          const double w00 = (1 - s.fx) * (1 - s.fy), w01 = s.fx * (1 - s.fy);
          const double w10 = (1 - s.fx) * s.fy, w11 = s.fx * s.fy;
          const int64_t i00 = s.y0 * W + s.x0;
          for (int64_t ch = 0; ch < C; ++ch) {
            const double g = gout.data[(b * C + ch) * Q + q];
            const T* m = img + ch * H * W;
            const double v00 = k00 ? m[i00] : 0.0, v01 = k01 ? m[i00 + 1] : 0.0;
            const double v10 = k10 ? m[i00 + W] : 0.0, v11 = k11 ? m[i00 + W + 1] : 0.0;
            gx += g * ((v01 - v00) * (1 - s.fy) + (v11 - v10) * s.fy);
            gy += g * ((v10 - v00) * (1 - s.fx) + (v11 - v01) * s.fx);
            if (gi) {
              T* gm = gi + ch * H * W;
              if (k00) gm[i00] += static_cast<T>(g * w00);
              if (k01) gm[i00 + 1] += static_cast<T>(g * w01);
              if (k10) gm[i00 + W] += static_cast<T>(g * w10);
              if (k11) gm[i00 + W + 1] += static_cast<T>(g * w11);
            }
          }
        }
        if (need_coords) {
          gcrd.data[2 * (b * Q + q)] = static_cast<T>(gx);
          gcrd.data[2 * (b * Q + q) + 1] = static_cast<T>(gy);
        }
      }
    }
  });
}

template void bilinear_forward<float>(py::array, py::array, py::array, int);
template void bilinear_forward<double>(py::array, py::array, py::array, int);
template void bilinear_backward<float>(py::array, py::array, py::array, py::array, py::array, bool, bool, int);
template void bilinear_backward<double>(py::array, py::array, py::array, py::array, py::array, bool, bool, int);

}  // namespace cir
