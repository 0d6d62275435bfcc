// BD-PnP: Gauss-Newton on the pose G0 of the crop camera, from dense
// correspondences in two directions (render -> image, image -> render), with
// the inverse-depth residual, optionally with each crop pixel's inverse depth
// as an extra unknown eliminated by the Schur complement.
//
// Forward: per step, one pass over pixels accumulates the 6x6 normal
// equations (no per-pixel Jacobian is stored), then a damped Cholesky solve
// and G <- exp(delta) G. Backward: the steps are replayed in reverse; each
// replay pass recomputes the per-pixel Jacobians at the saved pose and
// applies the adjoint of the assembly by hand. The formulas mirror the torch
// twin (cir/ops/bdpnp.py) term by term so that the gradients match autograd.
#include <Eigen/Cholesky>
#include <Eigen/Core>
#include <Eigen/Geometry>

#include <cmath>
#include <vector>

#include "kernels.h"

#include "buffer.h"
#include "parallel.h"
#include "se3.h"
#include "simd.h"

namespace cir {

namespace {

using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;
using Mat4 = Eigen::Matrix4d;
using Vec6 = Eigen::Matrix<double, 6, 1>;
using Mat6 = Eigen::Matrix<double, 6, 6>;

constexpr int64_t kChunk = 256;

template <typename T>
struct Problem {
  View<T> G0, Gr, K, invd_r, tgt_r2i, w_r2i, invd_i, tgt_i2r, w_i2r;
  View<T> depth_damping;  // (B, H, W) added to each crop pixel's Schur denominator; empty = none
  int64_t B = 0, N = 0, H = 0, W = 0;
  int64_t HW() const { return H * W; }
};

template <typename T>
Problem<T> parse(const py::list& in, const BdpnpOptions& o) {
  if (in.size() != 10) throw std::invalid_argument("bdpnp: expected 10 input arrays");
  Problem<T> p;
  p.G0 = view<T>(in[0].cast<py::array>(), "G0", 3);
  p.Gr = view<T>(in[1].cast<py::array>(), "Gr", 4);
  p.K = view<T>(in[2].cast<py::array>(), "K", 3);
  p.invd_r = view<T>(in[3].cast<py::array>(), "invd_r", 4);
  p.invd_i = view<T>(in[6].cast<py::array>(), "invd_i", 3);
  p.B = p.G0.dim(0);
  p.N = p.Gr.dim(1);
  p.H = p.invd_i.dim(1);
  p.W = p.invd_i.dim(2);
  const int64_t B = p.B, N = p.N, H = p.H, W = p.W;
  expect_shape(p.G0, "G0", {B, 4, 4});
  expect_shape(p.Gr, "Gr", {B, N, 4, 4});
  expect_shape(p.K, "K", {B, 3, 3});
  expect_shape(p.invd_r, "invd_r", {B, N, H, W});
  expect_shape(p.invd_i, "invd_i", {B, H, W});
  if (o.use_r2i) {
    p.tgt_r2i = view<T>(in[4].cast<py::array>(), "tgt_r2i", 5);
    p.w_r2i = view<T>(in[5].cast<py::array>(), "w_r2i", 5);
    expect_shape(p.tgt_r2i, "tgt_r2i", {B, N, H, W, 3});
    expect_shape(p.w_r2i, "w_r2i", {B, N, H, W, 3});
  }
  if (o.use_i2r) {
    p.tgt_i2r = view<T>(in[7].cast<py::array>(), "tgt_i2r", 5);
    p.w_i2r = view<T>(in[8].cast<py::array>(), "w_i2r", 5);
    expect_shape(p.tgt_i2r, "tgt_i2r", {B, N, H, W, 3});
    expect_shape(p.w_i2r, "w_i2r", {B, N, H, W, 3});
  }
  p.depth_damping = view<T>(in[9].cast<py::array>(), "depth_damping", 3);
  if (p.depth_damping.size() > 0) expect_shape(p.depth_damping, "depth_damping", {B, H, W});
  if (o.iters < 0) throw std::invalid_argument("bdpnp: iters must be >= 0");
  return p;
}

template <typename T>
Mat4 load4(const T* p) {
  Mat4 m;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) m(i, j) = double(p[4 * i + j]);
  return m;
}

template <typename T>
void store4(const Mat4& m, T* p) {
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) p[4 * i + j] = static_cast<T>(m(i, j));
}

struct Affine {
  Mat3 R;
  Vec3 t;
};

