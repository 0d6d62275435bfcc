// The one way this project picks vector code: hot loops are plain loops over
// contiguous arrays (with `omp simd` where a reduction may be reordered), and
// each function holding one is marked CIR_CLONES. On x86-64 with GCC that
// compiles it twice, for baseline x86-64 and for x86-64-v3 (AVX2, FMA), and the
// loader picks the clone the CPU supports (ifunc). A built wheel thus stays
// portable (no -march=native) while recent CPUs run the wide version. The
// kernels themselves live beside their users (sampler.cpp, corr.cpp, bdpnp.cpp).
// GCC vectorises a loop only in some forms (std::floor rather than a truncation
// trick, ternaries rather than std::min/max, a[i] rather than *(a + i) for a
// gather), and -fno-trapping-math (CMakeLists.txt) is needed for float-to-int
// conversions. After changing a hot loop, look at the built library (objdump)
// and run benchmarks/bench_kernels_ab.py: -fopt-info has reported the sampler's
// taps loop vectorised while the built code stayed scalar.
#pragma once

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define CIR_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define CIR_CLONES
#endif

// For kernels whose vector code must give the scalar code's values to the bit: a wide clone
// would otherwise fuse a * b + c into one FMA, rounded once instead of twice.
#if defined(__GNUC__) && !defined(__clang__)
#define CIR_NO_CONTRACT __attribute__((optimize("fp-contract=off")))
#else
#define CIR_NO_CONTRACT
#endif

// Inline every call in the function, the visitors' lambdas included. GCC otherwise keeps
// some of them out of line in a large function (bdpnp.cpp's backward replay), and the
// per-pixel values they share then travel through memory.
#if defined(__GNUC__)
#define CIR_FLATTEN __attribute__((flatten))
#else
#define CIR_FLATTEN
#endif

// For helpers whose calls must survive: see corr.cpp's prefetch_window.
#if defined(__GNUC__)
#define CIR_ALWAYS_INLINE __attribute__((always_inline)) inline
#else
#define CIR_ALWAYS_INLINE inline
#endif
