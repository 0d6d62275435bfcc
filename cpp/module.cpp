// pybind11 module cir._native: raw-buffer kernels, dispatched on dtype.
// The torch.autograd.Functions that use them live in python/cir/ops.
//
// Every argument is passed by name: the kernels take keyword-only arguments,
// and BD-PnP's inputs, options, forward trace and gradients are bound structs
// with named fields, so a misspelt or reordered argument is an error rather
// than a wrong result.
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <optional>
#include <string>
#include <vector>

#include "buffer.h"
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

using OptArray = std::optional<py::array>;

// T(**fields) for a bound struct: each keyword is set through the field's
// property, so a misspelt name is an AttributeError; `required` must be given.
template <typename T>
void init_by_keyword(py::class_<T>& cls, std::vector<std::string> required) {
  cls.def(py::init([required](py::kwargs fields) {
    for (const auto& name : required)
      if (!fields.contains(name)) throw py::type_error(std::string(py::str(py::type::of<T>().attr("__name__"))) +
                                                       ": missing keyword " + name);
    py::object obj = py::cast(T());
    for (auto item : fields) py::setattr(obj, item.first, item.second);
    return obj.cast<T>();
  }));
}

// The fields BdpnpInputs and BdpnpGrads share: the differentiable inputs.
template <typename S>
py::class_<S>& differentiable_fields(py::class_<S>& cls) {
  return cls.def_readwrite("G0", &S::G0)
      .def_readwrite("tgt_r2i", &S::tgt_r2i)
      .def_readwrite("w_r2i", &S::w_r2i)
      .def_readwrite("tgt_i2r", &S::tgt_i2r)
      .def_readwrite("w_i2r", &S::w_i2r)
      .def_readwrite("depth_damping", &S::depth_damping);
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

  m.def("advise_huge_pages", &advise_huge_pages, py::arg("array"),
        "madvise(MADV_HUGEPAGE) on the 2 MiB-aligned interior of a writable array; returns the bytes advised");
  m.def(
      "bilinear_forward",
      [](py::array image, py::array coords, py::array out, int threads) {
        return by_dtype(image, "image", [&] { return bilinear_forward<float>(image, coords, out, threads); },
                        [&] { return bilinear_forward<double>(image, coords, out, threads); });
      },
      py::kw_only(), py::arg("image"), py::arg("coords"), py::arg("out"), py::arg("threads"));
  m.def(
      "bilinear_backward",
      [](py::array image, py::array coords, py::array grad_out, OptArray grad_image, OptArray grad_coords,
         int threads) {
        by_dtype(image, "image",
                 [&] { bilinear_backward<float>(image, coords, grad_out, grad_image, grad_coords, threads); },
                 [&] { bilinear_backward<double>(image, coords, grad_out, grad_image, grad_coords, threads); });
      },
      py::kw_only(), py::arg("image"), py::arg("coords"), py::arg("grad_out"), py::arg("grad_image") = py::none(),
      py::arg("grad_coords") = py::none(), py::arg("threads"));
  m.def(
      "corr_lookup_forward",
      [](py::list levels, py::array coords, py::array out, int radius, int threads) {
        by_dtype(coords, "coords", [&] { corr_lookup_forward<float>(levels, coords, out, radius, threads); },
                 [&] { corr_lookup_forward<double>(levels, coords, out, radius, threads); });
      },
      py::kw_only(), py::arg("levels"), py::arg("coords"), py::arg("out"), py::arg("radius"), py::arg("threads"));
  m.def(
      "corr_lookup_backward",
      [](py::list grad_levels, py::array coords, py::array grad_out, int radius, int threads) {
        by_dtype(coords, "coords", [&] { corr_lookup_backward<float>(grad_levels, coords, grad_out, radius, threads); },
                 [&] { corr_lookup_backward<double>(grad_levels, coords, grad_out, radius, threads); });
      },
      py::kw_only(), py::arg("grad_levels"), py::arg("coords"), py::arg("grad_out"), py::arg("radius"),
      py::arg("threads"));
  m.def(
      "corr_otf_forward",
      [](py::array fmap1, py::list fmap2_levels, py::array coords, py::array out, int radius, double scale,
         int threads) {
        by_dtype(coords, "coords",
                 [&] { corr_otf_forward<float>(fmap1, fmap2_levels, coords, out, radius, scale, threads); },
                 [&] { corr_otf_forward<double>(fmap1, fmap2_levels, coords, out, radius, scale, threads); });
      },
      py::kw_only(), py::arg("fmap1"), py::arg("fmap2_levels"), py::arg("coords"), py::arg("out"), py::arg("radius"),
      py::arg("scale"), py::arg("threads"));
  m.def(
      "corr_otf_backward",
      [](py::array fmap1, py::list fmap2_levels, py::array coords, py::array grad_out, py::array grad_fmap1,
         py::list grad_fmap2_levels, int radius, double scale, int threads) {
        by_dtype(
            coords, "coords",
            [&] {
              corr_otf_backward<float>(fmap1, fmap2_levels, coords, grad_out, grad_fmap1, grad_fmap2_levels, radius,
                                       scale, threads);
            },
            [&] {
              corr_otf_backward<double>(fmap1, fmap2_levels, coords, grad_out, grad_fmap1, grad_fmap2_levels, radius,
                                        scale, threads);
            });
      },
      py::kw_only(), py::arg("fmap1"), py::arg("fmap2_levels"), py::arg("coords"), py::arg("grad_out"),
      py::arg("grad_fmap1"), py::arg("grad_fmap2_levels"), py::arg("radius"), py::arg("scale"), py::arg("threads"));

  py::class_<BdpnpOptions> options(m, "BdpnpOptions", "BD-PnP solver options, every one a required keyword");
  init_by_keyword(options, {"iters", "lm", "ep", "depth_ep", "min_depth", "depth_as_variable", "threads"});
  options.def_readwrite("iters", &BdpnpOptions::iters)
      .def_readwrite("lm", &BdpnpOptions::lm)
      .def_readwrite("ep", &BdpnpOptions::ep)
      .def_readwrite("depth_ep", &BdpnpOptions::depth_ep)
      .def_readwrite("min_depth", &BdpnpOptions::min_depth)
      .def_readwrite("depth_as_variable", &BdpnpOptions::depth_as_variable)
      .def_readwrite("threads", &BdpnpOptions::threads);

  py::class_<BdpnpInputs> inputs(m, "BdpnpInputs",
                                 "BD-PnP input arrays by keyword; leave a direction's arrays out (None) to drop it");
  init_by_keyword(inputs, {"G0", "Gr", "K"});
  differentiable_fields(inputs)
      .def_readwrite("Gr", &BdpnpInputs::Gr)
      .def_readwrite("K", &BdpnpInputs::K)
      .def_readwrite("invd_r", &BdpnpInputs::invd_r)
      .def_readwrite("invd_i", &BdpnpInputs::invd_i);

  py::class_<BdpnpTrace>(m, "BdpnpTrace", "BD-PnP forward result: G and what the backward replays")
      .def_readonly("G", &BdpnpTrace::G)
      .def_readonly("states", &BdpnpTrace::states)
      .def_readonly("systems", &BdpnpTrace::systems)
      .def_readonly("steps", &BdpnpTrace::steps)
      .def_readonly("ok", &BdpnpTrace::ok);

  py::class_<BdpnpGrads> grads(m, "BdpnpGrads", "BD-PnP gradients by input name (None for inputs not given)");
  differentiable_fields(grads);

  m.def(
      "bdpnp_forward",
      [](const BdpnpInputs& inputs, const BdpnpOptions& options) {
        return by_dtype(inputs.G0, "G0", [&] { return bdpnp_forward<float>(inputs, options); },
                        [&] { return bdpnp_forward<double>(inputs, options); });
      },
      py::kw_only(), py::arg("inputs"), py::arg("options"));
  m.def(
      "bdpnp_backward",
      [](const BdpnpInputs& inputs, const BdpnpOptions& options, const BdpnpTrace& trace, py::array grad_G) {
        return by_dtype(inputs.G0, "G0", [&] { return bdpnp_backward<float>(inputs, options, trace, grad_G); },
                        [&] { return bdpnp_backward<double>(inputs, options, trace, grad_G); });
      },
      py::kw_only(), py::arg("inputs"), py::arg("options"), py::arg("trace"), py::arg("grad_G"));
}