// [R^T, -R^T t], the inverse used by cir.geometry.se3_inv.
inline Affine inverse(const Mat4& G) {
  Affine a;
  a.R = G.topLeftCorner<3, 3>().transpose();
  a.t = -a.R * G.topRightCorner<3, 1>();
  return a;
}

inline Affine compose(const Mat3& R1, const Vec3& t1, const Affine& b) { return {R1 * b.R, R1 * b.t + t1}; }

struct Camera {
  double fx, fy, cx, cy;
  Vec3 unproject(int64_t pix, int64_t W, double d) const {
    const double u = double(pix % W), v = double(pix / W);
    const double z = 1.0 / d;
    return {(u - cx) / fx * z, (v - cy) / fy * z, z};
  }
};

template <typename T>
Camera camera(const Problem<T>& p, int64_t b) {
  const T* k = p.K.data + 9 * b;
  return {double(k[0]), double(k[4]), double(k[2]), double(k[5])};
}

// Projection of a camera-frame point Y and its Jacobian rows a[c] = d pi_c / d Y.
struct Projection {
  Vec3 pi;
  Vec3 a[3];
  double iz;
  Projection(const Vec3& Y, const Camera& c) {
    iz = 1.0 / Y.z();
    const double iz2 = iz * iz;
    pi = {c.fx * Y.x() * iz + c.cx, c.fy * Y.y() * iz + c.cy, iz};
    a[0] = {c.fx * iz, 0.0, -c.fx * Y.x() * iz2};
    a[1] = {0.0, c.fy * iz, -c.fy * Y.y() * iz2};
    a[2] = {0.0, 0.0, -iz2};
  }
  // Adjoint of Y -> a[.]: gradient on Y from gradients ga[c] on the rows.
  Vec3 rows_adjoint(const Vec3 ga[3], const Vec3& Y, const Camera& c) const {
    const double iz2 = iz * iz, iz3 = iz2 * iz;
    return {-c.fx * iz2 * ga[0].z(), -c.fy * iz2 * ga[1].z(),
            -c.fx * iz2 * ga[0].x() + 2 * c.fx * Y.x() * iz3 * ga[0].z() - c.fy * iz2 * ga[1].y() +
                2 * c.fy * Y.y() * iz3 * ga[1].z() + 2 * iz3 * ga[2].z()};
  }
};

inline Vec6 join(const Vec3& a, const Vec3& b) {
  Vec6 j;
  j << a, b;
  return j;
}

// Normal equations of a chunk of pixels. Residual rows are buffered by
// column in a per-thread block and folded into H and g a block at a time by
// a vectorised kernel. (Per-thread, not per-chunk: large per-call buffers
// cost page faults that two threads then take in turn.)
struct Accumulator {
  Mat6 H = Mat6::Zero();  // upper triangle; mirrored after the reduction
  Vec6 g = Vec6::Zero();
};

struct RowBlock {
  static constexpr int kBlock = 128;
  double J[6 * kBlock], Jw[6 * kBlock], rw[kBlock];
  int n = 0;
  Accumulator* target = nullptr;

  static RowBlock& for_thread(Accumulator& acc) {
    thread_local RowBlock block;
    block.n = 0;
    block.target = &acc;
    return block;
  }
  void add(const Vec6& row, double w, double r) {
    for (int i = 0; i < 6; ++i) {
      J[i * kBlock + n] = row[i];
      Jw[i * kBlock + n] = w * row[i];
    }
    rw[n] = w * r;
    if (++n == kBlock) flush();
  }
  void flush() {
    if (n == 0) return;
    double Hr[36], gr[6];
    Accumulator& acc = *target;
    for (int i = 0; i < 6; ++i) {
      gr[i] = acc.g[i];
      for (int j = 0; j < 6; ++j) Hr[6 * i + j] = acc.H(i, j);
    }
    accumulate_normal_equations(J, Jw, rw, n, kBlock, Hr, gr);
    for (int i = 0; i < 6; ++i) {
      acc.g[i] = gr[i];
      for (int j = 0; j < 6; ++j) acc.H(i, j) = Hr[6 * i + j];
    }
    n = 0;
  }
};

// Items of one batch element: N*HW render pixels (r2i), then HW crop pixels (i2r).
struct ItemSpace {
  int64_t n_r2i, n_i2r, per_b, chunks_per_b;
  ItemSpace(int64_t N, int64_t HW, const BdpnpOptions& o) {
    n_r2i = o.use_r2i ? N * HW : 0;
    n_i2r = o.use_i2r ? HW : 0;
    per_b = n_r2i + n_i2r;
    chunks_per_b = std::max<int64_t>(1, (per_b + kChunk - 1) / kChunk);
  }
};

