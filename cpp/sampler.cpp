// Bilinear sampling of (B, C, H, W) maps at (B, H', W', 2) pixel coordinates,
// forward and backward (gradients to the map and to the coordinates).
//
// Each thread copies a batch element's maps into zero-bordered scratch maps
// (see kPadBefore), so that every corner read or write is in bounds without
// masks or branches. Work then goes row by row of the output grid: a row's corner
// indices and fractional offsets are computed once, then every channel is a
// vectorised gather-and-blend over the row; the map gradient is a scalar
// scatter. Non-finite coordinates are counted and reported so the Python
// layer can raise instead of returning garbage.
#include <algorithm>
#include <cmath>
#include <optional>
#include <vector>

#include "kernels.h"

#include "buffer.h"
#include "parallel.h"
#include "simd.h"

namespace cir {

namespace {

// The padded maps: 2 pixels of zeros on the top and left, 3 on the bottom and
// right (row stride Wp = W + 5). Every coordinate clamped to [-2, W + 1] x
// [-2, H + 1] then has its four corners inside the padded map: no masks, no
// clamped indices, no branches. The loops over a row of taps below are the
// sampler's vector code (see simd.h).
constexpr int32_t kPadBefore = 2, kPadAfter = 3;

// pidx[q]: padded index of corner (floor x, floor y); ax, ay: fractional
// offsets. Non-finite coordinates sample nothing; the return value counts them.
template <typename T>
CIR_CLONES int64_t padded_taps(const T* __restrict coords, int64_t n, int32_t W, int32_t H, int32_t* __restrict pidx,
                               T* __restrict ax, T* __restrict ay) {
  int32_t nonfinite = 0;
  const T lo = T(-2), hx = T(W) + 1, hy = T(H) + 1, big = T(3e38);
  const int32_t Wp = W + kPadBefore + kPadAfter;
  // Ternaries and std::floor, not std::min/max or a truncation trick: the form GCC vectorises
  // (with -fno-trapping-math, see CMakeLists.txt).
  for (int64_t q = 0; q < n; ++q) {
    T x = coords[2 * q], y = coords[2 * q + 1];
    const bool finite = (std::fabs(x) <= big) & (std::fabs(y) <= big);  // false for NaN and inf
    nonfinite += int32_t(!finite);
    x = finite ? x : lo;
    y = finite ? y : lo;
    x = x < lo ? lo : (x > hx ? hx : x);
    y = y < lo ? lo : (y > hy ? hy : y);
    const T xf = std::floor(x), yf = std::floor(y);
    ax[q] = x - xf;
    ay[q] = y - yf;
    pidx[q] = (int32_t(yf) + kPadBefore) * Wp + int32_t(xf) + kPadBefore;
  }
  return nonfinite;
}

// out[q]: the bilinear sample of the padded map mp at the taps.
template <typename T>
CIR_CLONES void padded_blend(const T* __restrict mp, int32_t Wp, const int32_t* __restrict pidx,
                             const T* __restrict ax, const T* __restrict ay, int64_t n, T* __restrict out) {
  const T *m01 = mp + 1, *m10 = mp + Wp, *m11 = mp + Wp + 1;
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) {
    const int32_t i = pidx[q];
    const T top = mp[i] + ax[q] * (m01[i] - mp[i]), bottom = m10[i] + ax[q] * (m11[i] - m10[i]);
    out[q] = top + ay[q] * (bottom - top);
  }
}

// g[q] times the derivatives of the sample at tap q along x and y.
template <typename T>
inline void tap_grad(const T* mp, int32_t Wp, int32_t i, T ax, T ay, T g, T& gx, T& gy) {
  const T v00 = mp[i], v01 = (mp + 1)[i], v10 = (mp + Wp)[i], v11 = (mp + Wp + 1)[i];
  gx = g * ((v01 - v00) * (1 - ay) + (v11 - v10) * ay);
  gy = g * ((v10 - v00) * (1 - ax) + (v11 - v01) * ax);
}

// Coordinate gradient of one channel from its padded map mp: gx[q] += g[q] d out[q] / dx, gy likewise.
template <typename T>
CIR_CLONES void padded_coord_grad(const T* __restrict mp, int32_t Wp, const int32_t* __restrict pidx,
                                  const T* __restrict ax, const T* __restrict ay, const T* __restrict g, int64_t n,
                                  T* __restrict gx, T* __restrict gy) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) {
    T dx, dy;
    tap_grad(mp, Wp, pidx[q], ax[q], ay[q], g[q], dx, dy);
    gx[q] += dx;
    gy[q] += dy;
  }
}

