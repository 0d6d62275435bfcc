// SE(3) exponential templated on the scalar, so the backward pass can get its
// derivative with forward-mode dual numbers. The series / closed-form switch
// and the formulas mirror cir.geometry.se3 exactly, which makes the native
// gradients equal autograd through the torch twin.
#pragma once

#include <array>
#include <cmath>

namespace cir {

constexpr double kSmallAngle2 = 0.1 * 0.1;  // cir.geometry.se3.SMALL_ANGLE ** 2

// A dual number with N tangent directions.
template <int N>
struct Jet {
  double v = 0;
  std::array<double, N> d{};
  Jet() = default;
  Jet(double value) : v(value) {}  // NOLINT: constants promote implicitly
};
template <int N> inline Jet<N> operator+(const Jet<N>& a, const Jet<N>& b) { Jet<N> r(a.v + b.v); for (int i = 0; i < N; ++i) r.d[i] = a.d[i] + b.d[i]; return r; }
template <int N> inline Jet<N> operator-(const Jet<N>& a, const Jet<N>& b) { Jet<N> r(a.v - b.v); for (int i = 0; i < N; ++i) r.d[i] = a.d[i] - b.d[i]; return r; }
template <int N> inline Jet<N> operator-(const Jet<N>& a) { Jet<N> r(-a.v); for (int i = 0; i < N; ++i) r.d[i] = -a.d[i]; return r; }
template <int N> inline Jet<N> operator*(const Jet<N>& a, const Jet<N>& b) { Jet<N> r(a.v * b.v); for (int i = 0; i < N; ++i) r.d[i] = a.d[i] * b.v + a.v * b.d[i]; return r; }
template <int N> inline Jet<N> operator/(const Jet<N>& a, const Jet<N>& b) { Jet<N> r(a.v / b.v); for (int i = 0; i < N; ++i) r.d[i] = (a.d[i] - r.v * b.d[i]) / b.v; return r; }
template <int N> inline Jet<N> sin(const Jet<N>& a) { Jet<N> r(std::sin(a.v)); const double c = std::cos(a.v); for (int i = 0; i < N; ++i) r.d[i] = c * a.d[i]; return r; }
template <int N> inline Jet<N> cos(const Jet<N>& a) { Jet<N> r(std::cos(a.v)); const double s = -std::sin(a.v); for (int i = 0; i < N; ++i) r.d[i] = s * a.d[i]; return r; }
template <int N> inline Jet<N> sqrt(const Jet<N>& a) { Jet<N> r(std::sqrt(a.v)); for (int i = 0; i < N; ++i) r.d[i] = a.d[i] / (2 * r.v); return r; }
inline double value_of(double x) { return x; }
template <int N> inline double value_of(const Jet<N>& x) { return x.v; }

// E (row-major 4x4) = exp(xi), xi = (v, w).
template <typename S>
void se3_exp(const S xi[6], S E[16]) {
  using std::cos;
  using std::sin;
  using std::sqrt;
  const S wx = xi[3], wy = xi[4], wz = xi[5];
  const S t2 = wx * wx + wy * wy + wz * wz;
  S a, b, c;
  if (value_of(t2) < kSmallAngle2) {
    a = S(1) - t2 / S(6) * (S(1) - t2 / S(20) * (S(1) - t2 / S(42)));
    b = S(0.5) * (S(1) - t2 / S(12) * (S(1) - t2 / S(30) * (S(1) - t2 / S(56))));
    c = (S(1) - t2 / S(20) * (S(1) - t2 / S(42) * (S(1) - t2 / S(72)))) / S(6);
  } else {
    const S t = sqrt(t2);
    const S s = sin(t), co = cos(t);
    a = s / t;
    b = (S(1) - co) / t2;
    c = (t - s) / (t2 * t);
  }
  const S W[9] = {S(0), -wz, wy, wz, S(0), -wx, -wy, wx, S(0)};
  S WW[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) WW[3 * i + j] = W[3 * i] * W[j] + W[3 * i + 1] * W[3 + j] + W[3 * i + 2] * W[6 + j];
  S V[9];
  for (int i = 0; i < 9; ++i) {
    const S I = S((i % 4 == 0) ? 1.0 : 0.0);
    E[4 * (i / 3) + (i % 3)] = I + a * W[i] + b * WW[i];
    V[i] = I + b * W[i] + c * WW[i];
  }
  for (int i = 0; i < 3; ++i) E[4 * i + 3] = V[3 * i] * xi[0] + V[3 * i + 1] * xi[1] + V[3 * i + 2] * xi[2];
  E[12] = S(0);
  E[13] = S(0);
  E[14] = S(0);
  E[15] = S(1);
}

}  // namespace cir
