// The BD-PnP residual and its Jacobian, written once. The assembly of the
// normal equations, the Schur sums of the crop depths and the backward replay
// (bdpnp.cpp) all visit it. Templated on the scalar like se3.h.
//
// A source pixel with inverse depth d lifts to X in its own camera and is seen
// at Y = A X in the other one, A = (R, t). Component c of its residual is
// r_c = tgt_c - pi_c(Y) with weight w_c >= 0, pi = (u, v, inverse depth). The
// Gauss-Newton row of the pose update G <- exp(xi) G is J = d pi_c / d xi = [u, P x u]:
//   render -> image, A = G Gr^-1:  u = a_c,          P = Y;
//   image -> render, A = Gr G^-1:  u = -R_A^T a_c,   P = X;
// with a_c = d pi_c / d Y. The image->render residual also depends on the crop
// pixel's inverse depth: Jd = d pi_c / d d = u . X / d.
#pragma once

#include <Eigen/Core>

#include <cstdint>

namespace cir {
namespace bdpnp_math {

template <typename S>
using Vec3 = Eigen::Matrix<S, 3, 1>;
template <typename S>
using Mat3 = Eigen::Matrix<S, 3, 3>;
template <typename S>
using Vec6 = Eigen::Matrix<S, 6, 1>;

template <typename S>
inline Vec6<S> join(const Vec3<S>& a, const Vec3<S>& b) {
  Vec6<S> j;
  j << a, b;
  return j;
}

template <typename S>
struct Affine {
  Mat3<S> R;
  Vec3<S> t;
};

// [R^T, -R^T t], the inverse used by cir.geometry.se3_inv.
template <typename S>
inline Affine<S> inverse(const Mat3<S>& R, const Vec3<S>& t) {
  Affine<S> a;
  a.R = R.transpose();
  a.t = -a.R * t;
  return a;
}

// (R1, t1) o b.
template <typename S>
inline Affine<S> compose(const Mat3<S>& R1, const Vec3<S>& t1, const Affine<S>& b) {
  return {R1 * b.R, R1 * b.t + t1};
}

template <typename S>
struct Camera {
  S fx, fy, cx, cy;
  // Pixel `pix` of a W-wide grid with inverse depth d, as cir.geometry.lift.
  Vec3<S> lift(int64_t pix, int64_t W, S d) const {
    const S u = S(pix % W), v = S(pix / W);
    const S z = S(1) / d;
    return {(u - cx) / fx * z, (v - cy) / fy * z, z};
  }
};

// pi(Y) and its rows a[c] = d pi_c / d Y.
template <typename S>
struct Projection {
  Vec3<S> pi;
  Vec3<S> a[3];
  S iz;
  Projection() = default;
  Projection(const Vec3<S>& Y, const Camera<S>& c) {
    iz = S(1) / Y.z();
    const S iz2 = iz * iz;
    pi = {c.fx * Y.x() * iz + c.cx, c.fy * Y.y() * iz + c.cy, iz};
    a[0] = {c.fx * iz, S(0), -c.fx * Y.x() * iz2};
    a[1] = {S(0), c.fy * iz, -c.fy * Y.y() * iz2};
    a[2] = {S(0), S(0), -iz2};
  }
  // Adjoint of Y -> a[.]: the gradient on Y from gradients ga[c] on the rows.
  Vec3<S> rows_adjoint(const Vec3<S> ga[3], const Vec3<S>& Y, const Camera<S>& c) const {
    const S iz2 = iz * iz, iz3 = iz2 * iz;
    return {-c.fx * iz2 * ga[0].z(), -c.fy * iz2 * ga[1].z(),
            -c.fx * iz2 * ga[0].x() + 2 * c.fx * Y.x() * iz3 * ga[0].z() - c.fy * iz2 * ga[1].y() +
                2 * c.fy * Y.y() * iz3 * ga[1].z() + 2 * iz3 * ga[2].z()};
  }
};

// A lifted source point and, once observed, where the other camera sees it.
template <typename S>
struct Point {
  Vec3<S> X;  // in the source camera
  S d;        // its inverse depth
  Vec3<S> Y;  // A X
  Projection<S> pr;
};

// Y = A X and its projection; false when Y is closer to the camera than min_depth.
template <typename S>
inline bool observe(const Affine<S>& A, const Camera<S>& cam, S min_depth, Point<S>& pt) {
  pt.Y = A.R * pt.X + A.t;
  if (!(pt.Y.z() > min_depth)) return false;
  pt.pr = Projection<S>(pt.Y, cam);
  return true;
}

// One weighted component of a residual with its Jacobian J = [u, P x u].
template <typename S>
struct Component {
  int c;
  S w, r;      // weight, tgt_c - pi_c(Y)
  Vec3<S> u;   // see the top of this file
  S Jd;        // d pi_c / d(crop inverse depth); 0 for render -> image
  Vec6<S> J(const Vec3<S>& P) const { return join(u, P.cross(u)); }
};

template <typename S>
inline Component<S> r2i_component(const Point<S>& pt, int c, S w, S tgt) {
  return {c, w, tgt - pt.pr.pi[c], pt.pr.a[c], S(0)};
}

template <typename S>
inline Component<S> i2r_component(const Point<S>& pt, const Mat3<S>& RA, int c, S w, S tgt) {
  Component<S> k{c, w, tgt - pt.pr.pi[c], -RA.transpose() * pt.pr.a[c], S(0)};
  k.Jd = k.u.dot(pt.X) / pt.d;
  return k;
}

// A crop pixel's sums over its image->render components that the Schur
// complement of its inverse depth needs: e = sum w Jd J, gd = sum w Jd r, Hdd = sum w Jd^2.
template <typename S>
struct SchurSums {
  Vec6<S> e = Vec6<S>::Zero();
  S gd = 0, Hdd = 0;
  void add(const Component<S>& k, const Vec3<S>& X) {
    e += k.w * k.Jd * k.J(X);
    gd += k.w * k.Jd * k.r;
    Hdd += k.w * k.Jd * k.Jd;
  }
};

}  // namespace bdpnp_math
}  // namespace cir
