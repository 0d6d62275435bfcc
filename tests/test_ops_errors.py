"""Bad input to the ops: always a clear Python exception, never a crash."""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cir
from cir.ops import CorrPyramid, backends, bdpnp, bilinear_sample
from cir.testing import bdpnp_problem
from conftest import requires_native

f64 = torch.float64
TESTS = Path(__file__).resolve().parent


def test_backends_report_what_runs():
    image, coords = torch.rand(1, 1, 4, 4), torch.rand(1, 2, 2, 2) * 3
    try:
        bilinear_sample(image, coords, backend="native")
        ran = True
    except RuntimeError:
        ran = False
    assert backends() == {"native": ran, "torch": True}


@pytest.mark.parametrize("ci", ["true", ""])
def test_requires_native_is_an_error_in_ci(tmp_path, ci):
    # a native test in a run without the extension: skipped on a developer's machine, an error in CI
    (tmp_path / "test_probe.py").write_text("from conftest import requires_native\n\n"
                                            "@requires_native\ndef test_probe():\n    pass\n")
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["cir._native"] = None  # make the extension unimportable
        import pytest
        sys.exit(pytest.main(["-q", "-p", "no:cacheprovider", "-p", "conftest", "--rootdir", {str(tmp_path)!r},
                              {str(tmp_path / "test_probe.py")!r}]))
        """
    )
    env = {**os.environ, "CI": ci, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    if ci:
        assert res.returncode != 0 and "1 error" in res.stdout and "CI=true requires it" in res.stdout, res.stdout
    else:
        assert res.returncode == 0 and "1 skipped" in res.stdout, res.stdout


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend must be one of"):
        bilinear_sample(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 1, 2), backend="cuda")


@pytest.mark.parametrize(
    "image, coords, match",
    [
        (torch.zeros(1, 2, 2), torch.zeros(1, 1, 1, 2), "image must have shape"),
        (torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 1, 3), "coords must have shape"),
        (torch.zeros(2, 1, 2, 2), torch.zeros(1, 1, 1, 2), "B=2"),
        (torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 1, 2, dtype=f64), "dtype"),
        (torch.zeros(1, 1, 2, 2, dtype=torch.int32), torch.zeros(1, 1, 1, 2), "float32 or float64"),
        (torch.zeros(1, 1, 1, 5), torch.zeros(1, 1, 1, 2), "at least 2x2"),
        (torch.zeros(1, 1, 2, 2), torch.full((1, 1, 1, 2), float("nan")), "NaN"),
        ("not a tensor", torch.zeros(1, 1, 1, 2), "torch.Tensor"),
    ],
)
def test_bilinear_bad_input(image, coords, match):
    for backend in ("torch", "auto"):
        with pytest.raises((ValueError, TypeError), match=match):
            bilinear_sample(image, coords, backend=backend)


def test_native_rejects_non_cpu_tensors():
    # the meta device stands in for CUDA (no GPU here); the check is on device type
    image = torch.zeros(1, 1, 4, 4, device="meta")
    coords = torch.zeros(1, 2, 2, 2, device="meta")
    with pytest.raises(ValueError, match="CPU tensors only"):
        bilinear_sample(image, coords, backend="native")
    f = torch.zeros(1, 2, 8, 8, device="meta")
    with pytest.raises(ValueError, match="CPU tensors only"):
        CorrPyramid(f, f, num_levels=2, backend="native")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_native_rejects_cuda_tensors():
    image = torch.zeros(1, 1, 4, 4, device="cuda")
    with pytest.raises(ValueError, match="CPU tensors only"):
        bilinear_sample(image, torch.zeros(1, 2, 2, 2, device="cuda"), backend="native")


def test_mismatched_devices():
    with pytest.raises(ValueError, match="device"):
        bilinear_sample(torch.zeros(1, 1, 4, 4), torch.zeros(1, 2, 2, 2, device="meta"))


def test_corr_bad_input():
    f = torch.randn(1, 4, 8, 8)
    with pytest.raises(ValueError, match="fmap2 must have shape"):
        CorrPyramid(f, torch.randn(1, 3, 8, 8))
    with pytest.raises(ValueError, match="too small"):
        CorrPyramid(f, f, num_levels=4)
    with pytest.raises(ValueError, match="mode"):
        CorrPyramid(f, f, num_levels=2, mode="sparse")
    with pytest.raises(ValueError, match="radius"):
        CorrPyramid(f, f, num_levels=2, radius=-1)
    pyr = CorrPyramid(f, f, num_levels=2)
    with pytest.raises(ValueError, match="coords must have shape"):
        pyr(torch.zeros(1, 8, 7, 2))
    with pytest.raises(TypeError, match="coords must be"):
        pyr(torch.zeros(1, 8, 8, 2, dtype=f64))
    with pytest.raises(ValueError, match="NaN"):
        pyr(torch.full((1, 8, 8, 2), float("inf")))


def test_bdpnp_bad_input():
    p = bdpnp_problem(B=1, N=2, H=4, W=5)
    args = list(p.args())

    def with_arg(i, value, **kw):
        a = list(args)
        a[i] = value
        return bdpnp(*a, iters=1, **kw)

    with pytest.raises(ValueError, match="G0 must have shape"):
        with_arg(0, torch.eye(4, dtype=f64))
    with pytest.raises(ValueError, match="Gr must have shape"):
        with_arg(1, p.Gr[:, :, :3])
    with pytest.raises(ValueError, match="tgt_r2i must have shape"):
        with_arg(4, p.tgt_r2i[..., :2])
    with pytest.raises(TypeError, match="dtype"):
        with_arg(5, p.w_r2i.float())
    w = p.w_i2r.clone()
    w[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="w_i2r contains NaN"):
        with_arg(8, w)
    with pytest.raises(ValueError, match="w_r2i must be >= 0"):
        with_arg(5, -p.w_r2i)
    K = p.K.clone()
    K[0, 0, 0] = 0
    with pytest.raises(ValueError, match="focal"):
        with_arg(2, K)
    with pytest.raises(ValueError, match="iters"):
        bdpnp(*args, iters=-1)
    with pytest.raises(ValueError, match="at least one direction"):
        bdpnp(args[0], args[1], args[2], None, None, None, None, None, None)
    with pytest.raises(ValueError, match="needs invd_r, tgt_r2i and w_r2i together"):
        with_arg(5, None)
    with pytest.raises(ValueError, match="depth_as_variable needs"):
        bdpnp(*args[:6], None, None, None, depth_as_variable=True)


@requires_native
def test_non_contiguous_inputs_give_the_same_result():
    image = torch.randn(2, 3, 8, 9, dtype=f64)
    coords = torch.rand(2, 5, 4, 2, dtype=f64) * 8
    image_nc = image.transpose(2, 3).contiguous().transpose(2, 3)
    coords_nc = coords.transpose(1, 2).contiguous().transpose(1, 2)
    assert not image_nc.is_contiguous() and not coords_nc.is_contiguous()
    assert torch.equal(bilinear_sample(image_nc, coords_nc, backend="native"),
                       bilinear_sample(image, coords, backend="native"))
    p = bdpnp_problem(B=1, N=2, H=6, W=5)
    a = list(p.args())
    a[4] = a[4].transpose(2, 3).contiguous().transpose(2, 3)
    assert not a[4].is_contiguous()
    assert torch.equal(bdpnp(*a, backend="native"), bdpnp(*p.args(), backend="native"))


@requires_native
def test_raw_native_module_validates_buffers():
    from cir import _native

    out = np.zeros((1, 1, 2, 2), np.float32)
    image = np.zeros((1, 1, 4, 4), np.float32)
    coords = np.zeros((1, 2, 2, 2), np.float32)

    def bilinear(image=image, coords=coords, out=out):
        return _native.bilinear_forward(image=image, coords=coords, out=out, threads=1)

    with pytest.raises(ValueError, match="C-contiguous"):
        bilinear(image=image[:, :, ::2, ::2])
    with pytest.raises(ValueError, match="dtype"):
        bilinear(coords=coords.astype(np.float64))
    with pytest.raises(ValueError, match="out: expected shape"):
        bilinear(out=np.zeros((1, 1, 3, 2), np.float32))
    with pytest.raises(ValueError, match="float32 or float64"):
        bilinear(image=image.astype(np.int32))
    with pytest.raises(ValueError, match="writable"):
        ro = out.copy()
        ro.setflags(write=False)
        bilinear(out=ro)
    corr_out = np.zeros((1, 2, 2, 9), np.float32)  # (B, H1, W1, K*K): channels-last
    with pytest.raises(ValueError, match="radius"):
        _native.corr_lookup_forward(levels=[np.zeros((4, 2, 2), np.float32)], coords=coords, out=corr_out, radius=99,
                                    threads=1)
    with pytest.raises(ValueError, match="levels\\[0\\]"):
        _native.corr_lookup_forward(levels=[np.zeros((3, 2, 2), np.float32)], coords=coords, out=corr_out, radius=1,
                                    threads=1)
    G = np.eye(4)[None]
    inputs = _native.BdpnpInputs(G0=G, Gr=G[:, None], K=np.eye(3)[None])
    options = _native.BdpnpOptions(iters=1, lm=1e-4, ep=1e-4, depth_ep=1e-4, min_depth=0.05, depth_as_variable=False,
                                   threads=1)
    with pytest.raises(ValueError, match="at least one direction"):
        _native.bdpnp_forward(inputs=inputs, options=options)
    inputs.tgt_r2i = np.zeros((1, 1, 2, 2, 3))
    with pytest.raises(ValueError, match="render->image direction needs"):
        _native.bdpnp_forward(inputs=inputs, options=options)


@requires_native
def test_native_binding_takes_arguments_by_name_only():
    from cir import _native

    G, K, invd = np.eye(4)[None], np.eye(3)[None], np.ones((1, 1, 2, 2))
    t = np.zeros((1, 1, 2, 2, 3))
    with pytest.raises(AttributeError, match="tgt_r2"):  # misspelt field
        _native.BdpnpInputs(G0=G, Gr=G[:, None], K=K, invd_r=invd, tgt_r2=t, w_r2i=t)
    with pytest.raises(TypeError, match="missing keyword G0"):
        _native.BdpnpInputs(Gr=G[:, None], K=K, invd_r=invd, tgt_r2i=t, w_r2i=t)
    with pytest.raises(TypeError):  # positional
        _native.BdpnpInputs(G, G[:, None], K)
    inputs = _native.BdpnpInputs(G0=G, Gr=G[:, None], K=K, invd_r=invd, tgt_r2i=t, w_r2i=t)
    with pytest.raises(AttributeError):
        inputs.tgt_r2 = t
    assert inputs.tgt_i2r is None and inputs.tgt_r2i.shape == t.shape
    with pytest.raises(TypeError, match="missing keyword threads"):
        _native.BdpnpOptions(iters=1, lm=1e-4, ep=1e-4, depth_ep=1e-4, min_depth=0.05, depth_as_variable=False)
    options = _native.BdpnpOptions(iters=2, lm=1e-4, ep=1e-4, depth_ep=1e-4, min_depth=0.05, depth_as_variable=False,
                                   threads=1)
    with pytest.raises(AttributeError):
        options.itres = 3
    with pytest.raises(TypeError):
        _native.bdpnp_forward(inputs, options)
    trace = _native.bdpnp_forward(inputs=inputs, options=options)
    assert trace.G.shape == (1, 4, 4) and trace.ok.dtype == np.bool_ and trace.ok.shape == (1, 2)
    grads = _native.bdpnp_backward(inputs=inputs, options=options, trace=trace, grad_G=np.ones((1, 4, 4)))
    assert grads.tgt_r2i.shape == t.shape and grads.tgt_i2r is None and grads.depth_damping is None
    image, coords = np.zeros((1, 1, 4, 4)), np.zeros((1, 2, 2, 2))
    with pytest.raises(TypeError):
        _native.bilinear_forward(image, coords, np.zeros((1, 1, 2, 2)), 1)


def test_missing_extension_falls_back_with_one_warning():
    code = textwrap.dedent(
        """
        import sys, warnings
        sys.modules["cir._native"] = None  # make the extension unimportable
        import torch, cir
        assert cir.ops.backends() == {"native": False, "torch": True}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            img, c = torch.rand(1, 1, 4, 4), torch.rand(1, 2, 2, 2)
            a = cir.ops.bilinear_sample(img, c)
            b = cir.ops.bilinear_sample(img, c)
        assert sum("native extension not available" in str(w.message) for w in caught) == 1, caught
        try:
            cir.ops.bilinear_sample(img, c, backend="native")
        except RuntimeError as e:
            assert "backend='torch'" in str(e)
        else:
            raise AssertionError("backend='native' without the extension must raise")
        print("ok")
        """
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


# ------------------------------------------------------------------ fuzzing

dims = st.integers(min_value=0, max_value=6)
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(b=dims, c=dims, h=dims, w=dims, ho=dims, wo=dims, cb=dims, last=st.integers(1, 3),
       backend=st.sampled_from(["auto", "torch"]))
def test_fuzz_bilinear_shapes(b, c, h, w, ho, wo, cb, last, backend):
    image = torch.randn(b, c, h, w)
    coords = torch.rand(cb, ho, wo, last) * 10 - 2
    ok = cb == b and last == 2 and h >= 2 and w >= 2
    if not ok:
        with pytest.raises((ValueError, TypeError)):
            bilinear_sample(image, coords, backend=backend)
        return
    out = bilinear_sample(image, coords, backend=backend)
    assert out.shape == (b, c, ho, wo)
    assert torch.allclose(out, bilinear_sample(image, coords, backend="torch"), atol=1e-5)


@SETTINGS
@given(b=st.integers(0, 2), c=st.integers(1, 3), h1=dims, w1=dims, h2=st.integers(0, 12), w2=st.integers(0, 12),
       levels=st.integers(0, 3), radius=st.integers(-1, 3), mode=st.sampled_from(["all_pairs", "on_the_fly"]))
def test_fuzz_corr_shapes(b, c, h1, w1, h2, w2, levels, radius, mode):
    f1, f2 = torch.randn(b, c, h1, w1), torch.randn(b, c, h2, w2)
    valid = levels >= 1 and radius >= 0 and (h2 >> max(levels - 1, 0)) >= 2 and (w2 >> max(levels - 1, 0)) >= 2
    if not valid:
        with pytest.raises((ValueError, TypeError)):
            CorrPyramid(f1, f2, num_levels=levels, radius=radius, mode=mode)
        return
    coords = torch.rand(b, h1, w1, 2) * max(h2, w2)
    out = CorrPyramid(f1, f2, num_levels=levels, radius=radius, mode=mode)(coords)
    ref = CorrPyramid(f1, f2, num_levels=levels, radius=radius, mode=mode, backend="torch")(coords)
    assert out.shape == (b, levels * (2 * radius + 1) ** 2, h1, w1)
    assert torch.allclose(out, ref, atol=1e-4)


@SETTINGS
@given(b=st.integers(0, 2), n=st.integers(0, 3), h=st.integers(0, 5), w=st.integers(0, 5),
       bad=st.sampled_from([None, "G0", "Gr", "K", "invd_r", "tgt_r2i", "w_r2i", "invd_i", "tgt_i2r", "w_i2r"]),
       dav=st.booleans(), iters=st.integers(0, 3))
def test_fuzz_bdpnp_shapes(b, n, h, w, bad, dav, iters):
    names = ["G0", "Gr", "K", "invd_r", "tgt_r2i", "w_r2i", "invd_i", "tgt_i2r", "w_i2r"]
    shapes = {"G0": (b, 4, 4), "Gr": (b, n, 4, 4), "K": (b, 3, 3), "invd_r": (b, n, h, w),
              "tgt_r2i": (b, n, h, w, 3), "w_r2i": (b, n, h, w, 3), "invd_i": (b, h, w),
              "tgt_i2r": (b, n, h, w, 3), "w_i2r": (b, n, h, w, 3)}
    args = {k: torch.rand(s, dtype=f64) for k, s in shapes.items()}
    args["G0"] = torch.eye(4, dtype=f64).repeat(b, 1, 1)
    args["G0"][:, 2, 3] = 0.5
    args["Gr"] = args["G0"][:, None].repeat(1, n, 1, 1)
    args["K"] = torch.tensor([[10.0, 0, 2], [0, 10, 2], [0, 0, 1]], dtype=f64).repeat(b, 1, 1)
    if bad is not None:
        s = list(shapes[bad])
        s[-1] += 1
        args[bad] = torch.rand(s, dtype=f64)
    call = [args[k] for k in names]
    if bad is not None and (b > 0 or bad in ("G0", "Gr", "K")):
        with pytest.raises((ValueError, TypeError)):
            bdpnp(*call, iters=iters, depth_as_variable=dav)
        return
    try:
        G = bdpnp(*call, iters=iters, depth_as_variable=dav)
    except (ValueError, TypeError):
        assert bad is not None
        return
    assert G.shape == (b, 4, 4) and torch.isfinite(G).all()
    assert torch.allclose(G, bdpnp(*call, iters=iters, depth_as_variable=dav, backend="torch"), atol=1e-8)
