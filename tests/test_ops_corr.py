import numpy as np
import pytest
import torch

from cir.ops import CorrPyramid, backends
from conftest import requires_native

f64 = torch.float64
BACKENDS = ["torch", pytest.param("native", marks=requires_native)]


def slow_pyramid_lookup(f1, f2, coords, num_levels, radius, scale):
    """The rules spelt out, with loops: explicit volume, explicit pooling, per-offset bilinear taps."""
    f1, f2, coords = f1.numpy(), f2.numpy(), coords.numpy()
    B, C, H1, W1 = f1.shape
    H2, W2 = f2.shape[2:]
    K = 2 * radius + 1
    out = np.zeros((B, num_levels * K * K, H1, W1))
    for b in range(B):
        vol = scale * np.einsum("cij,ckl->ijkl", f1[b], f2[b])  # (H1, W1, H2, W2)
        levels = [vol]
        for _ in range(num_levels - 1):
            v = levels[-1]
            h, w = v.shape[2] // 2, v.shape[3] // 2
            pooled = np.zeros((H1, W1, h, w))
            for y in range(h):
                for x in range(w):
                    pooled[:, :, y, x] = v[:, :, 2 * y:2 * y + 2, 2 * x:2 * x + 2].mean(axis=(2, 3))
            levels.append(pooled)
        for l, v in enumerate(levels):
            h, w = v.shape[2:]
            for i in range(H1):
                for j in range(W1):
                    cx, cy = coords[b, i, j] / 2**l
                    for ox in range(-radius, radius + 1):
                        for oy in range(-radius, radius + 1):
                            x, y = cx + ox, cy + oy
                            x0, y0 = int(np.floor(x)), int(np.floor(y))
                            val = 0.0
                            for yy in (y0, y0 + 1):
                                for xx in (x0, x0 + 1):
                                    if 0 <= xx < w and 0 <= yy < h:
                                        val += (1 - abs(x - xx)) * (1 - abs(y - yy)) * v[i, j, yy, xx]
                            ch = l * K * K + (ox + radius) * K + (oy + radius)
                            out[b, ch, i, j] = val
    return torch.from_numpy(out)


def random_case(B, C, H1, W1, H2, W2, seed=0, dtype=f64, margin=4.0):
    g = torch.Generator().manual_seed(seed)
    f1 = torch.randn(B, C, H1, W1, generator=g, dtype=dtype)
    f2 = torch.randn(B, C, H2, W2, generator=g, dtype=dtype)
    scale = torch.tensor([W2 - 1 + 2 * margin, H2 - 1 + 2 * margin], dtype=dtype)
    coords = torch.rand(B, H1, W1, 2, generator=g, dtype=dtype) * scale - margin
    return f1, f2, coords


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode", ["all_pairs", "on_the_fly"])
@pytest.mark.parametrize("case", [(1, 3, 4, 5, 8, 9, 2, 1), (2, 4, 3, 3, 9, 12, 3, 2), (1, 2, 5, 4, 5, 4, 1, 3)])
def test_matches_slow_reference(backend, mode, case):
    *shape, levels, radius = case
    f1, f2, coords = random_case(*shape)
    pyr = CorrPyramid(f1, f2, num_levels=levels, radius=radius, scale=0.25, mode=mode, backend=backend)
    got = pyr(coords)
    assert got.shape == (shape[0], levels * (2 * radius + 1) ** 2, shape[2], shape[3])
    assert torch.allclose(got, slow_pyramid_lookup(f1, f2, coords, levels, radius, 0.25), atol=1e-11)


def test_channel_order_x_offset_outer():
    # fmap2 is a ramp in x; every tap's value is f1 * (scale * x) so the channel order is visible
    H, W = 6, 8
    f1 = torch.ones(1, 1, H, W, dtype=f64)
    f2 = torch.arange(W, dtype=f64).expand(1, 1, H, W).clone()
    coords = torch.full((1, H, W, 2), 3.0, dtype=f64)
    out = CorrPyramid(f1, f2, num_levels=1, radius=1, scale=1.0, backend="torch")(coords)
    # channel (ox+1)*3 + (oy+1): x offset outer
    assert out[0, :, 0, 0].tolist() == [2, 2, 2, 3, 3, 3, 4, 4, 4]


