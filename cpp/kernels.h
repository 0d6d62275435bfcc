// Declarations of the native kernels bound in module.cpp. Each works on
// C-contiguous numpy buffers (float32 or float64) and takes a thread count.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

namespace cir {
namespace py = pybind11;

// Returns the number of non-finite coordinates (their samples read 0).
template <typename T>
int64_t bilinear_forward(py::array image, py::array coords, py::array out, int threads);
template <typename T>
void bilinear_backward(py::array image, py::array coords, py::array grad_out, py::array grad_image,
                       py::array grad_coords, bool need_image, bool need_coords, int threads);

template <typename T>
void corr_lookup_forward(py::list levels, py::array coords, py::array out, int radius, int threads);
template <typename T>
void corr_lookup_backward(py::list grad_levels, py::array coords, py::array grad_out, int radius, int threads);
template <typename T>
void corr_otf_forward(py::array f1, py::list f2_levels, py::array coords, py::array out, int radius, double scale,
                      int threads);
template <typename T>
void corr_otf_backward(py::array f1, py::list f2_levels, py::array coords, py::array grad_out, py::array grad_f1,
                       py::list grad_f2_levels, int radius, double scale, int threads);

struct BdpnpOptions {
  int iters = 10;
  double lm = 1e-4;
  double ep = 1e-4;
  double depth_ep = 1e-4;  // constant damping of the crop-depth unknowns (depth_as_variable)
  double min_depth = 0.05;
  bool depth_as_variable = false;
  bool use_r2i = true;
  bool use_i2r = true;
  int threads = 1;
};

// Inputs, in order: G0, Gr, K, invd_r, tgt_r2i, w_r2i, invd_i, tgt_i2r, w_i2r, depth_damping (may be empty).
// Writes G (B,4,4), states (B,iters+1,4,4), damped systems (B,iters,6,6),
// steps (B,iters,6) and ok flags (B,iters).
template <typename T>
void bdpnp_forward(py::list inputs, py::array G, py::array states, py::array systems, py::array steps, py::array ok,
                   const BdpnpOptions& opt);
// Gradients w.r.t. G0 (B,4,4), the four target/weight tensors and the depth damping.
template <typename T>
void bdpnp_backward(py::list inputs, py::array states, py::array systems, py::array steps, py::array ok,
                    py::array grad_G, py::array grad_G0, py::array grad_tgt_r2i, py::array grad_w_r2i,
                    py::array grad_tgt_i2r, py::array grad_w_i2r, py::array grad_depth_damping,
                    const BdpnpOptions& opt);

}  // namespace cir
