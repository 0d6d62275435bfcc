// Correlation-pyramid lookup (RAFT / CIR semantics).
//
// For each source pixel p and level l, the window of (2r+1)^2 taps centred on
// coords(p) / 2^l is sampled bilinearly. All taps of one window share the same
// fractional offsets, so one (2r+2)^2 patch of the level is read once and
// combined with four fixed weights. Output channel of tap (ox, oy) inside
// level l is l (2r+1)^2 + (ox + r)(2r+1) + (oy + r): the x offset is outer. The forward
// kernels write channels-last, (B, H1, W1, channels): one source pixel's taps are contiguous,
// which is what the next (channels-last) convolution reads.
#include "kernels.h"

#include <algorithm>

#include "bilinear.h"
#include "buffer.h"
#include "parallel.h"
#include "simd.h"

namespace cir {

namespace {

constexpr int kMaxRadius = 16;
constexpr int kMaxPatch = (2 * kMaxRadius + 2) * (2 * kMaxRadius + 2);

void check_radius(int radius) {
  if (radius < 0 || radius > kMaxRadius)
    throw std::invalid_argument("radius must be in [0, " + std::to_string(kMaxRadius) + "], got " +
                                std::to_string(radius));
}

// scale * <a, level[offsets[k] : offsets[k] + C]> for k < count.
template <typename T>
CIR_CLONES void patch_dots(const T* a, const T* level, const int64_t* offsets, int count, int64_t C, double scale,
                           double* out) {
  for (int k = 0; k < count; ++k) {
    const T* m = level + offsets[k];
    T acc = 0;
#pragma omp simd reduction(+ : acc)
    for (int64_t c = 0; c < C; ++c) acc += a[c] * m[c];
    out[k] = scale * double(acc);
  }
}

// Adjoint of patch_dots (scale folded into gv): ga += sum_k gv[k] m_k; gm_k += gv[k] a.
template <typename T>
CIR_CLONES void patch_dots_adjoint(const T* a, T* ga, const T* level, T* glevel, const int64_t* offsets, const T* gv,
                                   int count, int64_t C) {
  for (int k = 0; k < count; ++k) {
    const T* m = level + offsets[k];
    T* gm = glevel + offsets[k];
    const T g = gv[k];
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) {
      ga[c] += g * m[c];
      gm[c] += g * a[c];
    }
  }
}

// The weights of the corners (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1) of s:
// w[0], w[stride], w[2 stride], w[3 stride].
inline void bilinear_weights(const Bilinear& s, double* w, int64_t stride) {
  w[0] = (1 - s.fx) * (1 - s.fy);
  w[stride] = s.fx * (1 - s.fy);
  w[2 * stride] = (1 - s.fx) * s.fy;
  w[3 * stride] = s.fx * s.fy;
}

// Combines a (K+1)x(K+1) patch (row-major, rows = y) into K*K taps, x outer.
template <typename T>
inline void taps_from_patch(const double* patch, int K, const Bilinear& s, T* out, int64_t stride) {
  const int P = K + 1;
  double w[4];
  bilinear_weights(s, w, 1);
  const double w00 = w[0], w01 = w[1], w10 = w[2], w11 = w[3];
  for (int ix = 0; ix < K; ++ix)
    for (int iy = 0; iy < K; ++iy) {
      const double* q = patch + iy * P + ix;
      out[(ix * K + iy) * stride] = static_cast<T>(w00 * q[0] + w01 * q[1] + w10 * q[P] + w11 * q[P + 1]);
    }
}

constexpr int64_t kOutBlock = 16;  // source pixels whose windows are combined together (16 floats: one cache line)

// taps_from_patch for kOutBlock windows at once, vectorised across them: patches[cell * kOutBlock + q],
// weights[corner * kOutBlock + q], out[(ix * K + iy) * kOutBlock + q]. The same operations in the
// same order per window, so the same values to the bit (no contraction into FMAs in the wide clone).
template <typename T>
CIR_CLONES CIR_NO_CONTRACT void taps_from_patches(const double* patches, const double* weights, int K, T* out) {
  const int PS = K + 1;
  const double *w00 = weights, *w01 = weights + kOutBlock, *w10 = weights + 2 * kOutBlock,
               *w11 = weights + 3 * kOutBlock;
  for (int ix = 0; ix < K; ++ix)
    for (int iy = 0; iy < K; ++iy) {
      const double* q00 = patches + (iy * PS + ix) * kOutBlock;
      const double* q01 = q00 + kOutBlock;
      const double* q10 = q00 + PS * kOutBlock;
      const double* q11 = q10 + kOutBlock;
      T* o = out + (ix * K + iy) * kOutBlock;
      for (int64_t q = 0; q < kOutBlock; ++q)
        o[q] = static_cast<T>(w00[q] * q00[q] + w01[q] * q01[q] + w10[q] * q10[q] + w11[q] * q11[q]);
    }
}

// dst[q * C + c] = block[c * kOutBlock + q] for q < n: a block of taps (channel-major) to
// channels-last rows. A full block reads fixed-size columns, which the compiler unrolls.
template <typename T>
CIR_CLONES void transpose_block(const T* block, int64_t n, int64_t C, T* dst) {
  if (n == kOutBlock) {
    for (int64_t q = 0; q < kOutBlock; ++q)
      for (int64_t c = 0; c < C; ++c) dst[q * C + c] = block[c * kOutBlock + q];
  } else {
    for (int64_t q = 0; q < n; ++q)
      for (int64_t c = 0; c < C; ++c) dst[q * C + c] = block[c * kOutBlock + q];
  }
}

// Adjoint of taps_from_patch: accumulates tap gradients into patch gradients.
template <typename T>
inline void patch_grad_from_taps(const T* g, int64_t stride, int K, const Bilinear& s, double* gpatch) {
  const int P = K + 1;
  for (int i = 0; i < P * P; ++i) gpatch[i] = 0;
  double w[4];
  bilinear_weights(s, w, 1);
  const double w00 = w[0], w01 = w[1], w10 = w[2], w11 = w[3];
  for (int ix = 0; ix < K; ++ix)
    for (int iy = 0; iy < K; ++iy) {
      const double gv = g[(ix * K + iy) * stride];
      double* q = gpatch + iy * P + ix;
      q[0] += w00 * gv;
      q[1] += w01 * gv;
      q[P] += w10 * gv;
      q[P + 1] += w11 * gv;
    }
}

template <typename T>
std::vector<View<T>> level_views(const py::list& levels, const char* name, int ndim, bool writable = false) {
  std::vector<View<T>> out;
  for (size_t l = 0; l < levels.size(); ++l) {
    const std::string n = std::string(name) + "[" + std::to_string(l) + "]";
    out.push_back(view<T>(levels[l].cast<py::array>(), n.c_str(), ndim, writable));
  }
  if (out.empty()) throw std::invalid_argument(std::string(name) + ": need at least one level");
  return out;
}


// One window: the source pixel's level-l anchor. `far` when no tap touches the level.
struct Window {
  int64_t b, p;  // batch element and source pixel; i = b * P + p
  Bilinear s;
  int64_t H, W;  // level size
};

// Calls fn(i, l, window) for source pixels i in [begin, end) and every level.
template <typename T, typename LevelSize, typename Fn>
inline void for_each_window(const T* coords, int64_t begin, int64_t end, int64_t P, int L, int radius,
                            LevelSize&& level_size, Fn&& fn) {
  for (int64_t i = begin; i < end; ++i) {
    const double x = coords[2 * i], y = coords[2 * i + 1];
    for (int l = 0; l < L; ++l) {
      int64_t H, W;
      level_size(l, H, W);
      const double inv = 1.0 / double(int64_t(1) << l);
      fn(i, l, Window{i / P, i % P, Bilinear::at(x * inv, y * inv, W, H, radius), H, W});
    }
  }
}

// Calls fn(cell, offset) for the patch cells inside the level: cell indexes the
// (K+1)x(K+1) patch (rows = y), offset = y * W + x in the level.
// The patch is clipped to the level once, so the loops carry no per-cell tests.
template <typename Fn>
inline void for_each_patch_cell(const Window& w, int radius, Fn&& fn) {
  const int PS = 2 * radius + 2;
  const int64_t x_lo = w.s.x0 - radius, y_lo = w.s.y0 - radius;
  const int jx0 = int(std::max<int64_t>(0, -x_lo)), jx1 = int(std::min<int64_t>(PS, w.W - x_lo));
  const int jy0 = int(std::max<int64_t>(0, -y_lo)), jy1 = int(std::min<int64_t>(PS, w.H - y_lo));
  for (int jy = jy0; jy < jy1; ++jy) {
    const int64_t row = (y_lo + jy) * w.W + x_lo;
    for (int jx = jx0; jx < jx1; ++jx) fn(jy * PS + jx, row + jx);
  }
}

// Each source pixel reads its own row of the all-pairs volume, so no cache line is ever shared
// between pixels: without prefetching, the lookup waits on DRAM latency one patch row after
// another. Asks for the lines of source pixel i's window at level l (index H x W) ahead of use.
// Always inlined: GCC deems a function holding only prefetches free of side effects (IPA
// pure-const) and deletes its calls, so an out-of-line one never prefetches.
template <typename T>
CIR_ALWAYS_INLINE void prefetch_window(const T* level, int64_t H, int64_t W, double x, double y, int64_t i, int radius) {
  const Bilinear s = Bilinear::at(x, y, W, H, radius);
  if (s.far_outside) return;
  const int64_t PS = 2 * radius + 2;
  const int64_t x_lo = std::max<int64_t>(0, s.x0 - radius), x_hi = std::min<int64_t>(W - 1, s.x0 - radius + PS - 1);
  if (x_lo > x_hi) return;
  const T* m = level + i * H * W;
  for (int64_t jy = std::max<int64_t>(0, s.y0 - radius); jy < std::min<int64_t>(H, s.y0 - radius + PS); ++jy) {
    __builtin_prefetch(m + jy * W + x_lo);
    __builtin_prefetch(m + jy * W + x_hi);  // a row of the patch may straddle two lines
  }
}

}  // namespace