// Per-view transforms at pose G: render->image A = G Gr^-1, image->render A = Gr G^-1.
struct ViewTransforms {
  std::vector<Affine> r2i, i2r;
};

template <typename T>
ViewTransforms transforms(const Problem<T>& p, int64_t b, const Mat4& G) {
  ViewTransforms v;
  const Affine Ginv = inverse(G);
  const Mat3 RG = G.topLeftCorner<3, 3>();
  const Vec3 tG = G.topRightCorner<3, 1>();
  for (int64_t n = 0; n < p.N; ++n) {
    const Mat4 Gr = load4(p.Gr.data + 16 * (b * p.N + n));
    v.r2i.push_back(compose(RG, tG, inverse(Gr)));
    v.i2r.push_back(compose(Gr.topLeftCorner<3, 3>(), Gr.topRightCorner<3, 1>(), Ginv));
  }
  return v;
}

// One image->render residual component's Jacobians: J (w.r.t. the twist) and Jd
// (w.r.t. the crop pixel's inverse depth).
struct I2RTerm {
  Vec3 b;
  Vec6 J;
  double Jd;
};
inline I2RTerm i2r_term(const Vec3& a, const Mat3& RA, const Vec3& X, double d) {
  I2RTerm t;
  t.b = -RA.transpose() * a;
  t.J = join(t.b, X.cross(t.b));
  t.Jd = t.b.dot(X) / d;
  return t;
}

// A residual source pixel lifted to 3D: X in its own camera from inverse depth d.
struct Lifted {
  Vec3 X;
  double d;
};

// Render pixel `it` (< n_r2i) of batch element b. False where the render is empty.
template <typename T>
inline bool lift_render_pixel(const Problem<T>& p, const Camera& cam, int64_t b, int64_t it, int64_t& n,
                              int64_t& idx, Lifted& px) {
  const int64_t HW = p.HW();
  n = it / HW;
  const int64_t pix = it % HW;
  idx = (b * p.N + n) * HW + pix;
  px.d = p.invd_r.data[idx];
  if (!(px.d > 0)) return false;
  px.X = cam.unproject(pix, p.W, px.d);
  return true;
}

// Crop pixel `pix` of batch element b. False where the crop has no depth.
template <typename T>
inline bool lift_crop_pixel(const Problem<T>& p, const Camera& cam, int64_t b, int64_t pix, Lifted& px) {
  px.d = p.invd_i.data[b * p.HW() + pix];
  if (!(px.d > 0)) return false;
  px.X = cam.unproject(pix, p.W, px.d);
  return true;
}

// Y = A X; false when Y is closer to the camera than min_depth.
inline bool transform_valid(const Affine& A, const Vec3& X, double min_depth, Vec3& Y) {
  Y = A.R * X + A.t;
  return Y.z() > min_depth;
}

// The crop pixel's sums over its image->render residuals that the Schur
// complement of its inverse depth needs: e = sum w Jd J, gd = sum w Jd r, Hdd = sum w Jd^2.
struct SchurSums {
  Vec6 e = Vec6::Zero();
  double gd = 0, Hdd = 0;
};

template <typename T>
SchurSums schur_sums(const Problem<T>& p, const BdpnpOptions& o, const Camera& cam, const ViewTransforms& vt,
                     int64_t b, int64_t pix, const Lifted& px) {
  SchurSums s;
  for (int64_t n = 0; n < p.N; ++n) {
    Vec3 Y;
    if (!transform_valid(vt.i2r[n], px.X, o.min_depth, Y)) continue;
    const Projection pr(Y, cam);
    const int64_t idx = (b * p.N + n) * p.HW() + pix;
    for (int c = 0; c < 3; ++c) {
      const double wc = double(p.w_i2r.data[3 * idx + c]);
      if (wc == 0) continue;
      const I2RTerm t = i2r_term(pr.a[c], vt.i2r[n].R, px.X, px.d);
      const double r = double(p.tgt_i2r.data[3 * idx + c]) - pr.pi[c];
      s.e += wc * t.Jd * t.J;
      s.gd += wc * t.Jd * r;
      s.Hdd += wc * t.Jd * t.Jd;
    }
  }
  return s;
}

// D of a crop pixel's Schur complement: its damped depth-depth entry.
template <typename T>
inline double schur_denominator(const Problem<T>& p, const BdpnpOptions& o, const SchurSums& sc, int64_t b,
                                int64_t pix) {
  const double eta = p.depth_damping.size() > 0 ? double(p.depth_damping.data[b * p.HW() + pix]) : 0.0;
  return sc.Hdd * (1 + o.lm) + o.depth_ep + eta;
}

