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

// Bilinear sampling works on maps padded by 2 pixels on the top and left and 3 on
// the bottom and right (row stride Wp = W + 5), zeros in the border. Every
// coordinate clamped to [-2, W + 1] x [-2, H + 1] then has its four corners
// inside the padded map: no masks, no clamped indices, no branches.
constexpr int32_t kPadBefore = 2, kPadAfter = 3;

// pidx[q]: padded index of corner (floor x, floor y); ax, ay: fractional
// offsets. Non-finite coordinates sample nothing; the return value counts them.
int64_t padded_taps(const float* coords, int64_t n, int32_t W, int32_t H, int32_t* pidx, float* ax, float* ay);
int64_t padded_taps(const double* coords, int64_t n, int32_t W, int32_t H, int32_t* pidx, double* ax, double* ay);

// out[q]: the bilinear sample of the padded map mp at the taps.
void padded_blend(const float* mp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay, int64_t n,
                  float* out);
void padded_blend(const double* mp, int32_t Wp, const int32_t* pidx, const double* ax, const double* ay, int64_t n,
                  double* out);

// Coordinate gradient of one channel from its padded map mp: gx[q] += g[q] d out[q] / dx, gy likewise.
void padded_coord_grad(const float* mp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay,
                       const float* g, int64_t n, float* gx, float* gy);
void padded_coord_grad(const double* mp, int32_t Wp, const int32_t* pidx, const double* ax, const double* ay,
                       const double* g, int64_t n, double* gx, double* gy);

// The same for one channel, written (not added) interleaved: gxy[2q] = d/dx, gxy[2q+1] = d/dy.
void padded_coord_grad_xy(const float* mp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay,
                          const float* g, int64_t n, float* gxy);
void padded_coord_grad_xy(const double* mp, int32_t Wp, const int32_t* pidx, const double* ax, const double* ay,
                          const double* g, int64_t n, double* gxy);

// Map gradient into the padded map gp: each corner += its bilinear weight * g[q].
void padded_scatter(float* gp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay, const float* g,
                    int64_t n);
void padded_scatter(double* gp, int32_t Wp, const int32_t* pidx, const double* ax, const double* ay,
                    const double* g, int64_t n);

}  // namespace cir
