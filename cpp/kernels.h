// Declarations of the native kernels bound in module.cpp. Each works on
// C-contiguous numpy buffers (float32 or float64) and takes a thread count.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <optional>

namespace cir {
namespace py = pybind11;

// Returns the number of non-finite coordinates (their samples read 0).
template <typename T>
int64_t bilinear_forward(py::array image, py::array coords, py::array out, int threads);
// grad_image / grad_coords: given (and overwritten) when that gradient is wanted.
template <typename T>
void bilinear_backward(py::array image, py::array coords, py::array grad_out, std::optional<py::array> grad_image,
                       std::optional<py::array> grad_coords, int threads);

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

// BD-PnP options; which directions are used follows from the inputs given.
struct BdpnpOptions {
  int iters = 10;
  double lm = 1e-4;
  double ep = 1e-4;
  double depth_ep = 1e-4;  // constant damping of the crop-depth unknowns (depth_as_variable)
  double min_depth = 0.05;
  bool depth_as_variable = false;
  int threads = 1;
};

// BD-PnP inputs by name. A direction is used when its targets are given; it
// then needs its weights and source inverse depth too.
struct BdpnpInputs {
  py::array G0, Gr, K;                                 // (B,4,4), (B,N,4,4), (B,3,3)
  std::optional<py::array> invd_r, tgt_r2i, w_r2i;     // (B,N,H,W), (B,N,H,W,3) x2: render -> image
  std::optional<py::array> invd_i, tgt_i2r, w_i2r;     // (B,H,W), (B,N,H,W,3) x2: image -> render
  std::optional<py::array> depth_damping;              // (B,H,W), with depth_as_variable
};

// What the forward returns and the backward replays: G (B,4,4), the poses
// before each step (B,iters+1,4,4), the damped systems (B,iters,6,6), the steps
// (B,iters,6) and whether each step's system was solvable (B,iters) bool.
struct BdpnpTrace {
  py::array G, states, systems, steps, ok;
};

// Gradients of a scalar loss w.r.t. the differentiable inputs (None where not given).
struct BdpnpGrads {
  py::array G0;
  std::optional<py::array> tgt_r2i, w_r2i, tgt_i2r, w_i2r, depth_damping;
};

// T is the dtype of every array (float or double).
template <typename T>
BdpnpTrace bdpnp_forward(const BdpnpInputs& in, const BdpnpOptions& opt);
template <typename T>
BdpnpGrads bdpnp_backward(const BdpnpInputs& in, const BdpnpOptions& opt, const BdpnpTrace& trace,
                          py::array grad_G);

}  // namespace cir