template <typename T>
void assemble(const Problem<T>& p, const BdpnpOptions& o, const ItemSpace& items, int64_t b, int64_t begin,
              int64_t end, const ViewTransforms& vt, Accumulator& acc) {
  RowBlock& rows = RowBlock::for_thread(acc);
  const Camera cam = camera(p, b);
  const int64_t HW = p.HW(), N = p.N;
  for (int64_t it = begin; it < end; ++it) {
    Lifted px;
    Vec3 Y;
    if (it < items.n_r2i) {
      int64_t n, idx;
      if (!lift_render_pixel(p, cam, b, it, n, idx, px) || !transform_valid(vt.r2i[n], px.X, o.min_depth, Y))
        continue;
      const Projection pr(Y, cam);
      const T* tg = p.tgt_r2i.data + 3 * idx;
      const T* w = p.w_r2i.data + 3 * idx;
      for (int c = 0; c < 3; ++c) {
        if (w[c] == T(0)) continue;
        rows.add(join(pr.a[c], Y.cross(pr.a[c])), double(w[c]), double(tg[c]) - pr.pi[c]);
      }
    } else {
      const int64_t pix = it - items.n_r2i;
      if (!lift_crop_pixel(p, cam, b, pix, px)) continue;
      for (int64_t n = 0; n < N; ++n) {
        if (!transform_valid(vt.i2r[n], px.X, o.min_depth, Y)) continue;
        const Projection pr(Y, cam);
        const int64_t idx = (b * N + n) * HW + pix;
        const T* tg = p.tgt_i2r.data + 3 * idx;
        const T* w = p.w_i2r.data + 3 * idx;
        for (int c = 0; c < 3; ++c) {
          if (w[c] == T(0)) continue;
          rows.add(i2r_term(pr.a[c], vt.i2r[n].R, px.X, px.d).J, double(w[c]), double(tg[c]) - pr.pi[c]);
        }
      }
      if (o.depth_as_variable) {  // eliminate the pixel's inverse depth: H -= e e^T / D, g -= e gd / D
        const SchurSums sc = schur_sums(p, o, cam, vt, b, pix, px);
        const double D = schur_denominator(p, o, sc, b, pix);
        if (D > 0) {
          for (int i = 0; i < 6; ++i)
            for (int j = i; j < 6; ++j) acc.H(i, j) -= sc.e[i] * sc.e[j] / D;
          acc.g -= sc.e * (sc.gd / D);
        }
      }
    }
  }
  rows.flush();
}

// Damped system H + lm diag(H) + ep I.
inline Mat6 damped(const Mat6& H, const BdpnpOptions& o) {
  Mat6 Hd = H;
  for (int i = 0; i < 6; ++i) Hd(i, i) += o.lm * H(i, i) + o.ep;
  return Hd;
}

}  // namespace