// levels[l]: (B*H1*W1, H_l, W_l) correlation volumes; coords (B, H1, W1, 2); out (B, H1, W1, L*K*K).
template <typename T>
void corr_lookup_forward(py::list levels_l, py::array coords_a, py::array out_a, int radius, int threads) {
  check_radius(radius);
  auto levels = level_views<T>(levels_l, "levels", 3);
  auto coords = view<T>(coords_a, "coords", 4);
  const int64_t B = coords.dim(0), H1 = coords.dim(1), W1 = coords.dim(2), P = H1 * W1;
  const int K = 2 * radius + 1, L = static_cast<int>(levels.size());
  expect_shape(coords, "coords", {B, H1, W1, 2});
  for (int l = 0; l < L; ++l) {
    const std::string n = "levels[" + std::to_string(l) + "]";
    expect_shape(levels[l], n.c_str(), {B * P, levels[l].dim(1), levels[l].dim(2)});
  }
  auto out = view<T>(out_a, "out", 4, true);
  expect_shape(out, "out", {B, H1, W1, int64_t(L) * K * K});
  py::gil_scoped_release release;
  const int64_t KK = int64_t(K) * K, LKK = int64_t(L) * KK;
  parallel_for(B * P, 256, threads, [&](int64_t begin, int64_t end, int) {
    const int PS = K + 1, PP = PS * PS;
    // A block of consecutive source pixels goes through each level together: their patches
    // side by side (cell-major), so the taps vectorise across the pixels; the block is then
    // transposed into out, where each pixel's taps are contiguous.
    std::vector<double> patches(size_t(PP) * kOutBlock), weights(4 * kOutBlock);
    std::vector<T> block(size_t(LKK) * kOutBlock);
    for (int64_t i0 = begin; i0 < end;) {
      const int64_t b = i0 / P, p0 = i0 % P;
      const int64_t i1 = std::min({end, i0 + kOutBlock, (b + 1) * P});  // one batch element per block
      for (int l = 0; l < L; ++l) {
        const int64_t H = levels[l].dim(1), W = levels[l].dim(2);
        const double inv = 1.0 / double(int64_t(1) << l);
        std::fill(patches.begin(), patches.end(), 0.0);
        std::fill(weights.begin(), weights.end(), 0.0);
        for (int64_t i = i0; i < i1; ++i) {
          const int64_t q = i - i0, ahead = i + kOutBlock;  // the same pixel of the next block
          if (ahead < end)
            prefetch_window(levels[l].data, H, W, coords.data[2 * ahead] * inv, coords.data[2 * ahead + 1] * inv, ahead,
                            radius);
          const Window w{b, i - b * P, Bilinear::at(coords.data[2 * i] * inv, coords.data[2 * i + 1] * inv, W, H, radius),
                         H, W};
          if (w.s.far_outside) continue;  // zero patch: zero taps
          bilinear_weights(w.s, weights.data() + q, kOutBlock);
          const T* m = levels[l].data + i * H * W;
          double* cells = patches.data() + q;
          const int64_t x_lo = w.s.x0 - radius, y_lo = w.s.y0 - radius;
          if (x_lo >= 0 && y_lo >= 0 && x_lo + PS <= W && y_lo + PS <= H) {  // the whole patch is inside
            for (int jy = 0; jy < PS; ++jy) {
              const T* row = m + (y_lo + jy) * W + x_lo;
              for (int jx = 0; jx < PS; ++jx) cells[(jy * PS + jx) * kOutBlock] = double(row[jx]);
            }
          } else {
            for_each_patch_cell(w, radius, [&](int cell, int64_t off) { cells[cell * kOutBlock] = double(m[off]); });
          }
        }
        taps_from_patches(patches.data(), weights.data(), K, block.data() + int64_t(l) * KK * kOutBlock);
      }
      transpose_block(block.data(), i1 - i0, LKK, out.data + i0 * LKK);
      i0 = i1;
    }
  });
}

