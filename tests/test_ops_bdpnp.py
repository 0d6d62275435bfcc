import math

import pytest
import torch

from cir.geometry import se3_inv, se3_log
from cir.ops import bdpnp, bdpnp_unchecked
from cir.testing import bdpnp_problem
from conftest import requires_native

f64 = torch.float64
BACKENDS = ["torch", pytest.param("native", marks=requires_native)]
MODES = ["both", "r2i", "i2r", "depth_as_variable"]


def for_mode(args, mode):
    """The bdpnp arguments and keywords of one test mode (a direction left out, or RGB)."""
    a = list(args)
    if mode == "r2i":
        a[6] = a[7] = a[8] = None
    if mode == "i2r":
        a[3] = a[4] = a[5] = None
    return a, {"depth_as_variable": mode == "depth_as_variable"}


def call(p, mode, backend, **kw):
    a, mode_kw = for_mode(p.args(), mode)
    return bdpnp(*a, backend=backend, **mode_kw, **kw)


def pose_error(G, G_true):
    x = se3_log(G @ se3_inv(G_true))
    return x[:, 3:].norm(dim=-1).max().item(), x[:, :3].norm(dim=-1).max().item()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode", MODES)
def test_oracle_recovers_pose(backend, mode):
    # targets made exactly from a known pose; start 15 deg and 3 cm away
    p = bdpnp_problem(B=2, N=7, H=24, W=32, rot_deg=15, trans_m=0.03, seed=1)
    rot0, trans0 = pose_error(p.G0, p.G_true)
    assert rot0 == pytest.approx(math.radians(15)) and trans0 == pytest.approx(0.03)
    G = call(p, mode, backend, iters=15)
    rot, trans = pose_error(G, p.G_true)
    assert rot < 1e-6 and trans < 1e-6, (rot, trans)


@pytest.mark.parametrize("backend", BACKENDS)
def test_oracle_with_missing_depth(backend):
    p = bdpnp_problem(B=1, N=3, H=20, W=24, holes=0.5, seed=2)
    rot, trans = pose_error(call(p, "both", backend, iters=12), p.G_true)
    assert rot < 1e-6 and trans < 1e-6