def _grads(f1, f2, coords, backend, mode, weights_seed=5, **kw):
    a, b = f1.clone().requires_grad_(True), f2.clone().requires_grad_(True)
    pyr = CorrPyramid(a, b, mode=mode, backend=backend, **kw)
    out = pyr(coords)
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(weights_seed), dtype=out.dtype)
    (out * w).sum().backward()
    return out.detach(), a.grad, b.grad


@requires_native
@pytest.mark.parametrize("mode", ["all_pairs", "on_the_fly"])
@pytest.mark.parametrize("case", [(2, 8, 6, 7, 12, 10, 3, 2), (1, 5, 16, 12, 16, 24, 4, 3)])
def test_native_matches_torch_values_and_gradients(mode, case):
    *shape, levels, radius = case
    f1, f2, coords = random_case(*shape, seed=7)
    native = _grads(f1, f2, coords, "native", mode, num_levels=levels, radius=radius)
    torch_ = _grads(f1, f2, coords, "torch", mode, num_levels=levels, radius=radius)
    for a, b in zip(native, torch_):
        assert torch.allclose(a, b, atol=1e-11, rtol=1e-11)


@pytest.mark.parametrize("backend", BACKENDS)
def test_modes_agree(backend):
    f1, f2, coords = random_case(2, 6, 8, 8, 16, 16, seed=3)
    a = _grads(f1, f2, coords, backend, "all_pairs")
    b = _grads(f1, f2, coords, backend, "on_the_fly")
    for x, y in zip(a, b):
        assert torch.allclose(x, y, atol=1e-11)


@requires_native
@pytest.mark.parametrize("mode", ["all_pairs", "on_the_fly"])
def test_gradcheck_native(mode):
    f1, f2, coords = random_case(1, 2, 3, 3, 4, 5, seed=9)
    f1.requires_grad_(True)
    f2.requires_grad_(True)

    def fn(a, b):
        return CorrPyramid(a, b, num_levels=2, radius=1, mode=mode, backend="native")(coords)

    assert torch.autograd.gradcheck(fn, (f1, f2))


@requires_native
def test_float32_native_close_to_torch():
    f1, f2, coords = random_case(2, 16, 10, 12, 10, 12, dtype=torch.float32)
    for mode in ("all_pairs", "on_the_fly"):
        a = CorrPyramid(f1, f2, mode=mode, num_levels=2, backend="native")(coords)
        b = CorrPyramid(f1, f2, mode=mode, num_levels=2, backend="torch")(coords)
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-5)


@requires_native
def test_all_pairs_lookup_same_with_any_threads_and_blocking():
    # The native forward combines runs of 16 consecutive source pixels and splits the work in
    # chunks of 256: 3 x 11 x 13 (429 pixels, 143 each) puts block and chunk edges mid-image
    # and mid-batch; with margin 6, many windows are partly or wholly outside their levels.
    f1, f2, coords = random_case(3, 4, 11, 13, 14, 18, seed=5, margin=6.0)
    want = slow_pyramid_lookup(f1, f2, coords, 3, 2, 1.0 / 16)
    old = torch.get_num_threads()
    try:
        outs = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            outs.append(CorrPyramid(f1, f2, num_levels=3, radius=2, backend="native")(coords))
    finally:
        torch.set_num_threads(old)
    assert torch.equal(outs[0], outs[1])
    assert torch.allclose(outs[0], torch.as_tensor(want), atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_gradient_to_coords(backend):
    f1, f2, coords = random_case(1, 2, 4, 4, 4, 4)
    coords.requires_grad_(True)
    f1.requires_grad_(True)
    out = CorrPyramid(f1, f2, num_levels=1, radius=1, backend=backend)(coords)
    out.sum().backward()
    assert coords.grad is None and f1.grad is not None


def test_repeated_lookups_accumulate_gradients():
    # the refiner looks up the same pyramid every iteration; gradients of all lookups add up
    f1, f2, coords = random_case(1, 3, 5, 5, 8, 8, seed=11)
    grads = {}
    for backend in ["torch"] + (["native"] if backends()["native"] else []):
        a = f1.clone().requires_grad_(True)
        pyr = CorrPyramid(a, f2, num_levels=2, radius=1, backend=backend)
        (pyr(coords).sum() + 2 * pyr(coords + 0.5).sum()).backward()
        grads[backend] = a.grad
    single = f1.clone().requires_grad_(True)
    pyr = CorrPyramid(single, f2, num_levels=2, radius=1, backend="torch")
    pyr(coords).sum().backward()
    assert not torch.allclose(single.grad, grads["torch"])
    for g in grads.values():
        assert torch.allclose(g, grads["torch"], atol=1e-11)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(5000, 1, 12, 16), (3, 2, 9, 13), (1, 1, 5, 7)])
