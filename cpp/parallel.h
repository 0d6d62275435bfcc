// A small persistent thread pool. The kernels run many short parallel loops
// (ten Gauss-Newton steps per call, say), so threads are created once and
// reused; the caller passes the thread count (Python follows
// torch.get_num_threads()).
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

namespace cir {

class ThreadPool {
 public:
  using Task = std::function<void(int64_t begin, int64_t end, int thread)>;

  static ThreadPool& instance() {
    static ThreadPool pool;
    return pool;
  }

  // Runs task over [0, n) in chunks of `grain`; thread ids are in [0, threads).
  void run(int64_t n, int64_t grain, int threads, const Task& task) {
    if (n <= 0) return;
    grain = std::max<int64_t>(1, grain);
    const int64_t chunks = (n + grain - 1) / grain;
    threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, chunks)));
    if (threads == 1) {
      task(0, n, 0);
      return;
    }
    std::lock_guard<std::mutex> call_lock(call_mutex_);  // one parallel loop at a time
    ensure_workers(threads - 1);
    {
      std::lock_guard<std::mutex> lk(m_);
      task_ = &task;
      n_ = n;
      grain_ = grain;
      next_.store(0);
      active_ = threads - 1;
      pending_ = threads - 1;
      error_ = nullptr;
      ++generation_;
    }
    cv_.notify_all();
    work(0);
    std::unique_lock<std::mutex> lk(m_);
    done_cv_.wait(lk, [&] { return pending_ == 0; });
    task_ = nullptr;
    if (error_) std::rethrow_exception(error_);
  }

  ~ThreadPool() {
    {
      std::lock_guard<std::mutex> lk(m_);
      stop_ = true;
      ++generation_;
    }
    cv_.notify_all();
    for (auto& t : workers_) t.join();
  }

 private:
  ThreadPool() = default;

  void ensure_workers(int count) {
    while (static_cast<int>(workers_.size()) < count) {
      const int id = static_cast<int>(workers_.size()) + 1;
      workers_.emplace_back([this, id] { loop(id); });
    }
  }

  void work(int thread) {
    for (;;) {
      const int64_t begin = next_.fetch_add(grain_);
      if (begin >= n_) break;
      const int64_t end = std::min(n_, begin + grain_);
      try {
        (*task_)(begin, end, thread);
      } catch (...) {
        std::lock_guard<std::mutex> lk(m_);
        if (!error_) error_ = std::current_exception();
      }
    }
  }

  void loop(int id) {
    uint64_t seen = 0;
    for (;;) {
      {
        std::unique_lock<std::mutex> lk(m_);
        cv_.wait(lk, [&] { return stop_ || generation_ != seen; });
        if (stop_) return;
        seen = generation_;
        if (id > active_) continue;  // not needed for this loop
      }
      work(id);
      std::lock_guard<std::mutex> lk(m_);
      if (--pending_ == 0) done_cv_.notify_one();
    }
  }

  std::mutex call_mutex_;
  std::mutex m_;
  std::condition_variable cv_, done_cv_;
  std::vector<std::thread> workers_;
  const Task* task_ = nullptr;
  int64_t n_ = 0, grain_ = 1;
  std::atomic<int64_t> next_{0};
  int active_ = 0, pending_ = 0;
  uint64_t generation_ = 0;
  bool stop_ = false;
  std::exception_ptr error_;
};

inline void parallel_for(int64_t n, int64_t grain, int threads, const ThreadPool::Task& task) {
  ThreadPool::instance().run(n, grain, threads, task);
}

}  // namespace cir
