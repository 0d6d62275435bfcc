// Bilinear sampling of (B, C, H, W) maps at (B, H', W', 2) pixel coordinates,
// forward and backward (gradients to the map and to the coordinates).
//
// Work goes row by row of the output grid: the corner indices and weights of
// a row are computed once, then every channel is a gather-and-blend over the
// row (vectorised, see simd.h). Corners outside the map get weight 0 and a
// clamped, valid index. Non-finite coordinates are counted and reported so
// the Python layer can raise instead of returning garbage.
#include <algorithm>
#include <cmath>
#include <type_traits>
#include <vector>

#include "kernels.h"

#include "buffer.h"
#include "parallel.h"
#include "simd.h"

namespace cir {

namespace {

template <typename T>
struct RowTaps {
  std::vector<int32_t> idx;  // 4 x n corner indices, clamped into the map
  std::vector<T> w;          // 4 x n corner weights (0 outside the map)
  std::vector<T> inside;     // 4 x n: 1 where the corner lies in the map
  std::vector<T> fx, fy;     // fractional offsets, for the coordinate gradient
  int64_t nonfinite = 0;
  explicit RowTaps(int64_t n) : idx(4 * n), w(4 * n), inside(4 * n), fx(n), fy(n) {}
  void compute(const T* coords, int64_t n, int64_t W, int64_t H) {
    nonfinite += bilinear_taps(coords, n, int32_t(W), int32_t(H), idx.data(), w.data(), inside.data(), fx.data(),
                               fy.data());
  }
  // indices and weights only, where the fast path allows it
  void compute_forward(const T* coords, int64_t n, int64_t W, int64_t H) {
    if constexpr (std::is_same_v<T, float>)
      nonfinite += bilinear_taps(coords, n, int32_t(W), int32_t(H), idx.data(), w.data(), nullptr, nullptr, nullptr);
    else
      compute(coords, n, W, H);
  }
};

void check_map_size(int64_t H, int64_t W) {
  if (H < 1 || W < 1) throw std::invalid_argument("image: empty spatial size");
  if (H * W >= (int64_t(1) << 31) || W > (1 << 30) || H > (1 << 30))
    throw std::invalid_argument("image: maps of 2^31 pixels or more are not supported");
}

}  // namespace

template <typename T>
int64_t bilinear_forward(py::array image_a, py::array coords_a, py::array out_a, int threads) {
  auto image = view<T>(image_a, "image", 4);
  auto coords = view<T>(coords_a, "coords", 4);
  auto out = view<T>(out_a, "out", 4, true);
  const int64_t B = image.dim(0), C = image.dim(1), H = image.dim(2), W = image.dim(3);
  const int64_t Ho = coords.dim(1), Wo = coords.dim(2);
  expect_shape(coords, "coords", {B, Ho, Wo, 2});
  expect_shape(out, "out", {B, C, Ho, Wo});
  check_map_size(H, W);
  const int64_t Q = Ho * Wo;
  std::vector<int64_t> nonfinite(std::max(1, threads), 0);
  py::gil_scoped_release release;
  // two chunks per thread: enough balance, few scratch allocations
  const int64_t grain = std::max<int64_t>(1, (B * Ho + 2 * threads - 1) / (2 * std::max(1, threads)));
  parallel_for(B * Ho, grain, threads, [&](int64_t begin, int64_t end, int thread) {
    RowTaps<T> taps(Wo);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / Ho, q0 = (row % Ho) * Wo;
      taps.compute_forward(coords.data + 2 * (b * Q + q0), Wo, W, H);
      for (int64_t ch = 0; ch < C; ++ch)
        blend_row(image.data + (b * C + ch) * H * W, taps.idx.data(), taps.w.data(), Wo,
                  out.data + (b * C + ch) * Q + q0);
    }
    nonfinite[thread] += taps.nonfinite;
  });
  int64_t total = 0;
  for (auto n : nonfinite) total += n;
  return total;
}

// grad_image is overwritten. Parallel over the batch: one batch element's
// scatter into its own map never races with another's, and the thread that
// scatters also zeroes the map (its cache lines then stay on that core).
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
  check_map_size(H, W);
  const int64_t Q = Ho * Wo;
  py::gil_scoped_release release;
  parallel_for(B, 1, threads, [&](int64_t begin, int64_t end, int) {
    RowTaps<T> taps(Wo);
    std::vector<T> gx(Wo), gy(Wo);
    for (int64_t b = begin; b < end; ++b) {
      if (need_image) std::fill(gimg.data + b * C * H * W, gimg.data + (b + 1) * C * H * W, T(0));
      for (int64_t r = 0; r < Ho; ++r) {
        const int64_t q0 = r * Wo;
        taps.compute(coords.data + 2 * (b * Q + q0), Wo, W, H);
        T* gc = need_coords ? gcrd.data + 2 * (b * Q + q0) : nullptr;
        const bool single = C == 1;  // one channel: write the interleaved gradient directly
        if (need_coords && !single) {
          std::fill(gx.begin(), gx.end(), T(0));
          std::fill(gy.begin(), gy.end(), T(0));
        }
        for (int64_t ch = 0; ch < C; ++ch) {
          const T* m = image.data + (b * C + ch) * H * W;
          const T* g = gout.data + (b * C + ch) * Q + q0;
          if (need_coords && single)
            blend_row_coord_grad_xy(m, taps.idx.data(), taps.inside.data(), taps.fx.data(), taps.fy.data(), g, Wo,
                                    gc);
          else if (need_coords)
            blend_row_coord_grad(m, taps.idx.data(), taps.inside.data(), taps.fx.data(), taps.fy.data(), g, Wo,
                                 gx.data(), gy.data());
          if (need_image) {
            scatter_row(gimg.data + (b * C + ch) * H * W, taps.idx.data(), taps.w.data(), g, Wo);
          }
        }
        if (need_coords && !single) {
          for (int64_t q = 0; q < Wo; ++q) {
            gc[2 * q] = gx[q];
            gc[2 * q + 1] = gy[q];
          }
        }
      }
    }
  });
}

template int64_t bilinear_forward<float>(py::array, py::array, py::array, int);
template int64_t bilinear_forward<double>(py::array, py::array, py::array, int);
template void bilinear_backward<float>(py::array, py::array, py::array, py::array, py::array, bool, bool, int);
template void bilinear_backward<double>(py::array, py::array, py::array, py::array, py::array, bool, bool, int);

}  // namespace cir