// grad_levels[l]: (B*H1*W1, H_l, W_l), overwritten (zeros outside each window).
template <typename T>
void corr_lookup_backward(py::list grad_levels_l, py::array coords_a, py::array grad_out_a, int radius,
                          int threads) {
  check_radius(radius);
  auto glevels = level_views<T>(grad_levels_l, "grad_levels", 3, true);
  auto coords = view<T>(coords_a, "coords", 4);
  auto gout = view<T>(grad_out_a, "grad_out", 4);
  const int64_t B = coords.dim(0), H1 = coords.dim(1), W1 = coords.dim(2), P = H1 * W1;
  const int K = 2 * radius + 1, L = static_cast<int>(glevels.size());
  expect_shape(gout, "grad_out", {B, int64_t(L) * K * K, H1, W1});
  for (int l = 0; l < L; ++l) {
    const std::string n = "grad_levels[" + std::to_string(l) + "]";
    expect_shape(glevels[l], n.c_str(), {B * P, glevels[l].dim(1), glevels[l].dim(2)});
  }
  auto size = [&](int l, int64_t& H, int64_t& W) { H = glevels[l].dim(1), W = glevels[l].dim(2); };
  py::gil_scoped_release release;
  parallel_for(B * P, 256, threads, [&](int64_t begin, int64_t end, int) {
    double gpatch[kMaxPatch];
    for_each_window(coords.data, begin, end, P, L, radius, size, [&](int64_t i, int l, const Window& w) {
      T* gm = glevels[l].data + i * w.H * w.W;
      std::fill(gm, gm + w.H * w.W, T(0));
      if (w.s.far_outside) return;
      patch_grad_from_taps(gout.data + (w.b * L * K * K + int64_t(l) * K * K) * P + w.p, P, K, w.s, gpatch);
      for_each_patch_cell(w, radius, [&](int cell, int64_t off) { gm[off] += static_cast<T>(gpatch[cell]); });
    });
  });
}