// The same for one channel, written (not added) interleaved: gxy[2q] = d/dx, gxy[2q+1] = d/dy.
template <typename T>
CIR_CLONES void padded_coord_grad_xy(const T* __restrict mp, int32_t Wp, const int32_t* __restrict pidx,
                                     const T* __restrict ax, const T* __restrict ay, const T* __restrict g,
                                     int64_t n, T* __restrict gxy) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) tap_grad(mp, Wp, pidx[q], ax[q], ay[q], g[q], gxy[2 * q], gxy[2 * q + 1]);
}

// Map gradient into the padded map gp: each corner += its bilinear weight * g[q].
// Scalar: neighbouring taps often share corners. Not contracted into FMAs, so the wide
// clone gives the baseline's values.
template <typename T>
CIR_CLONES CIR_NO_CONTRACT void padded_scatter(T* gp, int32_t Wp, const int32_t* pidx, const T* ax, const T* ay,
                                               const T* g, int64_t n) {
  for (int64_t q = 0; q < n; ++q) {
    const T gb = g[q] * ay[q], gt = g[q] - gb;  // bottom and top rows' shares
    const T a = ax[q];
    T* p = gp + pidx[q];
    p[0] += gt - gt * a;
    p[1] += gt * a;
    p[Wp] += gb - gb * a;
    p[Wp + 1] += gb * a;
  }
}

void check_map_size(int64_t H, int64_t W) {
  if (H < 1 || W < 1) throw std::invalid_argument("image: empty spatial size");
  if (H * W >= (int64_t(1) << 31) || W > (1 << 30) || H > (1 << 30))
    throw std::invalid_argument("image: maps of 2^31 pixels or more are not supported");
}

}  // namespace

// Copies nc consecutive H x W maps into the interiors of consecutive padded
// maps, zeroing only their borders.
template <typename T>
void pad_maps(const T* m, int64_t nc, int64_t H, int64_t W, T* mp) {
  const int64_t Wp = W + kPadBefore + kPadAfter, P = (H + kPadBefore + kPadAfter) * Wp;
  for (int64_t k = 0; k < nc; ++k, m += H * W, mp += P) {
    std::fill(mp, mp + kPadBefore * Wp + kPadBefore, T(0));
    for (int64_t y = 0; y < H; ++y) {
      T* row = mp + (y + kPadBefore) * Wp + kPadBefore;
      std::copy(m + y * W, m + (y + 1) * W, row);
      std::fill(row + W, row + W + kPadAfter + kPadBefore, T(0));  // this row's right border and the next one's left
    }
    std::fill(mp + (H + kPadBefore) * Wp + kPadBefore, mp + P, T(0));
  }
}

// Forward over output rows [r0, r1) of batch element b for channels [c0, c0 + nc), whose
// padded maps are at `padded`; returns the count of non-finite coordinates met.
template <typename T>
int64_t sample_rows(const View<T>& coords, View<T>& out, const T* padded, int64_t b, int64_t c0, int64_t nc,
                    int64_t r0, int64_t r1, int64_t C, int64_t H, int64_t W, std::vector<int32_t>& pidx,
                    std::vector<T>& ax, std::vector<T>& ay) {
  const int64_t Ho = coords.dim(1), Wo = coords.dim(2), Q = Ho * Wo;
  const int64_t Wp = W + kPadBefore + kPadAfter, P = (H + kPadBefore + kPadAfter) * Wp;
  int64_t bad = 0;
  for (int64_t r = r0; r < r1; ++r) {
    const int64_t q0 = r * Wo;
    bad += padded_taps(coords.data + 2 * (b * Q + q0), Wo, int32_t(W), int32_t(H), pidx.data(), ax.data(), ay.data());
    for (int64_t k = 0; k < nc; ++k)
      padded_blend(padded + k * P, int32_t(Wp), pidx.data(), ax.data(), ay.data(), Wo,
                   out.data + (b * C + c0 + k) * Q + q0);
  }
  return bad;
}