@pytest.mark.parametrize("backend", BACKENDS)
def test_fewer_steps_are_not_converged(backend):
    # a check that the oracle test can fail: one step from 15 deg is not at 1e-6
    p = bdpnp_problem(B=1, N=7, H=24, W=32, seed=1)
    rot, trans = pose_error(call(p, "both", backend, iters=1), p.G_true)
    assert rot > 1e-4 or trans > 1e-4


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_system_leaves_pose_unchanged(backend):
    p = bdpnp_problem(B=2, N=2, H=8, W=8)
    p.w_r2i.zero_()
    p.w_i2r.zero_()
    G = bdpnp(*p.args(), iters=3, backend=backend)
    assert torch.equal(G, p.G0)
    # singular without damping: Cholesky fails, the step is skipped rather than producing NaN
    G = bdpnp(*p.args(), iters=3, lm=0.0, ep=0.0, backend=backend)
    assert torch.equal(G, p.G0)
    p.invd_r.zero_()
    p.invd_i.zero_()
    G = bdpnp(*p.args(), iters=3, lm=0.0, ep=0.0, backend=backend)
    assert torch.isfinite(G).all() and torch.equal(G, p.G0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_singular_batch_element_does_not_affect_others(backend):
    p = bdpnp_problem(B=2, N=3, H=12, W=12)
    p.w_r2i[1].zero_()
    p.w_i2r[1].zero_()
    G = bdpnp(*p.args(), iters=10, lm=0.0, ep=0.0, backend=backend)
    assert torch.equal(G[1], p.G0[1])
    assert pose_error(G[:1], p.G_true[:1])[0] < 1e-6


def _with_grads(p, mode, backend, iters, seed=3):
    a = [t.clone() if t is not None else None for t in p.args()]
    g = torch.Generator().manual_seed(seed)
    for i in (5, 8):  # random non-negative weights, some exactly zero
        a[i] = a[i] * torch.rand(a[i].shape, generator=g, dtype=a[i].dtype) * (torch.rand(a[i].shape, generator=g) > 0.1)
    leaves = [0, 4, 5, 7, 8]
    for i in leaves:
        a[i].requires_grad_(True)
    a, kw = for_mode(a, mode)
    G = bdpnp(*a, iters=iters, backend=backend, **kw)
    w = torch.randn(G.shape, generator=torch.Generator().manual_seed(4), dtype=G.dtype)
    (G * w).sum().backward()
    return G.detach(), [a[i].grad if a[i] is not None else None for i in leaves]


@requires_native
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("shape", [(1, 2, 6, 7), (3, 3, 9, 5)])
def test_native_matches_torch_values_and_gradients(mode, shape):
    B, N, H, W = shape
    p = bdpnp_problem(B=B, N=N, H=H, W=W, noise=0.7, holes=0.2, seed=5)
    Gn, gn = _with_grads(p, mode, "native", iters=4)
    Gt, gt = _with_grads(p, mode, "torch", iters=4)
    assert torch.allclose(Gn, Gt, atol=1e-12)
    for a, b in zip(gn, gt):
        if b is None:
            assert a is None or bool((a == 0).all())
            continue
        assert a is not None
        assert torch.allclose(a, b, atol=1e-10 * b.abs().max().item(), rtol=1e-8)
        assert b.abs().max() > 0


@requires_native
@pytest.mark.parametrize("mode", MODES)
def test_gradcheck_native(mode):
    p = bdpnp_problem(B=1, N=2, H=4, W=5, noise=0.5, seed=6)
    a, kw = for_mode(p.args(), mode)
    idx = [i for i in (0, 4, 5, 7, 8) if a[i] is not None]
    for i in (5, 8):  # weights away from 0 so finite differences stay >= 0
        if a[i] is not None:
            a[i] = 0.5 + 0.5 * torch.rand(a[i].shape, dtype=f64)
    for i in idx:
        a[i] = a[i].clone().requires_grad_(True)

    def fn(*leaves):
        args = list(a)
        for i, leaf in zip(idx, leaves):
            args[i] = leaf
        return bdpnp(*args, iters=2, backend="native", **kw)

    assert torch.autograd.gradcheck(fn, tuple(a[i] for i in idx), eps=1e-6, atol=1e-5, rtol=1e-4)


@requires_native
def test_float32_runs_and_agrees():
    p = bdpnp_problem(B=2, N=7, H=30, W=40, dtype=torch.float32, seed=7)
    Gn = bdpnp(*p.args(), backend="native")
    Gt = bdpnp(*p.args(), backend="torch")
    assert Gn.dtype == torch.float32
    assert torch.allclose(Gn, Gt, atol=1e-4)
    assert pose_error(Gn.double(), p.G_true.double())[0] < 1e-3


@requires_native
def test_native_is_deterministic_across_thread_counts():
    p = bdpnp_problem(B=1, N=7, H=30, W=40, noise=0.5, seed=8)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        G1 = bdpnp(*p.args(), backend="native")
        torch.set_num_threads(2)
        G2 = bdpnp(*p.args(), backend="native")
    finally:
        torch.set_num_threads(old)
    assert torch.equal(G1, G2)


def _damped_case(backend, seed=9, **solver):
    p = bdpnp_problem(B=2, N=3, H=7, W=6, noise=0.7, holes=0.2, seed=seed)
    a = [t.clone() for t in p.args()]
    g = torch.Generator().manual_seed(seed)
    a[8] = a[8] * torch.rand(a[8].shape, generator=g, dtype=f64)
    damping = (torch.rand(2, 7, 6, generator=g, dtype=f64) * 1e4).requires_grad_(True)
    for i in (0, 7, 8):
        a[i].requires_grad_(True)
    G = bdpnp(*a, iters=3, depth_as_variable=True, depth_damping=damping, backend=backend, **solver)
    w = torch.randn(G.shape, generator=torch.Generator().manual_seed(1), dtype=f64)
    (G * w).sum().backward()
    return G.detach(), [a[0].grad, a[7].grad, a[8].grad, damping.grad]


@requires_native
@pytest.mark.parametrize("solver", [{}, {"lm": 1e-4, "ep": 100.0, "depth_ep": 1e-4}])
def test_depth_damping_native_matches_torch(solver):
    Gn, gn = _damped_case("native", **solver)
    Gt, gt = _damped_case("torch", **solver)
    assert torch.allclose(Gn, Gt, atol=1e-12)
    for a, b in zip(gn, gt):
        assert b.abs().max() > 0
        assert torch.allclose(a, b, atol=1e-10 * b.abs().max().item(), rtol=1e-8)


@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_damping_changes_the_solve_and_zero_changes_nothing(backend):
    p = bdpnp_problem(B=1, N=3, H=8, W=8, noise=0.5, seed=10)
    base = bdpnp(*p.args(), iters=2, depth_as_variable=True, backend=backend)
    zero = bdpnp(*p.args(), iters=2, depth_as_variable=True, depth_damping=torch.zeros(1, 8, 8, dtype=f64),
                 backend=backend)
    big = bdpnp(*p.args(), iters=2, depth_as_variable=True, depth_damping=torch.full((1, 8, 8), 1e6, dtype=f64),
                backend=backend)
    assert torch.allclose(base, zero, atol=1e-14)
    assert not torch.allclose(base, big, atol=1e-9)


@requires_native
def test_gradcheck_native_depth_damping():
    p = bdpnp_problem(B=1, N=2, H=4, W=5, noise=0.5, seed=11)
    a = list(p.args())
    damping = (0.5 + torch.rand(1, 4, 5, dtype=f64)) * 1e3
    damping.requires_grad_(True)

    def fn(d):
        return bdpnp(*a, iters=2, depth_as_variable=True, depth_damping=d, backend="native")

    assert torch.autograd.gradcheck(fn, (damping,), eps=1e-3, atol=1e-6, rtol=1e-4)


def test_depth_damping_bad_input():
    p = bdpnp_problem(B=1, N=2, H=4, W=5)
    with pytest.raises(ValueError, match="only used with depth_as_variable"):
        bdpnp(*p.args(), depth_damping=torch.zeros(1, 4, 5, dtype=f64))
    with pytest.raises(ValueError, match="depth_damping must have shape"):
        bdpnp(*p.args(), depth_as_variable=True, depth_damping=torch.zeros(1, 4, 4, dtype=f64))
    with pytest.raises(ValueError, match="depth_damping must be >= 0"):
        bdpnp(*p.args(), depth_as_variable=True, depth_damping=-torch.ones(1, 4, 5, dtype=f64))


@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_ep_damps_the_depth_unknowns_apart_from_the_pose(backend):
    p = bdpnp_problem(B=1, N=3, H=8, W=8, noise=0.5, seed=12)
    same = bdpnp(*p.args(), iters=2, ep=1e-2, depth_as_variable=True, backend=backend)
    explicit = bdpnp(*p.args(), iters=2, ep=1e-2, depth_ep=1e-2, depth_as_variable=True, backend=backend)
    apart = bdpnp(*p.args(), iters=2, ep=1e-2, depth_ep=1e6, depth_as_variable=True, backend=backend)
    assert torch.equal(same, explicit)
    assert not torch.allclose(same, apart, atol=1e-9)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="depth_ep must be >= 0"):
            bdpnp(*p.args(), depth_ep=bad, depth_as_variable=True, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_unchecked_solves_the_same_and_reports_stalled_steps(backend):
    p = bdpnp_problem(B=2, N=3, H=8, W=8, noise=0.5, seed=13)
    for mode in MODES:
        a, kw = for_mode(p.args(), mode)
        sol = bdpnp_unchecked(*a, iters=3, backend=backend, **kw)
        assert torch.equal(sol.G, bdpnp(*a, iters=3, backend=backend, **kw))
        assert sol.ok.dtype == torch.bool and sol.ok.shape == (2, 3) and bool(sol.ok.all())
    p.w_r2i[1].zero_()
    p.w_i2r[1].zero_()
    sol = bdpnp_unchecked(*p.args(), iters=3, lm=0.0, ep=0.0, backend=backend)
    assert sol.ok.tolist() == [[True] * 3, [False] * 3]
    assert torch.equal(sol.G[1], p.G0[1])


def test_unchecked_skips_only_the_value_scans():
    p = bdpnp_problem(B=1, N=2, H=4, W=5)
    w = p.w_r2i.clone()
    w[0, 0, 0, 0, 0] = -1.0
    a = list(p.args())
    a[5] = w
    with pytest.raises(ValueError, match="w_r2i must be >= 0"):
        bdpnp(*a, iters=1)
    assert bdpnp_unchecked(*a, iters=1).G.shape == (1, 4, 4)
    a[5] = w[..., :2]
    with pytest.raises(ValueError, match="w_r2i must have shape"):
        bdpnp_unchecked(*a, iters=1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_damp_before_schur_is_the_authors_order(backend):
    # Without lm the two orders solve the same system: ep I commutes with the elimination and
    # the depth-depth entries are Hdd + depth_ep + damping either way. With lm they differ
    # (the authors damp diag(H) of the pose block before eliminating, and not Hdd by lm).
    p = bdpnp_problem(B=2, N=3, H=8, W=8, noise=0.5, holes=0.2, seed=13)
    damping = torch.rand(2, 8, 8, dtype=f64, generator=torch.Generator().manual_seed(2)) * 10
    kw = dict(iters=2, depth_as_variable=True, depth_damping=damping, ep=100.0, depth_ep=1e-4)
    cir0 = bdpnp(*p.args(), lm=0.0, backend=backend, **kw)
    authors0 = bdpnp(*p.args(), lm=0.0, damp_before_schur=True, backend=backend, **kw)
    assert torch.allclose(cir0, authors0, atol=1e-12)
    cir1 = bdpnp(*p.args(), lm=0.5, backend=backend, **kw)
    authors1 = bdpnp(*p.args(), lm=0.5, damp_before_schur=True, backend=backend, **kw)
    assert not torch.allclose(cir1, authors1, atol=1e-9)
    # the native backend runs this option through the torch twin
    twin = bdpnp(*p.args(), lm=0.5, damp_before_schur=True, backend="torch", **kw)
    assert torch.equal(authors1, twin)
    # without depth_as_variable there is no Schur complement: the option changes nothing
    plain = bdpnp(*p.args(), iters=2, lm=0.5, backend=backend)
    assert torch.equal(plain, bdpnp(*p.args(), iters=2, lm=0.5, damp_before_schur=True, backend=backend))


def test_options_are_keyword_only_so_none_can_be_swapped():
    import inspect

    from cir.ops.bdpnp import _solve, bdpnp_unchecked

    p = bdpnp_problem(B=1, N=1, H=4, W=5, seed=0)
    for solve in (bdpnp, bdpnp_unchecked):
        with pytest.raises(TypeError):
            solve(*p.args(), 3)  # iters given by position
    public, private = inspect.signature(bdpnp).parameters, inspect.signature(_solve).parameters
    options = [n for n, q in public.items() if q.kind is q.KEYWORD_ONLY]
    assert len(public) - len(options) == 9
    assert all(private[n].kind is private[n].KEYWORD_ONLY and private[n].default == public[n].default
               for n in options)
