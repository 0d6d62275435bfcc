// BD-PnP: Gauss-Newton on the pose G0 of the crop camera, from dense
// correspondences in two directions (render -> image, image -> render), with
// the inverse-depth residual, optionally with each crop pixel's inverse depth
// as an extra unknown eliminated by the Schur complement.
//
// Forward: per step, one pass over pixels accumulates the 6x6 normal
// equations (no per-pixel Jacobian is stored), then a damped Cholesky solve
// and G <- exp(delta) G. Backward: the steps are replayed in reverse; each
// replay pass recomputes the per-pixel Jacobians at the saved pose and
// applies the adjoint of the assembly by hand. The residual and its Jacobian
// are written once in bdpnp_residual.h. The formulas mirror the torch twin
// (cir/ops/bdpnp.py) term by term so that the gradients match autograd.
#include <Eigen/Cholesky>
#include <Eigen/Core>
#include <Eigen/Geometry>

#include <algorithm>
#include <cmath>
#include <optional>
#include <string>
#include <vector>

#include "kernels.h"

#include "bdpnp_residual.h"
#include "buffer.h"
#include "parallel.h"
#include "se3.h"
#include "simd.h"

namespace cir {

namespace {

namespace bm = bdpnp_math;
using Vec3 = bm::Vec3<double>;
using Mat3 = bm::Mat3<double>;
using Vec6 = bm::Vec6<double>;
using Mat4 = Eigen::Matrix4d;
using Mat6 = Eigen::Matrix<double, 6, 6>;
using Affine = bm::Affine<double>;
using Camera = bm::Camera<double>;
using Point = bm::Point<double>;
using Component = bm::Component<double>;
using SchurSums = bm::SchurSums<double>;

constexpr int64_t kChunk = 256;

template <typename T>
struct Problem {
  View<T> G0, Gr, K, invd_r, tgt_r2i, w_r2i, invd_i, tgt_i2r, w_i2r;
  View<T> depth_damping;  // (B, H, W) added to each crop pixel's Schur denominator; empty = none
  bool use_r2i = false, use_i2r = false;
  int64_t B = 0, N = 0, H = 0, W = 0;
  int64_t HW() const { return H * W; }
};

// Checks one direction's inputs: targets, weights and source inverse depth come together.
void check_direction(const std::optional<py::array>& invd, const std::optional<py::array>& tgt,
                     const std::optional<py::array>& w, const char* what) {
  if (tgt.has_value() != w.has_value() || (tgt && !invd))
    throw std::invalid_argument(std::string("bdpnp: the ") + what + " direction needs its inverse depth, targets "
                                "and weights together");
}

template <typename T>
Problem<T> parse(const BdpnpInputs& in, const BdpnpOptions& o) {
  check_direction(in.invd_r, in.tgt_r2i, in.w_r2i, "render->image");
  check_direction(in.invd_i, in.tgt_i2r, in.w_i2r, "image->render");
  Problem<T> p;
  p.use_r2i = in.tgt_r2i.has_value();
  p.use_i2r = in.tgt_i2r.has_value();
  if (!p.use_r2i && !p.use_i2r) throw std::invalid_argument("bdpnp: give targets for at least one direction");
  if (o.iters < 0) throw std::invalid_argument("bdpnp: iters must be >= 0");
  p.G0 = view<T>(in.G0, "G0", 3);
  p.Gr = view<T>(in.Gr, "Gr", 4);
  p.K = view<T>(in.K, "K", 3);
  if (p.use_r2i) p.invd_r = view<T>(*in.invd_r, "invd_r", 4);
  if (p.use_i2r) p.invd_i = view<T>(*in.invd_i, "invd_i", 3);
  p.B = p.G0.dim(0);
  p.N = p.Gr.dim(1);
  p.H = p.use_i2r ? p.invd_i.dim(1) : p.invd_r.dim(2);
  p.W = p.use_i2r ? p.invd_i.dim(2) : p.invd_r.dim(3);
  const int64_t B = p.B, N = p.N, H = p.H, W = p.W;
  expect_shape(p.G0, "G0", {B, 4, 4});
  expect_shape(p.Gr, "Gr", {B, N, 4, 4});
  expect_shape(p.K, "K", {B, 3, 3});
  if (p.use_r2i) {
    expect_shape(p.invd_r, "invd_r", {B, N, H, W});
    p.tgt_r2i = view<T>(*in.tgt_r2i, "tgt_r2i", 5);
    p.w_r2i = view<T>(*in.w_r2i, "w_r2i", 5);
    expect_shape(p.tgt_r2i, "tgt_r2i", {B, N, H, W, 3});
    expect_shape(p.w_r2i, "w_r2i", {B, N, H, W, 3});
  }
  if (p.use_i2r) {
    expect_shape(p.invd_i, "invd_i", {B, H, W});
    p.tgt_i2r = view<T>(*in.tgt_i2r, "tgt_i2r", 5);
    p.w_i2r = view<T>(*in.w_i2r, "w_i2r", 5);
    expect_shape(p.tgt_i2r, "tgt_i2r", {B, N, H, W, 3});
    expect_shape(p.w_i2r, "w_i2r", {B, N, H, W, 3});
  }
  if (in.depth_damping) {
    p.depth_damping = view<T>(*in.depth_damping, "depth_damping", 3);
    expect_shape(p.depth_damping, "depth_damping", {B, H, W});
  }
  return p;
}

// A new (shape) array of T, zero-filled when asked.
template <typename T>
py::array_t<T> new_array(const std::vector<py::ssize_t>& shape, bool zero = false) {
  py::array_t<T> a(shape);
  if (zero) std::fill(a.mutable_data(), a.mutable_data() + a.size(), T(0));
  return a;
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

inline Mat3 rotation(const Mat4& G) { return G.topLeftCorner<3, 3>(); }
inline Vec3 translation(const Mat4& G) { return G.topRightCorner<3, 1>(); }

// exp(delta) as a 4x4 matrix.
inline Mat4 exp_matrix(const Vec6& delta) {
  double xi[6], E[16];
  for (int i = 0; i < 6; ++i) xi[i] = delta[i];
  se3_exp(xi, E);
  Mat4 Em;
  for (int i = 0; i < 16; ++i) Em(i / 4, i % 4) = E[i];
  return Em;
}

// Normal equations of a block of n residual rows stored by column:
// J[i * stride + k] (i < 6), Jw = weight * J, rw = weight * residual.
// H (row-major 6x6, upper triangle) += Jw J^T, g += J rw.
CIR_CLONES void accumulate_normal_equations(const double* J, const double* Jw, const double* rw, int n, int stride,
                                            double* H, double* g) {
  for (int i = 0; i < 6; ++i) {
    const double* wi = Jw + i * stride;
    for (int j = i; j < 6; ++j) {
      const double* cj = J + j * stride;
      double s = 0;
#pragma omp simd reduction(+ : s)
      for (int k = 0; k < n; ++k) s += wi[k] * cj[k];
      H[6 * i + j] += s;
    }
    const double* ci = J + i * stride;
    double s = 0;
#pragma omp simd reduction(+ : s)
    for (int k = 0; k < n; ++k) s += ci[k] * rw[k];
    g[i] += s;
  }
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
  template <typename T>
  explicit ItemSpace(const Problem<T>& p) {
    n_r2i = p.use_r2i ? p.N * p.HW() : 0;
    n_i2r = p.use_i2r ? p.HW() : 0;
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
  const Affine Ginv = bm::inverse(rotation(G), translation(G));
  for (int64_t n = 0; n < p.N; ++n) {
    const Mat4 Gr = load4(p.Gr.data + 16 * (b * p.N + n));
    v.r2i.push_back(bm::compose(rotation(G), translation(G), bm::inverse(rotation(Gr), translation(Gr))));
    v.i2r.push_back(bm::compose(rotation(Gr), translation(Gr), Ginv));
  }
  return v;
}

// One batch element at one pose: the traversal of its residuals, shared by
// the assembly, the Schur sums and the backward replay.
template <typename T>
struct Element {
  const Problem<T>& p;
  const BdpnpOptions& o;
  const ViewTransforms& vt;
  int64_t b;
  Camera cam;

  Element(const Problem<T>& p_, const BdpnpOptions& o_, const ViewTransforms& vt_, int64_t b_)
      : p(p_), o(o_), vt(vt_), b(b_) {
    const T* k = p.K.data + 9 * b;
    cam = {double(k[0]), double(k[4]), double(k[2]), double(k[5])};
  }

  // Render item `it` (< N*HW): fn(point, n, idx) where the render has depth and the crop camera sees it.
  template <typename Fn>
  void render_point(int64_t it, Fn&& fn) const {
    const int64_t HW = p.HW(), n = it / HW, pix = it % HW, idx = (b * p.N + n) * HW + pix;
    Point pt;
    pt.d = p.invd_r.data[idx];
    if (!(pt.d > 0)) return;
    pt.X = cam.lift(pix, p.W, pt.d);
    if (bm::observe(vt.r2i[n], cam, o.min_depth, pt)) fn(pt, n, idx);
  }

  // Crop pixel `pix` lifted; false where the crop has no depth.
  bool crop_point(int64_t pix, Point& pt) const {
    pt.d = p.invd_i.data[b * p.HW() + pix];
    if (!(pt.d > 0)) return false;
    pt.X = cam.lift(pix, p.W, pt.d);
    return true;
  }

  // fn(point, n, idx) for each render n that sees the lifted crop point.
  template <typename Fn>
  void crop_views(int64_t pix, const Point& lifted, Fn&& fn) const {
    Point pt = lifted;
    for (int64_t n = 0; n < p.N; ++n)
      if (bm::observe(vt.i2r[n], cam, o.min_depth, pt)) fn(pt, n, (b * p.N + n) * p.HW() + pix);
  }

  // fn(c, w_c, tgt_c) for the components of element idx: the weighted ones, or all
  // (the backward needs the weight gradient of zero weights too).
  template <typename Fn>
  static void components(const View<T>& tgt, const View<T>& w, int64_t idx, bool weighted_only, Fn&& fn) {
    const T* tg = tgt.data + 3 * idx;
    const T* wc = w.data + 3 * idx;
    for (int c = 0; c < 3; ++c)
      if (!weighted_only || wc[c] != T(0)) fn(c, double(wc[c]), double(tg[c]));
  }

  SchurSums schur_sums(int64_t pix, const Point& lifted) const {
    SchurSums s;
    crop_views(pix, lifted, [&](const Point& pt, int64_t n, int64_t idx) {
      components(p.tgt_i2r, p.w_i2r, idx, true, [&](int c, double w, double tgt) {
        s.add(bm::i2r_component(pt, vt.i2r[n].R, c, w, tgt), pt.X);
      });
    });
    return s;
  }

  // D of a crop pixel's Schur complement: its damped depth-depth entry.
  double schur_denominator(const SchurSums& sc, int64_t pix) const {
    const double eta = p.depth_damping.size() > 0 ? double(p.depth_damping.data[b * p.HW() + pix]) : 0.0;
    return sc.Hdd * (1 + o.lm) + o.depth_ep + eta;
  }
};

template <typename T>
void assemble(const Element<T>& E, const ItemSpace& items, int64_t begin, int64_t end, Accumulator& acc) {
  RowBlock& rows = RowBlock::for_thread(acc);
  const Problem<T>& p = E.p;
  const bool dav = E.o.depth_as_variable;
  for (int64_t it = begin; it < end; ++it) {
    if (it < items.n_r2i) {
      E.render_point(it, [&](const Point& pt, int64_t, int64_t idx) {
        E.components(p.tgt_r2i, p.w_r2i, idx, true, [&](int c, double w, double tgt) {
          const Component k = bm::r2i_component(pt, c, w, tgt);
          rows.add(k.J(pt.Y), k.w, k.r);
        });
      });
      continue;
    }
    const int64_t pix = it - items.n_r2i;
    Point lifted;
    if (!E.crop_point(pix, lifted)) continue;
    SchurSums sc;  // with depth_as_variable, summed in the same pass as the rows
    E.crop_views(pix, lifted, [&](const Point& pt, int64_t n, int64_t idx) {
      E.components(p.tgt_i2r, p.w_i2r, idx, true, [&](int c, double w, double tgt) {
        const Component k = bm::i2r_component(pt, E.vt.i2r[n].R, c, w, tgt);
        rows.add(k.J(pt.X), k.w, k.r);
        if (dav) sc.add(k, pt.X);
      });
    });
    if (!dav) continue;
    // eliminate the pixel's inverse depth: H -= e e^T / D, g -= e gd / D
    const double D = E.schur_denominator(sc, pix);
    if (D > 0) {
      for (int i = 0; i < 6; ++i)
        for (int j = i; j < 6; ++j) acc.H(i, j) -= sc.e[i] * sc.e[j] / D;
      acc.g -= sc.e * (sc.gd / D);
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

// The trace's arrays, checked against the problem.
template <typename T>
struct TraceViews {
  View<T> states, systems, steps;
  View<bool> ok;
  TraceViews(const BdpnpTrace& t, int64_t B, int iters, bool writable) {
    states = view<T>(t.states, "states", 4, writable);
    systems = view<T>(t.systems, "systems", 4, writable);
    steps = view<T>(t.steps, "steps", 3, writable);
    ok = view<bool>(t.ok, "ok", 2, writable);
    expect_shape(states, "states", {B, int64_t(iters) + 1, 4, 4});
    expect_shape(systems, "systems", {B, int64_t(iters), 6, 6});
    expect_shape(steps, "steps", {B, int64_t(iters), 6});
    expect_shape(ok, "ok", {B, int64_t(iters)});
  }
};

}  // namespace

template <typename T>
BdpnpTrace bdpnp_forward(const BdpnpInputs& inputs, const BdpnpOptions& o) {
  const Problem<T> p = parse<T>(inputs, o);
  const int64_t B = p.B;
  const py::ssize_t iters = o.iters;
  BdpnpTrace trace{new_array<T>({B, 4, 4}), new_array<T>({B, iters + 1, 4, 4}), new_array<T>({B, iters, 6, 6}),
                   new_array<T>({B, iters, 6}), py::array_t<bool>(std::vector<py::ssize_t>{B, iters})};
  auto Gout = view<T>(trace.G, "G", 3, true);
  TraceViews<T> t(trace, B, o.iters, true);
  const ItemSpace items(p);
  py::gil_scoped_release release;

  std::vector<Mat4> G(B);
  for (int64_t b = 0; b < B; ++b) {
    G[b] = load4(p.G0.data + 16 * b);
    store4(G[b], t.states.data + 16 * (b * (o.iters + 1)));
  }
  std::vector<Accumulator> acc(B * items.chunks_per_b);
  std::vector<ViewTransforms> vt(B);
  for (int k = 0; k < o.iters; ++k) {
    for (int64_t b = 0; b < B; ++b) vt[b] = transforms(p, b, G[b]);
    parallel_for(B * items.chunks_per_b, 1, o.threads, [&](int64_t begin, int64_t end, int) {
      for (int64_t c = begin; c < end; ++c) {
        const int64_t b = c / items.chunks_per_b, j = c % items.chunks_per_b;
        acc[c] = Accumulator();
        assemble(Element<T>(p, o, vt[b], b), items, j * kChunk, std::min(items.per_b, (j + 1) * kChunk), acc[c]);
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
        for (int j = 0; j < 6; ++j) t.systems.data[36 * s + 6 * i + j] = static_cast<T>(Hd(i, j));
      for (int i = 0; i < 6; ++i) t.steps.data[6 * s + i] = static_cast<T>(delta[i]);
      t.ok.data[s] = good;
      G[b] = exp_matrix(delta) * G[b];
      store4(G[b], t.states.data + 16 * (b * (o.iters + 1) + k + 1));
    }
  }
  for (int64_t b = 0; b < B; ++b) store4(G[b], Gout.data + 16 * b);
  return trace;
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

// Adjoint of assemble() for items [begin, end) of one element, dL/d(H, g) given by adj.
// Flattened and cloned for x86-64-v3, not contracted: the baseline code's values, as fast
// as the replay before the residual was shared with assemble().
template <typename T>
CIR_FLATTEN CIR_CLONES CIR_NO_CONTRACT void replay(const Element<T>& E, const ItemSpace& items, int64_t begin, int64_t end, const StepAdjoint& adj,
            Grads<T>& g, BackwardAcc& acc) {
  const Problem<T>& p = E.p;
  const BdpnpOptions& o = E.o;
  const Camera& cam = E.cam;
  const int64_t HW = p.HW();
  const Vec6& y = adj.y;
  const Vec3 yv = y.head<3>(), yw = y.tail<3>(), dv = adj.delta.head<3>(), dw = adj.delta.tail<3>();
  const Vec3 dlv = adj.dl.head<3>(), dlw = adj.dl.tail<3>();
  const bool has_lm = o.lm != 0;
  for (int64_t it = begin; it < end; ++it) {
    if (it < items.n_r2i) {
      E.render_point(it, [&](const Point& pt, int64_t n, int64_t idx) {
        const Vec3& X = pt.X;
        const Vec3& Y = pt.Y;
        // y.J = a.(y_v + y_w x Y) for J = [a, Y x a]: 3-vectors shared by the three rows
        const Vec3 yt = yv + yw.cross(Y), dt = dv + dw.cross(Y);
        Vec3 gY = Vec3::Zero();  // dL/dY, the observed point
        Vec3 P = Vec3::Zero(), Q = Vec3::Zero();  // sums of a_c that the cross terms of dL/dY need
        Vec3 ga[3];  // dL/da_c, the projection rows
        E.components(p.tgt_r2i, p.w_r2i, idx, false, [&](int c, double w, double tgt) {
          const Component k = bm::r2i_component(pt, c, w, tgt);
          const Vec3& a = k.u;
          const double wc = k.w, r = k.r;
          const double yJ = a.dot(yt), dJ = a.dot(dt);
          double quad = -yJ * dJ;  // J^T M J
          ga[c].setZero();
          if (has_lm) {
            const Vec3 b = Y.cross(a), sb = dlw.cwiseProduct(b);
            quad -= dlv.dot(a.cwiseProduct(a)) + dlw.dot(b.cwiseProduct(b));
            ga[c] = -2 * wc * (dlv.cwiseProduct(a) + sb.cross(Y));  // of a in the lm diagonal
            gY -= 2 * wc * a.cross(sb);                               // of Y in the lm diagonal
          }
          g.w_r2i.data[3 * idx + c] += static_cast<T>(quad + yJ * r);  // of w_c in H and g
          const double gr = wc * yJ;  // dL/dr_c
          const double c1 = wc * (r - dJ);
          g.tgt_r2i.data[3 * idx + c] += static_cast<T>(gr);  // of tgt_c through r_c
          gY -= gr * a;                                         // of Y through r_c = tgt_c - pi_c(Y)
          ga[c] += c1 * yt - gr * dt;                           // of a in J = [a, Y x a]
          P += c1 * a;
          Q += gr * a;
        });
        gY += P.cross(yw) - Q.cross(dw);  // of Y in J = [a, Y x a]
        gY += pt.pr.rows_adjoint(ga, Y, cam);  // of Y through a_c = d pi_c / dY
        acc.r2i[n].R += gY * X.transpose();  // of R_A in Y = R_A X + t_A
        acc.r2i[n].t += gY;                  // of t_A
      });
      continue;
    }
    const int64_t pix = it - items.n_r2i;
    Point lifted;
    if (!E.crop_point(pix, lifted)) continue;
    const Vec3& X = lifted.X;
    const double d = lifted.d;
    // adjoint coefficients of the Schur elimination, from the pixel's forward sums
    double ggd = 0;   // dL/dgd
    double gHdd = 0;  // dL/dHdd
    Vec6 ge = Vec6::Zero();  // dL/de
    if (o.depth_as_variable) {
      const SchurSums sc = E.schur_sums(pix, lifted);
      const double D = E.schur_denominator(sc, pix);
      if (D > 0) {
        const double eMe = adj.quad(sc.e), ye = y.dot(sc.e);
        ge = -(adj.sym(sc.e) + y * sc.gd) / D;  // of e in H -= e e^T / D, g -= e gd / D
        ggd = -ye / D;                          // of gd in g -= e gd / D
        const double gD = (eMe + ye * sc.gd) / (D * D);  // of D in both
        gHdd = gD * (1 + o.lm);                          // of Hdd in D = Hdd (1 + lm) + ...
        if (g.depth_damping.size() > 0) g.depth_damping.data[E.b * HW + pix] += static_cast<T>(gD);  // of eta in D
      }
    }
    // y.J = b.(y_v + y_w x X) for J = [b, X x b]; likewise for delta and ge
    const Vec3 yh = yv + yw.cross(X), dh = dv + dw.cross(X);
    const Vec3 eh = ge.head<3>() + ge.tail<3>().cross(X);
    E.crop_views(pix, lifted, [&](const Point& pt, int64_t n, int64_t idx) {
      const Mat3& RA = E.vt.i2r[n].R;
      Vec3 gY = Vec3::Zero();  // dL/dY, the observed point
      Vec3 ga[3];              // dL/da_c, the projection rows
      Mat3 gRA = Mat3::Zero();  // dL/dR_A through b = -R_A^T a
      E.components(p.tgt_i2r, p.w_i2r, idx, false, [&](int c, double w, double tgt) {
        const Component k = bm::i2r_component(pt, RA, c, w, tgt);
        const Vec3& a = pt.pr.a[c];
        const Vec3& bv = k.u;  // J = [b, X x b], Jd = b.X / d
        const double wc = k.w, r = k.r, Jd = k.Jd;
        const double yJ = bv.dot(yh), dJ = bv.dot(dh), geJ = bv.dot(eh);
        double quad = -yJ * dJ;
        Vec3 gb = Vec3::Zero();  // dL/db
        if (has_lm) {
          const Vec3 xb = X.cross(bv);
          quad -= dlv.dot(bv.cwiseProduct(bv)) + dlw.dot(xb.cwiseProduct(xb));
          gb = -2 * wc * (dlv.cwiseProduct(bv) + dlw.cwiseProduct(xb).cross(X));  // of b in the lm diagonal
        }
        // of w_c in H, g and the Schur sums e, gd, Hdd
        g.w_i2r.data[3 * idx + c] += static_cast<T>(quad + yJ * r + geJ * Jd + ggd * Jd * r + gHdd * Jd * Jd);
        const double gr = wc * (yJ + ggd * Jd);  // dL/dr_c
        g.tgt_i2r.data[3 * idx + c] += static_cast<T>(gr);  // of tgt_c through r_c
        gY -= gr * a;                                         // of Y through r_c = tgt_c - pi_c(Y)
        const double gJd = wc * (geJ + ggd * r + 2 * gHdd * Jd);  // dL/dJd
        gb += wc * ((r - dJ) * yh - yJ * dh + Jd * eh) + (gJd / d) * X;  // of b in J and in Jd = b.X / d
        ga[c] = -(RA * gb);        // of a_c through b = -R_A^T a_c
        gRA -= a * gb.transpose();  // of R_A through b = -R_A^T a_c
      });
      gY += pt.pr.rows_adjoint(ga, pt.Y, cam);  // of Y through a_c = d pi_c / dY
      acc.i2r[n].R += gRA + gY * X.transpose();  // of R_A, also in Y = R_A X + t_A
      acc.i2r[n].t += gY;                        // of t_A
    });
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
BdpnpGrads bdpnp_backward(const BdpnpInputs& inputs, const BdpnpOptions& o, const BdpnpTrace& trace,
                          py::array grad_G_a) {
  const Problem<T> p = parse<T>(inputs, o);
  const int64_t B = p.B, N = p.N, H = p.H, W = p.W;
  const TraceViews<T> t(trace, B, o.iters, false);
  auto gG = view<T>(grad_G_a, "grad_G", 3);
  expect_shape(gG, "grad_G", {B, 4, 4});
  BdpnpGrads out;
  out.G0 = new_array<T>({B, 4, 4});
  Grads<T> g;
  if (p.use_r2i) {
    out.tgt_r2i = new_array<T>({B, N, H, W, 3}, true);
    out.w_r2i = new_array<T>({B, N, H, W, 3}, true);
    g.tgt_r2i = view<T>(*out.tgt_r2i, "grad_tgt_r2i", 5, true);
    g.w_r2i = view<T>(*out.w_r2i, "grad_w_r2i", 5, true);
  }
  if (p.use_i2r) {
    out.tgt_i2r = new_array<T>({B, N, H, W, 3}, true);
    out.w_i2r = new_array<T>({B, N, H, W, 3}, true);
    g.tgt_i2r = view<T>(*out.tgt_i2r, "grad_tgt_i2r", 5, true);
    g.w_i2r = view<T>(*out.w_i2r, "grad_w_i2r", 5, true);
  }
  if (inputs.depth_damping) {
    out.depth_damping = new_array<T>({B, H, W}, true);
    g.depth_damping = view<T>(*out.depth_damping, "grad_depth_damping", 3, true);
  }
  auto gG0 = view<T>(out.G0, "grad_G0", 3, true);
  const ItemSpace items(p);
  py::gil_scoped_release release;

  std::vector<Mat4> gGk(B);  // dL/dG_{k+1}, then dL/dG_k
  for (int64_t b = 0; b < B; ++b) gGk[b] = load4(gG.data + 16 * b);
  std::vector<BackwardAcc> acc(B * items.chunks_per_b, BackwardAcc(N));
  std::vector<ViewTransforms> vt(B);
  std::vector<StepAdjoint> adj(B);
  std::vector<char> active(B);
  for (int k = o.iters - 1; k >= 0; --k) {
    for (int64_t b = 0; b < B; ++b) {
      const int64_t s = b * o.iters + k;
      const Mat4 Gk = load4(t.states.data + 16 * (b * (o.iters + 1) + k));
      Vec6 delta;
      for (int i = 0; i < 6; ++i) delta[i] = double(t.steps.data[6 * s + i]);
      const Mat4 gE = gGk[b] * Gk.transpose();     // of E = exp(delta) in G_{k+1} = E G_k
      const Vec6 gdelta = exp_adjoint(delta, gE);  // of delta through E
      gGk[b] = exp_matrix(delta).transpose() * gGk[b];  // of G_k in G_{k+1} = E G_k directly
      active[b] = t.ok.data[s];
      if (!active[b]) continue;
      Mat6 Hd;
      for (int i = 0; i < 36; ++i) Hd(i / 6, i % 6) = double(t.systems.data[36 * s + i]);
      StepAdjoint& a = adj[b];
      a.y = Eigen::LLT<Mat6>(Hd).solve(gdelta);  // of g in delta = Hd^-1 g
      a.delta = delta;
      a.dl = o.lm * a.y.cwiseProduct(delta);
      vt[b] = transforms(p, b, Gk);
    }
    parallel_for(B * items.chunks_per_b, 1, o.threads, [&](int64_t begin, int64_t end, int) {
      for (int64_t c = begin; c < end; ++c) {
        const int64_t b = c / items.chunks_per_b, j = c % items.chunks_per_b;
        acc[c].clear();
        if (!active[b]) continue;
        replay(Element<T>(p, o, vt[b], b), items, j * kChunk, std::min(items.per_b, (j + 1) * kChunk), adj[b], g,
               acc[c]);
      }
    });
    for (int64_t b = 0; b < B; ++b) {
      if (!active[b]) continue;
      const Mat4 Gk = load4(t.states.data + 16 * (b * (o.iters + 1) + k));
      const Mat3 RG = rotation(Gk);
      const Vec3 tG = translation(Gk);
      Mat3 gR = Mat3::Zero();  // of R_G through the view transforms
      Vec3 gt = Vec3::Zero();  // of t_G through the view transforms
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
        const Affine Grinv = bm::inverse(rotation(Gr), translation(Gr));
        const Mat3 Rr = rotation(Gr);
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
  return out;
}

template BdpnpTrace bdpnp_forward<float>(const BdpnpInputs&, const BdpnpOptions&);
template BdpnpTrace bdpnp_forward<double>(const BdpnpInputs&, const BdpnpOptions&);
template BdpnpGrads bdpnp_backward<float>(const BdpnpInputs&, const BdpnpOptions&, const BdpnpTrace&, py::array);
template BdpnpGrads bdpnp_backward<double>(const BdpnpInputs&, const BdpnpOptions&, const BdpnpTrace&, py::array);

}  // namespace cir
