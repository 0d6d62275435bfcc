// Buffer helpers that need the operating system (see buffer.h).
#include "buffer.h"

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace cir {

std::size_t advise_huge_pages(py::array a) {
  if (!a.writeable()) throw std::invalid_argument("advise_huge_pages: array must be writable");
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr std::uintptr_t kHuge = std::uintptr_t(2) << 20;
  const auto begin = reinterpret_cast<std::uintptr_t>(a.mutable_data());
  const std::uintptr_t end = begin + static_cast<std::uintptr_t>(a.nbytes());
  const std::uintptr_t lo = (begin + kHuge - 1) & ~(kHuge - 1), hi = end & ~(kHuge - 1);
  if (hi <= lo) return 0;
  if (madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_HUGEPAGE) != 0) return 0;
  return hi - lo;
#else
  return 0;
#endif
}

}  // namespace cir