// Parallel over the batch, each thread with its own scratch maps; with fewer
// batch elements than threads, over the rows of each element instead.
template <typename T>
int64_t bilinear_forward(py::array image_a, py::array coords_a, py::array out_a, int threads) {
  auto image = view<T>(image_a, "image", 4);
  auto coords = view<T>(coords_a, "coords", 4);
  auto out = view<T>(out_a, "out", 4, true);
  const int64_t B = image.dim(0), C = image.dim(1), H = image.dim(2), W = image.dim(3);
  const int64_t Ho = coords.dim(1), Wo = coords.dim(2);
  expect_shape(coords, "coords", {B, Ho, Wo, 2});
  expect_shape(out, "out", {B, C, Ho, Wo});
  check_map_size(H + kPadBefore + kPadAfter, W + kPadBefore + kPadAfter);
  const int64_t P = (H + kPadBefore + kPadAfter) * (W + kPadBefore + kPadAfter);
  const int64_t group = std::clamp<int64_t>((int64_t(1) << 20) / P, 1, C);  // channels per pass
  std::vector<int64_t> nonfinite(std::max(1, threads), 0);
  py::gil_scoped_release release;
  if (B >= threads) {
    parallel_for(B, 1, threads, [&](int64_t begin, int64_t end, int thread) {
      std::vector<int32_t> pidx(Wo);
      std::vector<T> ax(Wo), ay(Wo), padded(group * P);
      int64_t bad = 0;  // summed locally: a shared counter per row would bounce between cores
      for (int64_t b = begin; b < end; ++b)
        for (int64_t c0 = 0; c0 < C; c0 += group) {
          const int64_t nc = std::min(group, C - c0);
          pad_maps(image.data + (b * C + c0) * H * W, nc, H, W, padded.data());
          const int64_t n = sample_rows(coords, out, padded.data(), b, c0, nc, 0, Ho, C, H, W, pidx, ax, ay);
          if (c0 == 0) bad += n;
        }
      nonfinite[thread] += bad;
    });
  } else {
    std::vector<T> padded(group * P);
    for (int64_t b = 0; b < B; ++b)
      for (int64_t c0 = 0; c0 < C; c0 += group) {
        const int64_t nc = std::min(group, C - c0);
        pad_maps(image.data + (b * C + c0) * H * W, nc, H, W, padded.data());
        const int64_t grain = std::max<int64_t>(1, (Ho + 2 * threads - 1) / (2 * threads));
        parallel_for(Ho, grain, threads, [&](int64_t r0, int64_t r1, int thread) {
          std::vector<int32_t> pidx(Wo);
          std::vector<T> ax(Wo), ay(Wo);
          const int64_t n = sample_rows(coords, out, padded.data(), b, c0, nc, r0, r1, C, H, W, pidx, ax, ay);
          if (c0 == 0) nonfinite[thread] += n;
        });
      }
  }
  int64_t total = 0;
  for (auto n : nonfinite) total += n;
  return total;
}

// The backward's inputs and outputs, shared by its two parallel strategies.
template <typename T>
struct BackwardArgs {
  View<T> coords, gout, gimg, gcrd;
  int64_t C, H, W, Ho, Wo;
  bool need_image, need_coords;
  bool direct() const { return C == 1; }  // one channel: the coordinate gradient is written interleaved directly
};

