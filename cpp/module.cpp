// pybind11 module cir._native: raw-buffer kernels, dispatched on dtype.
// The torch.autograd.Functions that use them live in python/cir/ops.
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <string>

#include "kernels.h"

namespace py = pybind11;
using namespace cir;

namespace {

// Picks the float or double instantiation from the dtype of `key`.
template <typename F32, typename F64>
auto by_dtype(const py::array& key, const char* name, F32&& f32, F64&& f64) {
  if (key.dtype().is(py::dtype::of<float>())) return f32();
  if (key.dtype().is(py::dtype::of<double>())) return f64();
  throw std::invalid_argument(std::string(name) + ": expected float32 or float64, got " +
                              std::string(py::str(key.dtype())));
}

BdpnpOptions options(int iters, double lm, double ep, double depth_ep, double min_depth, bool dav, bool use_r2i,
                     bool use_i2r, int threads) {
  BdpnpOptions o;
  o.iters = iters;
  o.lm = lm;
  o.ep = ep;
  o.depth_ep = depth_ep;
  o.min_depth = min_depth;
  o.depth_as_variable = dav;
  o.use_r2i = use_r2i;
  o.use_i2r = use_i2r;
  o.threads = threads;
  return o;
}

}  // namespace

PYBIND11_MODULE(_native, m) {
  m.doc() = "cir native kernels (C++/Eigen): bilinear sampling, correlation lookup, BD-PnP";
  py::register_exception_translator([](std::exception_ptr p) {
    try {
      if (p) std::rethrow_exception(p);
    } catch (const std::invalid_argument& e) {
      PyErr_SetString(PyExc_ValueError, e.what());
    }
  });

  m.def("bilinear_forward", [](py::array image, py::array coords, py::array out, int threads) {
    return by_dtype(image, "image", [&] { return bilinear_forward<float>(image, coords, out, threads); },
                    [&] { return bilinear_forward<double>(image, coords, out, threads); });
  });
  m.def("bilinear_backward", [](py::array image, py::array coords, py::array gout, py::array gimg, py::array gcrd,
                                bool need_image, bool need_coords, int threads) {
    by_dtype(image, "image",
             [&] { bilinear_backward<float>(image, coords, gout, gimg, gcrd, need_image, need_coords, threads); },
             [&] { bilinear_backward<double>(image, coords, gout, gimg, gcrd, need_image, need_coords, threads); });
  });
  m.def("corr_lookup_forward", [](py::list levels, py::array coords, py::array out, int radius, int threads) {
    by_dtype(coords, "coords", [&] { corr_lookup_forward<float>(levels, coords, out, radius, threads); },
             [&] { corr_lookup_forward<double>(levels, coords, out, radius, threads); });
  });
  m.def("corr_lookup_backward", [](py::list glevels, py::array coords, py::array gout, int radius, int threads) {
    by_dtype(coords, "coords", [&] { corr_lookup_backward<float>(glevels, coords, gout, radius, threads); },
             [&] { corr_lookup_backward<double>(glevels, coords, gout, radius, threads); });
  });
  m.def("corr_otf_forward", [](py::array f1, py::list f2, py::array coords, py::array out, int radius, double scale,
                               int threads) {
    by_dtype(coords, "coords", [&] { corr_otf_forward<float>(f1, f2, coords, out, radius, scale, threads); },
             [&] { corr_otf_forward<double>(f1, f2, coords, out, radius, scale, threads); });
  });
  m.def("corr_otf_backward", [](py::array f1, py::list f2, py::array coords, py::array gout, py::array gf1,
                                py::list gf2, int radius, double scale, int threads) {
    by_dtype(coords, "coords",
             [&] { corr_otf_backward<float>(f1, f2, coords, gout, gf1, gf2, radius, scale, threads); },
             [&] { corr_otf_backward<double>(f1, f2, coords, gout, gf1, gf2, radius, scale, threads); });
  });
  m.def("bdpnp_forward", [](py::list inputs, py::array G, py::array states, py::array systems, py::array steps,
                            py::array ok, int iters, double lm, double ep, double depth_ep, double min_depth, bool dav,
                            bool use_r2i, bool use_i2r, int threads) {
    const BdpnpOptions o = options(iters, lm, ep, depth_ep, min_depth, dav, use_r2i, use_i2r, threads);
    by_dtype(G, "G", [&] { bdpnp_forward<float>(inputs, G, states, systems, steps, ok, o); },
             [&] { bdpnp_forward<double>(inputs, G, states, systems, steps, ok, o); });
  });
  m.def("bdpnp_backward", [](py::list inputs, py::array states, py::array systems, py::array steps, py::array ok,
                             py::array gG, py::array gG0, py::array gtr, py::array gwr, py::array gti, py::array gwi,
                             py::array gdamp, int iters, double lm, double ep, double depth_ep, double min_depth, bool dav,
                             bool use_r2i, bool use_i2r, int threads) {
    const BdpnpOptions o = options(iters, lm, ep, depth_ep, min_depth, dav, use_r2i, use_i2r, threads);
    by_dtype(gG, "grad_G",
             [&] { bdpnp_backward<float>(inputs, states, systems, steps, ok, gG, gG0, gtr, gwr, gti, gwi, gdamp, o); },
             [&] { bdpnp_backward<double>(inputs, states, systems, steps, ok, gG, gG0, gtr, gwr, gti, gwi, gdamp, o); });
  });
}