template <typename T>
void bdpnp_forward(py::list inputs, py::array G_a, py::array states_a, py::array systems_a, py::array steps_a,
                   py::array ok_a, const BdpnpOptions& o) {
  const Problem<T> p = parse<T>(inputs, o);
  auto Gout = view<T>(G_a, "G", 3, true);
  auto states = view<T>(states_a, "states", 4, true);
  auto systems = view<T>(systems_a, "systems", 4, true);
  auto steps = view<T>(steps_a, "steps", 3, true);
  auto ok = view<T>(ok_a, "ok", 2, true);
  const int64_t B = p.B;
  expect_shape(Gout, "G", {B, 4, 4});
  expect_shape(states, "states", {B, int64_t(o.iters) + 1, 4, 4});
  expect_shape(systems, "systems", {B, int64_t(o.iters), 6, 6});
  expect_shape(steps, "steps", {B, int64_t(o.iters), 6});
  expect_shape(ok, "ok", {B, int64_t(o.iters)});
  const ItemSpace items(p.N, p.HW(), o);
  py::gil_scoped_release release;

  std::vector<Mat4> G(B);
  for (int64_t b = 0; b < B; ++b) {
    G[b] = load4(p.G0.data + 16 * b);
    store4(G[b], states.data + 16 * (b * (o.iters + 1)));
  }
  std::vector<Accumulator> acc(B * items.chunks_per_b);
  std::vector<ViewTransforms> vt(B);
  for (int k = 0; k < o.iters; ++k) {
    for (int64_t b = 0; b < B; ++b) vt[b] = transforms(p, b, G[b]);
    parallel_for(B * items.chunks_per_b, 1, o.threads, [&](int64_t begin, int64_t end, int) {
      for (int64_t c = begin; c < end; ++c) {
        const int64_t b = c / items.chunks_per_b, j = c % items.chunks_per_b;
        acc[c] = Accumulator();
        assemble(p, o, items, b, j * kChunk, std::min(items.per_b, (j + 1) * kChunk), vt[b], acc[c]);
      }
    });
    for (int64_t b = 0; b < B; ++b) {
      Accumulator total;
      for (int64_t j = 0; j < items.chunks_per_b; ++j) {  // fixed order: deterministic
        total.H += acc[b * items.chunks_per_b + j].H;
        total.g += acc[b * items.chunks_per_b + j].g;
      }
      Mat6 H = total.H.template triangularView<Eigen::Upper>();
      H.template triangularView<Eigen::StrictlyLower>() = H.transpose();
      const Mat6 Hd = damped(H, o);
      Vec6 delta = Vec6::Zero();
      bool good = Hd.allFinite() && total.g.allFinite();
      if (good) {
        Eigen::LLT<Mat6> llt(Hd);
        good = llt.info() == Eigen::Success;
        if (good) delta = llt.solve(total.g);
        good = good && delta.allFinite();
        if (!good) delta.setZero();
      }
      const int64_t s = b * o.iters + k;
      for (int i = 0; i < 6; ++i)
        for (int j = 0; j < 6; ++j) systems.data[36 * s + 6 * i + j] = static_cast<T>(Hd(i, j));
      for (int i = 0; i < 6; ++i) steps.data[6 * s + i] = static_cast<T>(delta[i]);
      ok.data[s] = good ? T(1) : T(0);
      double xi[6], E[16];
      for (int i = 0; i < 6; ++i) xi[i] = delta[i];
      se3_exp(xi, E);
      Mat4 Em;
      for (int i = 0; i < 16; ++i) Em(i / 4, i % 4) = E[i];
      G[b] = Em * G[b];
      store4(G[b], states.data + 16 * (b * (o.iters + 1) + k + 1));
    }
  }
  for (int64_t b = 0; b < B; ++b) store4(G[b], Gout.data + 16 * b);
}