// Output rows [r0, r1) of batch element b, channels [c0, c0 + nc): the coordinate gradient
// (into gcrd, or added to gx / gy, Q long, with several channels) and the map gradient
// scattered into the padded maps at `padded_grad`.
template <typename T>
void backward_rows(const BackwardArgs<T>& a, const T* padded_image, T* padded_grad, int64_t b, int64_t c0,
                   int64_t nc, int64_t r0, int64_t r1, T* gx, T* gy, std::vector<int32_t>& pidx, std::vector<T>& ax,
                   std::vector<T>& ay) {
  const int64_t Wo = a.Wo, Q = a.Ho * a.Wo, Wp = a.W + kPadBefore + kPadAfter;
  const int64_t P = (a.H + kPadBefore + kPadAfter) * Wp;
  for (int64_t r = r0; r < r1; ++r) {
    const int64_t q0 = r * Wo;
    padded_taps(a.coords.data + 2 * (b * Q + q0), Wo, int32_t(a.W), int32_t(a.H), pidx.data(), ax.data(), ay.data());
    for (int64_t k = 0; k < nc; ++k) {
      const T* g = a.gout.data + (b * a.C + c0 + k) * Q + q0;
      if (a.need_coords && a.direct())
        padded_coord_grad_xy(padded_image, int32_t(Wp), pidx.data(), ax.data(), ay.data(), g, Wo,
                             a.gcrd.data + 2 * (b * Q + q0));
      else if (a.need_coords)
        padded_coord_grad(padded_image + k * P, int32_t(Wp), pidx.data(), ax.data(), ay.data(), g, Wo, gx + q0,
                          gy + q0);
      if (a.need_image) padded_scatter(padded_grad + k * P, int32_t(Wp), pidx.data(), ax.data(), ay.data(), g, Wo);
    }
  }
}

// Rows [y0, y1) of the interior of the padded maps `parts` (summed) -> grad_image[b, c].
template <typename T>
void unpad_sum(const std::vector<const T*>& parts, int64_t H, int64_t W, int64_t y0, int64_t y1, T* dst) {
  const int64_t Wp = W + kPadBefore + kPadAfter;
  for (int64_t y = y0; y < y1; ++y) {
    const int64_t off = (y + kPadBefore) * Wp + kPadBefore;
    std::copy(parts[0] + off, parts[0] + off + W, dst + y * W);
    for (size_t t = 1; t < parts.size(); ++t)
      for (int64_t x = 0; x < W; ++x) dst[y * W + x] += parts[t][off + x];
  }
}

template <typename T>
void interleave(const T* gx, const T* gy, int64_t n, T* gxy) {
  for (int64_t q = 0; q < n; ++q) {
    gxy[2 * q] = gx[q];
    gxy[2 * q + 1] = gy[q];
  }
}

