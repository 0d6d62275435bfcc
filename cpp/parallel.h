// parallel_for over chunks with OpenMP.
//
// OpenMP rather than a pool of our own: PyTorch's CPU build runs its kernels
// on libgomp, whose idle threads spin for a while after each parallel region.
// A second pool would fight them for the cores (we measured our 2-thread
// kernels running at a quarter speed next to spinning torch threads). Linking
// libgomp makes the dynamic loader reuse the copy torch already loaded (same
// soname), so both libraries share one set of threads. The thread count comes
// from the caller (Python passes torch.get_num_threads()).
#pragma once

#include <omp.h>

#include <algorithm>
#include <cstdint>
#include <exception>
#include <functional>
#include <mutex>

namespace cir {

using Task = std::function<void(int64_t begin, int64_t end, int thread)>;

// Runs task over [0, n) in chunks of `grain`; thread ids are in [0, threads).
inline void parallel_for(int64_t n, int64_t grain, int threads, const Task& task) {
  if (n <= 0) return;
  grain = std::max<int64_t>(1, grain);
  const int64_t chunks = (n + grain - 1) / grain;
  threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, chunks)));
  if (threads == 1) {
    task(0, n, 0);
    return;
  }
  std::exception_ptr error;
  std::mutex error_mutex;
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
  for (int64_t c = 0; c < chunks; ++c) {
    try {
      task(c * grain, std::min(n, (c + 1) * grain), omp_get_thread_num());
    } catch (...) {  // exceptions must not leave an OpenMP region
      std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
    }
  }
  if (error) std::rethrow_exception(error);
}

}  // namespace cir