namespace {

// Adjoint of one step, dL/dg = y and dL/dH = M. With delta = Hd^-1 g and
// Hd = H + lm diag(H) + ep I, M = -y delta^T - lm diag(y o delta): rank one
// plus diagonal, which the per-pixel products below exploit.
struct StepAdjoint {
  Vec6 y, delta, dl;  // dl = lm * (y o delta)
  double quad(const Vec6& J) const {  // J^T M J
    return -y.dot(J) * delta.dot(J) - (dl.array() * J.array() * J.array()).sum();
  }
  Vec6 sym(const Vec6& J) const {  // (M + M^T) J
    return -y * delta.dot(J) - delta * y.dot(J) - 2 * dl.cwiseProduct(J);
  }
};

// Gradients w.r.t. one view's transform A = (R, t), accumulated over pixels.
struct ViewGrad {
  Mat3 R = Mat3::Zero();
  Vec3 t = Vec3::Zero();
};

struct BackwardAcc {
  std::vector<ViewGrad> r2i, i2r;
  explicit BackwardAcc(int64_t N = 0) : r2i(N), i2r(N) {}
  void clear() {
    std::fill(r2i.begin(), r2i.end(), ViewGrad());
    std::fill(i2r.begin(), i2r.end(), ViewGrad());
  }
};

template <typename T>
struct Grads {
  View<T> tgt_r2i, w_r2i, tgt_i2r, w_i2r, depth_damping;
};

template <typename T>
void replay(const Problem<T>& p, const BdpnpOptions& o, const ItemSpace& items, int64_t b, int64_t begin,
            int64_t end, const ViewTransforms& vt, const StepAdjoint& adj, Grads<T>& g, BackwardAcc& acc) {
  const Camera cam = camera(p, b);
  const int64_t HW = p.HW(), N = p.N;
  const Vec6& y = adj.y;
  const Vec3 yv = y.head<3>(), yw = y.tail<3>(), dv = adj.delta.head<3>(), dw = adj.delta.tail<3>();
  const Vec3 dlv = adj.dl.head<3>(), dlw = adj.dl.tail<3>();
  const bool has_lm = o.lm != 0;
  for (int64_t it = begin; it < end; ++it) {
    Lifted px;
    Vec3 Y;
    if (it < items.n_r2i) {
      int64_t n, idx;
      if (!lift_render_pixel(p, cam, b, it, n, idx, px) || !transform_valid(vt.r2i[n], px.X, o.min_depth, Y))
        continue;
      const Vec3& X = px.X;
      const Projection pr(Y, cam);
      const T* tg = p.tgt_r2i.data + 3 * idx;
      const T* w = p.w_r2i.data + 3 * idx;
      // y.J = a.(y_v + y_w x Y) for J = [a, Y x a]: 3-vectors shared by the three rows
      const Vec3 yt = yv + yw.cross(Y), dt = dv + dw.cross(Y);
      Vec3 gY = Vec3::Zero(), P = Vec3::Zero(), Q = Vec3::Zero(), ga[3];
      for (int c = 0; c < 3; ++c) {
        const Vec3& a = pr.a[c];
        const double wc = double(w[c]), r = double(tg[c]) - pr.pi[c];
        const double yJ = a.dot(yt), dJ = a.dot(dt);
        double quad = -yJ * dJ;  // J^T M J
        ga[c].setZero();
        if (has_lm) {
          const Vec3 b = Y.cross(a), sb = dlw.cwiseProduct(b);
          quad -= dlv.dot(a.cwiseProduct(a)) + dlw.dot(b.cwiseProduct(b));
          ga[c] = -2 * wc * (dlv.cwiseProduct(a) + sb.cross(Y));
          gY -= 2 * wc * a.cross(sb);
        }
        g.w_r2i.data[3 * idx + c] += static_cast<T>(quad + yJ * r);
        const double gr = wc * yJ, c1 = wc * (r - dJ);
        g.tgt_r2i.data[3 * idx + c] += static_cast<T>(gr);
        gY -= gr * a;  // r = tgt - pi(Y)
        ga[c] += c1 * yt - gr * dt;
        P += c1 * a;
        Q += gr * a;
      }
      gY += P.cross(yw) - Q.cross(dw);
      gY += pr.rows_adjoint(ga, Y, cam);
      acc.r2i[n].R += gY * X.transpose();
      acc.r2i[n].t += gY;
    } else {
      const int64_t pix = it - items.n_r2i;
      if (!lift_crop_pixel(p, cam, b, pix, px)) continue;
      const Vec3& X = px.X;
      const double d = px.d;
      // adjoint coefficients of the Schur elimination, from the pixel's forward sums
      double ggd = 0, gHdd = 0;
      Vec6 ge = Vec6::Zero();
      if (o.depth_as_variable) {
        const SchurSums sc = schur_sums(p, o, cam, vt, b, pix, px);
        const double D = schur_denominator(p, o, sc, b, pix);
        if (D > 0) {
          const double eMe = adj.quad(sc.e), ye = y.dot(sc.e);
          ge = -(adj.sym(sc.e) + y * sc.gd) / D;
          ggd = -ye / D;
          const double gD = (eMe + ye * sc.gd) / (D * D);
          gHdd = gD * (1 + o.lm);
          if (g.depth_damping.size() > 0) g.depth_damping.data[b * HW + pix] += static_cast<T>(gD);
        }
      }
      // y.J = b.(y_v + y_w x X) for J = [b, X x b]; likewise for delta and ge
      const Vec3 yh = yv + yw.cross(X), dh = dv + dw.cross(X);
      const Vec3 eh = ge.head<3>() + ge.tail<3>().cross(X);
      for (int64_t n = 0; n < N; ++n) {
        const Mat3& RA = vt.i2r[n].R;
        if (!transform_valid(vt.i2r[n], X, o.min_depth, Y)) continue;
        const Projection pr(Y, cam);
        const int64_t idx = (b * N + n) * HW + pix;
        const T* tg = p.tgt_i2r.data + 3 * idx;
        const T* w = p.w_i2r.data + 3 * idx;
        Vec3 gY = Vec3::Zero(), ga[3];
        Mat3 gRA = Mat3::Zero();
        for (int c = 0; c < 3; ++c) {
          const Vec3& a = pr.a[c];
          const Vec3 bv = -RA.transpose() * a;  // J = [b, X x b], Jd = b.X / d
          const double wc = double(w[c]), r = double(tg[c]) - pr.pi[c];
          const double yJ = bv.dot(yh), dJ = bv.dot(dh), geJ = bv.dot(eh), Jd = bv.dot(X) / d;
          double quad = -yJ * dJ;
          Vec3 gb = Vec3::Zero();
          if (has_lm) {
            const Vec3 xb = X.cross(bv);
            quad -= dlv.dot(bv.cwiseProduct(bv)) + dlw.dot(xb.cwiseProduct(xb));
            gb = -2 * wc * (dlv.cwiseProduct(bv) + dlw.cwiseProduct(xb).cross(X));
          }
          g.w_i2r.data[3 * idx + c] +=
              static_cast<T>(quad + yJ * r + geJ * Jd + ggd * Jd * r + gHdd * Jd * Jd);
          const double gr = wc * (yJ + ggd * Jd);
          g.tgt_i2r.data[3 * idx + c] += static_cast<T>(gr);
          gY -= gr * a;
          const double gJd = wc * (geJ + ggd * r + 2 * gHdd * Jd);
          gb += wc * ((r - dJ) * yh - yJ * dh + Jd * eh) + (gJd / d) * X;
          ga[c] = -(RA * gb);
          gRA -= a * gb.transpose();
        }
        gY += pr.rows_adjoint(ga, Y, cam);
        acc.i2r[n].R += gRA + gY * X.transpose();
        acc.i2r[n].t += gY;
      }
    }
  }
}

// d exp(xi) / d xi contracted with gE (row-major 4x4).
inline Vec6 exp_adjoint(const Vec6& delta, const Mat4& gE) {
  Jet<6> xi[6], E[16];
  for (int i = 0; i < 6; ++i) {
    xi[i] = Jet<6>(delta[i]);
    xi[i].d[i] = 1;
  }
  se3_exp(xi, E);
  Vec6 g = Vec6::Zero();
  for (int e = 0; e < 16; ++e)
    for (int i = 0; i < 6; ++i) g[i] += gE(e / 4, e % 4) * E[e].d[i];
  return g;
}

}  // namespace

