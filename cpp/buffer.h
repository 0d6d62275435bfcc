// Checked views of numpy buffers. The Python layer passes contiguous CPU
// arrays; every shape, dtype and layout assumption is verified here so that a
// wrong call raises ValueError instead of reading out of bounds.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstdint>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace cir {

namespace py = pybind11;

inline std::string shape_str(const py::array& a) {
  std::ostringstream s;
  s << "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s << (i ? ", " : "") << a.shape(i);
  s << (a.ndim() == 1 ? ",)" : ")");
  return s.str();
}

template <typename T>
struct View {
  T* data = nullptr;
  std::vector<int64_t> shape;
  int64_t size() const {  // 0 for a default (absent) view
    if (shape.empty()) return 0;
    int64_t n = 1;
    for (auto s : shape) n *= s;
    return n;
  }
  int64_t dim(int i) const { return shape.at(i); }
};

// `expected` entries < 0 are free and get bound on first sight via `bind`.
template <typename T>
View<T> view(py::array a, const char* name, int ndim, bool writable = false) {
  if (!py::isinstance<py::array_t<T>>(a) || a.dtype().kind() != py::dtype::of<T>().kind() ||
      a.itemsize() != static_cast<py::ssize_t>(sizeof(T)))
    throw std::invalid_argument(std::string(name) + ": expected dtype " + std::string(py::str(py::dtype::of<T>())) +
                                ", got " + std::string(py::str(a.dtype())));
  if (a.ndim() != ndim)
    throw std::invalid_argument(std::string(name) + ": expected " + std::to_string(ndim) + " dimensions, got shape " +
                                shape_str(a));
  if (!(a.flags() & py::array::c_style))
    throw std::invalid_argument(std::string(name) + ": array must be C-contiguous");
  if (writable && !a.writeable()) throw std::invalid_argument(std::string(name) + ": array must be writable");
  View<T> v;
  v.data = static_cast<T*>(const_cast<void*>(a.data()));
  for (int i = 0; i < ndim; ++i) v.shape.push_back(a.shape(i));
  return v;
}

template <typename T>
void expect_shape(const View<T>& v, const char* name, const std::vector<int64_t>& want) {
  bool ok = v.shape.size() == want.size();
  for (size_t i = 0; ok && i < want.size(); ++i) ok = v.shape[i] == want[i];
  if (!ok) {
    std::ostringstream s;
    s << name << ": expected shape (";
    for (size_t i = 0; i < want.size(); ++i) s << (i ? ", " : "") << want[i];
    s << "), got (";
    for (size_t i = 0; i < v.shape.size(); ++i) s << (i ? ", " : "") << v.shape[i];
    s << ")";
    throw std::invalid_argument(s.str());
  }
}

// Asks Linux to back the 2 MiB-aligned interior of a writable buffer with transparent huge pages
// (where THP is "madvise", the default of many distributions, nothing else does). For the
// correlation volume, hundreds of MB written once and read at scattered windows, that makes
// the first write fault 512x fewer pages and the lookups miss the TLB less. Returns the bytes
// advised: 0 off Linux, for a small buffer, or when the kernel refuses (nothing changes then).
std::size_t advise_huge_pages(py::array a);

}  // namespace cir