// grad_image and grad_coords are overwritten. The map gradient is scattered
// into zero-bordered scratch maps (kPadBefore) whose interior is then copied
// out; channels go in groups so the scratch stays a few MB. Parallel over the
// batch (one element's scatter never races with another's); with fewer batch
// elements than threads, over each element's rows, every thread scattering
// into its own scratch, summed at the end.
template <typename T>
void bilinear_backward(py::array image_a, py::array coords_a, py::array grad_out_a,
                       std::optional<py::array> grad_image_a, std::optional<py::array> grad_coords_a, int threads) {
  auto image = view<T>(image_a, "image", 4);
  const bool need_image = grad_image_a.has_value(), need_coords = grad_coords_a.has_value();
  BackwardArgs<T> a{view<T>(coords_a, "coords", 4),
                    view<T>(grad_out_a, "grad_out", 4),
                    need_image ? view<T>(*grad_image_a, "grad_image", 4, true) : View<T>(),
                    need_coords ? view<T>(*grad_coords_a, "grad_coords", 4, true) : View<T>(),
                    image.dim(1),
                    image.dim(2),
                    image.dim(3),
                    0,
                    0,
                    need_image,
                    need_coords};
  const int64_t B = image.dim(0), C = a.C, H = a.H, W = a.W;
  a.Ho = a.coords.dim(1);
  a.Wo = a.coords.dim(2);
  const int64_t Ho = a.Ho, Wo = a.Wo;
  expect_shape(a.coords, "coords", {B, Ho, Wo, 2});
  expect_shape(a.gout, "grad_out", {B, C, Ho, Wo});
  if (need_image) expect_shape(a.gimg, "grad_image", {B, C, H, W});
  if (need_coords) expect_shape(a.gcrd, "grad_coords", {B, Ho, Wo, 2});
  check_map_size(H + kPadBefore + kPadAfter, W + kPadBefore + kPadAfter);
  if (!need_image && !need_coords) return;
  const int64_t Q = Ho * Wo, P = (H + kPadBefore + kPadAfter) * (W + kPadBefore + kPadAfter);
  const int64_t group = std::clamp<int64_t>((int64_t(1) << 20) / P, 1, C);  // channels per pass
  const bool sums = need_coords && !a.direct();                               // gx / gy over channels
  auto pad_group = [&](int64_t b, int64_t c0, int64_t nc, T* padded_image) {
    if (need_coords) pad_maps(image.data + (b * C + c0) * H * W, nc, H, W, padded_image);
  };
  py::gil_scoped_release release;
  if (B >= threads) {
    parallel_for(B, 1, threads, [&](int64_t begin, int64_t end, int) {
      std::vector<int32_t> pidx(Wo);
      std::vector<T> ax(Wo), ay(Wo), gx(sums ? Q : 0), gy(sums ? Q : 0);
      std::vector<T> padded_image(need_coords ? group * P : 0), padded_grad(need_image ? group * P : 0);
      for (int64_t b = begin; b < end; ++b) {
        std::fill(gx.begin(), gx.end(), T(0));
        std::fill(gy.begin(), gy.end(), T(0));
        for (int64_t c0 = 0; c0 < C; c0 += group) {
          const int64_t nc = std::min(group, C - c0);
          pad_group(b, c0, nc, padded_image.data());
          std::fill(padded_grad.begin(), padded_grad.end(), T(0));
          backward_rows(a, padded_image.data(), padded_grad.data(), b, c0, nc, 0, Ho, gx.data(), gy.data(), pidx,
                        ax, ay);
          for (int64_t k = 0; need_image && k < nc; ++k)
            unpad_sum<T>({padded_grad.data() + k * P}, H, W, 0, H, a.gimg.data + (b * C + c0 + k) * H * W);
        }
        if (sums) interleave(gx.data(), gy.data(), Q, a.gcrd.data + 2 * b * Q);
      }
    });
    return;
  }
  std::vector<T> gx(sums ? Q : 0), gy(sums ? Q : 0), padded_image(need_coords ? group * P : 0);
  std::vector<std::vector<T>> padded_grads(threads, std::vector<T>(need_image ? group * P : 0));
  const int64_t grain = std::max<int64_t>(1, (Ho + 2 * threads - 1) / (2 * threads));
  for (int64_t b = 0; b < B; ++b) {
    std::fill(gx.begin(), gx.end(), T(0));
    std::fill(gy.begin(), gy.end(), T(0));
    for (int64_t c0 = 0; c0 < C; c0 += group) {
      const int64_t nc = std::min(group, C - c0);
      pad_group(b, c0, nc, padded_image.data());
      for (auto& g : padded_grads) std::fill(g.begin(), g.end(), T(0));
      parallel_for(Ho, grain, threads, [&](int64_t r0, int64_t r1, int thread) {
        std::vector<int32_t> pidx(Wo);
        std::vector<T> ax(Wo), ay(Wo);
        backward_rows(a, padded_image.data(), padded_grads[thread].data(), b, c0, nc, r0, r1, gx.data(), gy.data(),
                      pidx, ax, ay);
      });
      if (!need_image) continue;
      for (int64_t k = 0; k < nc; ++k) {
        std::vector<const T*> parts;
        for (auto& g : padded_grads) parts.push_back(g.data() + k * P);
        T* dst = a.gimg.data + (b * C + c0 + k) * H * W;
        parallel_for(H, std::max<int64_t>(1, (H + threads - 1) / threads), threads,
                     [&](int64_t y0, int64_t y1, int) { unpad_sum(parts, H, W, y0, y1, dst); });
      }
    }
    if (sums) interleave(gx.data(), gy.data(), Q, a.gcrd.data + 2 * b * Q);
  }
}

template int64_t bilinear_forward<float>(py::array, py::array, py::array, int);
template int64_t bilinear_forward<double>(py::array, py::array, py::array, int);
template void bilinear_backward<float>(py::array, py::array, py::array, std::optional<py::array>,
                                       std::optional<py::array>, int);
template void bilinear_backward<double>(py::array, py::array, py::array, std::optional<py::array>,
                                        std::optional<py::array>, int);

}  // namespace cir