template <typename T>
void bdpnp_backward(py::list inputs, py::array states_a, py::array systems_a, py::array steps_a, py::array ok_a,
                    py::array grad_G_a, py::array grad_G0_a, py::array gtr_a, py::array gwr_a, py::array gti_a,
                    py::array gwi_a, py::array gdamp_a, const BdpnpOptions& o) {
  const Problem<T> p = parse<T>(inputs, o);
  const int64_t B = p.B, N = p.N, H = p.H, W = p.W;
  auto states = view<T>(states_a, "states", 4);
  auto systems = view<T>(systems_a, "systems", 4);
  auto steps = view<T>(steps_a, "steps", 3);
  auto ok = view<T>(ok_a, "ok", 2);
  auto gG = view<T>(grad_G_a, "grad_G", 3);
  auto gG0 = view<T>(grad_G0_a, "grad_G0", 3, true);
  expect_shape(states, "states", {B, int64_t(o.iters) + 1, 4, 4});
  expect_shape(systems, "systems", {B, int64_t(o.iters), 6, 6});
  expect_shape(steps, "steps", {B, int64_t(o.iters), 6});
  expect_shape(ok, "ok", {B, int64_t(o.iters)});
  expect_shape(gG, "grad_G", {B, 4, 4});
  expect_shape(gG0, "grad_G0", {B, 4, 4});
  Grads<T> g;
  if (o.use_r2i) {
    g.tgt_r2i = view<T>(gtr_a, "grad_tgt_r2i", 5, true);
    g.w_r2i = view<T>(gwr_a, "grad_w_r2i", 5, true);
    expect_shape(g.tgt_r2i, "grad_tgt_r2i", {B, N, H, W, 3});
    expect_shape(g.w_r2i, "grad_w_r2i", {B, N, H, W, 3});
  }
  if (o.use_i2r) {
    g.tgt_i2r = view<T>(gti_a, "grad_tgt_i2r", 5, true);
    g.w_i2r = view<T>(gwi_a, "grad_w_i2r", 5, true);
    expect_shape(g.tgt_i2r, "grad_tgt_i2r", {B, N, H, W, 3});
    expect_shape(g.w_i2r, "grad_w_i2r", {B, N, H, W, 3});
  }
  if (p.depth_damping.size() > 0) {
    g.depth_damping = view<T>(gdamp_a, "grad_depth_damping", 3, true);
    expect_shape(g.depth_damping, "grad_depth_damping", {B, H, W});
  }
  const ItemSpace items(N, p.HW(), o);
  py::gil_scoped_release release;

  std::vector<Mat4> gGk(B);
  for (int64_t b = 0; b < B; ++b) gGk[b] = load4(gG.data + 16 * b);
  std::vector<BackwardAcc> acc(B * items.chunks_per_b, BackwardAcc(N));
  std::vector<ViewTransforms> vt(B);
  std::vector<StepAdjoint> adj(B);
  std::vector<char> active(B);
  for (int k = o.iters - 1; k >= 0; --k) {
    for (int64_t b = 0; b < B; ++b) {
      const int64_t s = b * o.iters + k;
      const Mat4 Gk = load4(states.data + 16 * (b * (o.iters + 1) + k));
      Vec6 delta;
      for (int i = 0; i < 6; ++i) delta[i] = double(steps.data[6 * s + i]);
      double xi[6], E[16];
      for (int i = 0; i < 6; ++i) xi[i] = delta[i];
      se3_exp(xi, E);
      Mat4 Em;
      for (int i = 0; i < 16; ++i) Em(i / 4, i % 4) = E[i];
      const Mat4 gE = gGk[b] * Gk.transpose();
      const Vec6 gdelta = exp_adjoint(delta, gE);
      gGk[b] = Em.transpose() * gGk[b];  // through G_{k+1} = E G_k directly
      active[b] = ok.data[s] != T(0);
      if (!active[b]) continue;
      Mat6 Hd;
      for (int i = 0; i < 36; ++i) Hd(i / 6, i % 6) = double(systems.data[36 * s + i]);
      StepAdjoint& a = adj[b];
      a.y = Eigen::LLT<Mat6>(Hd).solve(gdelta);
      a.delta = delta;
      a.dl = o.lm * a.y.cwiseProduct(delta);
      vt[b] = transforms(p, b, Gk);
    }
    parallel_for(B * items.chunks_per_b, 1, o.threads, [&](int64_t begin, int64_t end, int) {
      for (int64_t c = begin; c < end; ++c) {
        const int64_t b = c / items.chunks_per_b, j = c % items.chunks_per_b;
        acc[c].clear();
        if (!active[b]) continue;
        replay(p, o, items, b, j * kChunk, std::min(items.per_b, (j + 1) * kChunk), vt[b], adj[b], g, acc[c]);
      }
    });
    for (int64_t b = 0; b < B; ++b) {
      if (!active[b]) continue;
      const Mat4 Gk = load4(states.data + 16 * (b * (o.iters + 1) + k));
      const Mat3 RG = Gk.topLeftCorner<3, 3>();
      const Vec3 tG = Gk.topRightCorner<3, 1>();
      Mat3 gR = Mat3::Zero();
      Vec3 gt = Vec3::Zero();
      for (int64_t n = 0; n < N; ++n) {
        ViewGrad r2i, i2r;
        for (int64_t j = 0; j < items.chunks_per_b; ++j) {
          const BackwardAcc& a = acc[b * items.chunks_per_b + j];
          r2i.R += a.r2i[n].R;
          r2i.t += a.r2i[n].t;
          i2r.R += a.i2r[n].R;
          i2r.t += a.i2r[n].t;
        }
        const Mat4 Gr = load4(p.Gr.data + 16 * (b * N + n));
        const Affine Grinv = inverse(Gr);
        const Mat3 Rr = Gr.topLeftCorner<3, 3>();
        // render->image: A = G Gr^-1, R_A = R_G R_r^T, t_A = R_G (-R_r^T t_r) + t_G
        gR += r2i.R * Grinv.R.transpose() + r2i.t * Grinv.t.transpose();
        gt += r2i.t;
        // image->render: A = Gr G^-1, R_A = R_r R_G^T, t_A = -R_r R_G^T t_G + t_r
        gR += i2r.R.transpose() * Rr - tG * (i2r.t.transpose() * Rr);
        gt += -RG * (Rr.transpose() * i2r.t);
      }
      gGk[b].topLeftCorner<3, 3>() += gR;
      gGk[b].topRightCorner<3, 1>() += gt;
    }
  }
  for (int64_t b = 0; b < B; ++b) store4(gGk[b], gG0.data + 16 * b);
}

template void bdpnp_forward<float>(py::list, py::array, py::array, py::array, py::array, py::array,
                                   const BdpnpOptions&);
template void bdpnp_forward<double>(py::list, py::array, py::array, py::array, py::array, py::array,
                                    const BdpnpOptions&);
template void bdpnp_backward<float>(py::list, py::array, py::array, py::array, py::array, py::array, py::array,
                                    py::array, py::array, py::array, py::array, py::array, const BdpnpOptions&);
template void bdpnp_backward<double>(py::list, py::array, py::array, py::array, py::array, py::array, py::array,
                                     py::array, py::array, py::array, py::array, py::array, const BdpnpOptions&);

}  // namespace cir
