// Inner loops written as plain loops over contiguous arrays so that the
// compiler vectorises them. On x86-64 with GCC each also gets an AVX2/FMA
// clone chosen at load time (target_clones), so the wheel stays portable
// (no -march=native) while recent CPUs run the wide version.
#pragma once

#include <cstdint>

// Function attribute for hot loops: an AVX2/FMA clone beside the baseline one.
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define CIR_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define CIR_CLONES
#endif

namespace cir {

// out[k] = scale * <a, level[offsets[k] : offsets[k] + C]> for k < count.
void patch_dots(const float* a, const float* level, const int64_t* offsets, int count, int64_t C, double scale,
                double* out);
void patch_dots(const double* a, const double* level, const int64_t* offsets, int count, int64_t C, double scale,
                double* out);

// Adjoint of patch_dots (scale folded into gv): ga += sum_k gv[k] m_k; gm_k += gv[k] a.
void patch_dots_adjoint(const float* a, float* ga, const float* level, float* glevel, const int64_t* offsets,
                        const float* gv, int count, int64_t C);
void patch_dots_adjoint(const double* a, double* ga, const double* level, double* glevel, const int64_t* offsets,
                        const double* gv, int count, int64_t C);

// Normal equations of a block of n residual rows stored by column:
// J[i * stride + k] (i < 6), Jw = weight * J, rw = weight * residual.
// H (row-major 6x6, upper triangle) += Jw J^T, g += J rw.
void accumulate_normal_equations(const double* J, const double* Jw, const double* rw, int n, int stride, double* H,
                                 double* g);

// Bilinear corners of n interleaved (x, y) coordinates on a W x H map, in
// blocks of n: idx (clamped to the map), w (0 for corners outside), inside
// (1 or 0), and the fractional offsets fx, fy. Non-finite coordinates sample
// nothing; the return value counts them. Needs W * H < 2^31. For float,
// inside and fx/fy may be null (not stored; the forward needs idx and w only).
int64_t bilinear_taps(const float* coords, int64_t n, int32_t W, int32_t H, int32_t* idx, float* w, float* inside,
                      float* fx, float* fy);
int64_t bilinear_taps(const double* coords, int64_t n, int32_t W, int32_t H, int32_t* idx, double* w,
                      double* inside, double* fx, double* fy);

// out[q] = sum_k w[k n + q] * m[idx[k n + q]] over the four bilinear corners k.
void blend_row(const float* m, const int32_t* idx, const float* w, int64_t n, float* out);
void blend_row(const double* m, const int32_t* idx, const double* w, int64_t n, double* out);

// Coordinate gradient of blend_row: gx[q] += g[q] d out[q] / dx, gy likewise.
// inside[k n + q] is 1 where corner k lies in the map, else 0 (its value counts as 0).
void blend_row_coord_grad(const float* m, const int32_t* idx, const float* inside, const float* fx, const float* fy,
                          const float* g, int64_t n, float* gx, float* gy);
void blend_row_coord_grad(const double* m, const int32_t* idx, const double* inside, const double* fx, const double* fy,
                          const double* g, int64_t n, double* gx, double* gy);

// The same for one channel, written (not added) interleaved: gxy[2q] = gx, gxy[2q+1] = gy.
void blend_row_coord_grad_xy(const float* m, const int32_t* idx, const float* inside, const float* fx,
                             const float* fy, const float* g, int64_t n, float* gxy);
void blend_row_coord_grad_xy(const double* m, const int32_t* idx, const double* inside, const double* fx,
                             const double* fy, const double* g, int64_t n, double* gxy);

// Adjoint of blend_row for the map: gm[idx[k n + q]] += w[k n + q] * g[q].
void scatter_row(float* gm, const int32_t* idx, const float* w, const float* g, int64_t n);
void scatter_row(double* gm, const int32_t* idx, const double* w, const double* g, int64_t n);

}  // namespace cir