// On-the-fly correlation: f1 (B, P, C) channels-last; f2 levels (B, H_l, W_l, C); out (B, H1, W1, L*K*K).
template <typename T>
void corr_otf_forward(py::array f1_a, py::list f2_l, py::array coords_a, py::array out_a, int radius, double scale,
                      int threads) {
  check_radius(radius);
  auto f1 = view<T>(f1_a, "fmap1", 3);
  auto f2 = level_views<T>(f2_l, "fmap2_levels", 4);
  auto coords = view<T>(coords_a, "coords", 4);
  const int64_t B = coords.dim(0), H1 = coords.dim(1), W1 = coords.dim(2), P = H1 * W1, C = f1.dim(2);
  const int K = 2 * radius + 1, L = static_cast<int>(f2.size());
  expect_shape(f1, "fmap1", {B, P, C});
  for (int l = 0; l < L; ++l) {
    const std::string n = "fmap2_levels[" + std::to_string(l) + "]";
    expect_shape(f2[l], n.c_str(), {B, f2[l].dim(1), f2[l].dim(2), C});
  }
  auto out = view<T>(out_a, "out", 4, true);
  expect_shape(out, "out", {B, H1, W1, int64_t(L) * K * K});
  auto size = [&](int l, int64_t& H, int64_t& W) { H = f2[l].dim(1), W = f2[l].dim(2); };
  py::gil_scoped_release release;
  parallel_for(B * P, 64, threads, [&](int64_t begin, int64_t end, int) {
    double patch[kMaxPatch], dots[kMaxPatch];
    int64_t offsets[kMaxPatch];
    int cells[kMaxPatch];
    const int PP = (K + 1) * (K + 1);
    for_each_window(coords.data, begin, end, P, L, radius, size, [&](int64_t i, int l, const Window& w) {
      T* o = out.data + (i * L + l) * K * K;  // channels-last: pixel i's taps of level l
      if (w.s.far_outside) {
        std::fill(o, o + K * K, T(0));
        return;
      }
      int count = 0;
      for_each_patch_cell(w, radius, [&](int cell, int64_t off) {
        cells[count] = cell;
        offsets[count++] = off * C;
      });
      patch_dots(f1.data + i * C, f2[l].data + w.b * w.H * w.W * C, offsets, count, C, scale, dots);
      std::fill(patch, patch + PP, 0.0);
      for (int k = 0; k < count; ++k) patch[cells[k]] = dots[k];
      taps_from_patch(patch, K, w.s, o, 1);
    });
  });
}