def test_pyramid_pooling_equals_avg_pool2d(shape, dtype):
    import torch.nn.functional as F

    from cir.ops.corr import _halve

    # to the bit: the pyramid's coarse levels, and every lookup in them, are avg_pool2d's
    x = torch.randn(*shape, dtype=dtype)
    assert torch.equal(_halve(x), F.avg_pool2d(x, 2, 2))  # chunked, no graph
    g = x[:2].clone().requires_grad_(True)
    assert torch.equal(_halve(g), F.avg_pool2d(g, 2, 2))
    assert torch.autograd.gradcheck(_halve, (g[:1, :1, :5, :7].detach().double().requires_grad_(True),))


@requires_native
def test_native_volume_levels_are_advised_huge_pages(monkeypatch):
    import cir.ops._backend as backend_mod

    native = backend_mod._native
    real = native.advise_huge_pages
    advised = []

    def spy(array):
        advised.append(array.nbytes)
        return real(array)

    monkeypatch.setattr(native, "advise_huge_pages", spy)
    g = torch.Generator().manual_seed(0)
    f1, f2 = torch.randn(2, 8, 12, 16, generator=g), torch.randn(2, 8, 12, 16, generator=g)
    native_pyr = CorrPyramid(f1, f2, num_levels=3, radius=2, mode="all_pairs", backend="native")
    # the volume and each pooled level, each once
    assert advised == [v.numel() * v.element_size() for v in native_pyr.volume_levels]
    torch_pyr = CorrPyramid(f1, f2, num_levels=3, radius=2, mode="all_pairs", backend="torch")
    assert len(advised) == 3  # the torch twin allocates as torch does
    for a, b in zip(native_pyr.volume_levels, torch_pyr.volume_levels):
        assert torch.equal(a, b)
    coords = torch.rand(2, 12, 16, 2, generator=g) * torch.tensor([15.0, 11.0])
    out = native_pyr(coords)  # a fresh output per lookup (tens of MB at the refiner's shapes): huge pages too
    assert advised[3:] == [out.numel() * out.element_size()]
    torch.testing.assert_close(out, torch_pyr(coords))


@requires_native
def test_native_lookup_prefetches():
    """The all-pairs lookup waits on memory without its prefetches; GCC once deleted every one of
    them unseen (a helper holding only prefetches looked free of side effects), so look for them in
    the built library. Its functions are hidden (no symbols to find them by), and nothing else in
    it prefetches (pybind11 and Eigen's code here never do), so the whole library is searched."""
    import platform
    import shutil
    import subprocess

    import cir._native

    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip(f"prefetcht0 is an x86-64 instruction; this is {platform.machine()}")
    if shutil.which("objdump") is None:
        pytest.skip("objdump (binutils) is not installed")
    code = subprocess.run(["objdump", "-d", "--no-show-raw-insn", cir._native.__file__], capture_output=True,
                          text=True, check=True).stdout
    assert "prefetcht0" in code


@requires_native
def test_advise_huge_pages_covers_the_aligned_interior_only():
    import os
    import sys

    from cir.ops import _backend

    native = _backend._native
    assert native.advise_huge_pages(np.zeros(1000, np.float32)) == 0  # smaller than one huge page
    big = np.zeros((9 << 20) // 4, np.float32)  # 9 MiB: at least 3 aligned 2 MiB pages inside
    n = native.advise_huge_pages(big)
    if sys.platform.startswith("linux") and os.path.isdir("/sys/kernel/mm/transparent_hugepage"):
        assert n % (2 << 20) == 0 and 6 << 20 <= n <= 9 << 20
    else:
        assert n == 0
    read_only = np.zeros(10)
    read_only.flags.writeable = False
    with pytest.raises(ValueError, match="advise_huge_pages: array must be writable"):
        native.advise_huge_pages(read_only)
    t = _backend.empty_huge((3, 5), torch.zeros(1, dtype=torch.float64))
    assert t.shape == (3, 5) and t.dtype == torch.float64
