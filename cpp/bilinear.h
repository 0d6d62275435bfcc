// Bilinear interpolation with pixel centres at integer coordinates and zeros
// outside the map: the rule of grid_sample(align_corners=True, padding zeros).
#pragma once

#include <cmath>
#include <cstdint>

namespace cir {

struct Bilinear {
  int64_t x0, y0;    // top-left corner
  double fx, fy;     // fractional offsets in [0, 1)
  bool far_outside;  // no corner of any tap can touch the map (or coordinate not finite)

  // `margin` extra integer taps on each side are looked up with the same weights.
  static Bilinear at(double x, double y, int64_t width, int64_t height, int64_t margin = 0) {
    Bilinear b{0, 0, 0.0, 0.0, true};
    if (!std::isfinite(x) || !std::isfinite(y)) return b;
    const double lim = static_cast<double>(margin + 2);
    if (x <= -lim || y <= -lim || x >= width + lim || y >= height + lim) return b;
    const double xf = std::floor(x), yf = std::floor(y);
    b.x0 = static_cast<int64_t>(xf);
    b.y0 = static_cast<int64_t>(yf);
    b.fx = x - xf;
    b.fy = y - yf;
    b.far_outside = false;
    return b;
  }
};

}  // namespace cir