// Gradients of corr_otf_forward; grad_f1 and grad_f2 levels must be zero-filled.
// Parallel over the batch so that scatters into grad_f2 never race.
template <typename T>
void corr_otf_backward(py::array f1_a, py::list f2_l, py::array coords_a, py::array grad_out_a, py::array grad_f1_a,
                       py::list grad_f2_l, int radius, double scale, int threads) {
  check_radius(radius);
  auto f1 = view<T>(f1_a, "fmap1", 3);
  auto f2 = level_views<T>(f2_l, "fmap2_levels", 4);
  auto gf1 = view<T>(grad_f1_a, "grad_fmap1", 3, true);
  auto gf2 = level_views<T>(grad_f2_l, "grad_fmap2_levels", 4, true);
  auto coords = view<T>(coords_a, "coords", 4);
  auto gout = view<T>(grad_out_a, "grad_out", 4);
  const int64_t B = coords.dim(0), H1 = coords.dim(1), W1 = coords.dim(2), P = H1 * W1, C = f1.dim(2);
  const int K = 2 * radius + 1, L = static_cast<int>(f2.size());
  expect_shape(f1, "fmap1", {B, P, C});
  expect_shape(gf1, "grad_fmap1", {B, P, C});
  expect_shape(gout, "grad_out", {B, int64_t(L) * K * K, H1, W1});
  if (gf2.size() != f2.size()) throw std::invalid_argument("grad_fmap2_levels: wrong number of levels");
  for (int l = 0; l < L; ++l) {
    expect_shape(f2[l], "fmap2_levels", {B, f2[l].dim(1), f2[l].dim(2), C});
    expect_shape(gf2[l], "grad_fmap2_levels", {B, f2[l].dim(1), f2[l].dim(2), C});
  }
  auto size = [&](int l, int64_t& H, int64_t& W) { H = f2[l].dim(1), W = f2[l].dim(2); };
  py::gil_scoped_release release;
  parallel_for(B, 1, threads, [&](int64_t begin, int64_t end, int) {
    double gpatch[kMaxPatch];
    T gvals[kMaxPatch];
    int64_t offsets[kMaxPatch];
    for_each_window(coords.data, begin * P, end * P, P, L, radius, size, [&](int64_t i, int l, const Window& w) {
      if (w.s.far_outside) return;
      patch_grad_from_taps(gout.data + (w.b * L * K * K + int64_t(l) * K * K) * P + w.p, P, K, w.s, gpatch);
      int count = 0;
      for_each_patch_cell(w, radius, [&](int cell, int64_t off) {
        const double gv = scale * gpatch[cell];
        if (gv == 0) return;
        gvals[count] = static_cast<T>(gv);
        offsets[count++] = off * C;
      });
      const int64_t level_base = w.b * w.H * w.W * C;
      patch_dots_adjoint(f1.data + i * C, gf1.data + i * C, f2[l].data + level_base, gf2[l].data + level_base,
                         offsets, gvals, count, C);
    });
  });
}

template void corr_lookup_forward<float>(py::list, py::array, py::array, int, int);
template void corr_lookup_forward<double>(py::list, py::array, py::array, int, int);
template void corr_lookup_backward<float>(py::list, py::array, py::array, int, int);
template void corr_lookup_backward<double>(py::list, py::array, py::array, int, int);
template void corr_otf_forward<float>(py::array, py::list, py::array, py::array, int, double, int);
template void corr_otf_forward<double>(py::array, py::list, py::array, py::array, int, double, int);
template void corr_otf_backward<float>(py::array, py::list, py::array, py::array, py::array, py::list, int, double,
                                       int);
template void corr_otf_backward<double>(py::array, py::list, py::array, py::array, py::array, py::list, int, double,
                                        int);

}  // namespace cir
