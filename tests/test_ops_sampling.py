import numpy as np
import pytest
import torch

from cir.ops import bilinear_sample
from conftest import requires_native

f64 = torch.float64


def reference_bilinear(image: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Direct per-sample bilinear interpolation, integer pixel centres, zeros outside."""
    B, C, H, W = image.shape
    _, Ho, Wo, _ = coords.shape
    out = np.zeros((B, C, Ho, Wo))
    for b in range(B):
        for i in range(Ho):
            for j in range(Wo):
                x, y = coords[b, i, j]
                x0, y0 = int(np.floor(x)), int(np.floor(y))
                for dy in (0, 1):
                    for dx in (0, 1):
                        xx, yy = x0 + dx, y0 + dy
                        if 0 <= xx < W and 0 <= yy < H:
                            w = (1 - abs(x - xx)) * (1 - abs(y - yy))
                            out[b, :, i, j] += w * image[b, :, yy, xx]
    return out


def random_inputs(B, C, H, W, Ho, Wo, dtype=f64, margin=3.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    scale = torch.tensor([W - 1 + 2 * margin, H - 1 + 2 * margin], dtype=dtype)
    coords = torch.rand(B, Ho, Wo, 2, generator=g, dtype=dtype) * scale - margin  # some outside the map
    return image, coords


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=requires_native)])
@pytest.mark.parametrize("shape", [(1, 1, 5, 7, 4, 3), (2, 3, 9, 4, 6, 6), (3, 2, 2, 2, 5, 1)])
def test_matches_direct_reference(backend, shape):
    image, coords = random_inputs(*shape)
    got = bilinear_sample(image, coords, backend=backend)
    assert torch.allclose(got, torch.from_numpy(reference_bilinear(image.numpy(), coords.numpy())), atol=1e-12)


@requires_native
@pytest.mark.parametrize("shape", [(1, 1, 5, 7, 4, 3), (2, 3, 9, 4, 6, 6), (4, 1, 60, 80, 10, 12)])
def test_native_matches_torch_values_and_gradients(shape):
    image, coords = random_inputs(*shape, seed=1)
    res = {}
    for backend in ("native", "torch"):
        im, co = image.clone().requires_grad_(True), coords.clone().requires_grad_(True)
        out = bilinear_sample(im, co, backend=backend)
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(2), dtype=f64)
        (out * weights).sum().backward()
        res[backend] = (out.detach(), im.grad, co.grad)
    for a, b in zip(res["native"], res["torch"]):
        assert torch.allclose(a, b, atol=1e-12, rtol=1e-12)


@requires_native
def test_native_float32_close_to_torch():
    image, coords = random_inputs(2, 4, 12, 16, 8, 8, dtype=torch.float32)
    assert torch.allclose(bilinear_sample(image, coords, backend="native"),
                          bilinear_sample(image, coords, backend="torch"), atol=1e-5)


@requires_native
def test_gradcheck_native():
    image, coords = random_inputs(2, 2, 4, 5, 3, 3, seed=3)
    image.requires_grad_(True)
    coords.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda i, c: bilinear_sample(i, c, backend="native"), (image, coords))


@requires_native
def test_only_requested_gradients():
    image, coords = random_inputs(1, 1, 4, 4, 2, 2)
    image.requires_grad_(True)
    bilinear_sample(image, coords, backend="native").sum().backward()
    assert image.grad is not None and coords.grad is None


@requires_native
@pytest.mark.parametrize("shape", [(3, 2, 7, 9, 5, 13), (1, 1, 60, 80, 3, 7), (2, 1, 5, 5, 1, 3)])
def test_native_float32_vector_path_with_remainders(shape):
    # widths not a multiple of 8 exercise the AVX2 block and its scalar remainder
    image, coords = random_inputs(*shape, dtype=torch.float32, margin=5.0, seed=4)
    coords[0, 0, :2] = torch.tensor([[1e30, 2.0], [-1e30, -7.5]])  # far outside: zeros, no overflow
    image.requires_grad_(True)
    coords.requires_grad_(True)
    outs = {}
    for backend in ("native", "torch"):
        out = bilinear_sample(image, coords, backend=backend)
        g_img, g_crd = torch.autograd.grad((out * out).sum(), (image, coords))
        outs[backend] = (out, g_img, g_crd)
    for a, b in zip(outs["native"], outs["torch"]):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)


@requires_native
@pytest.mark.parametrize("dtype", [torch.float32, f64])
def test_native_counts_non_finite_coords(dtype):
    image, coords = random_inputs(1, 1, 6, 6, 3, 11, dtype=dtype)
    coords[0, 1, 9, 0] = float("nan")
    coords[0, 2, 3, 1] = float("inf")
    with pytest.raises(ValueError, match="2 NaN or infinite"):
        bilinear_sample(image, coords, backend="native")


@requires_native
def test_native_matches_torch_on_integer_and_edge_coordinates():
    # corners exactly on the map's edge and just past it, where clamping or padding could differ
    H, W = 5, 6
    xs = torch.tensor([-3.0, -2.0, -1.5, -1.0, -0.5, 0.0, 2.0, W - 1.5, W - 1.0, W - 0.5, W, W + 1.0, W + 2.0], dtype=f64)
    ys = torch.tensor([-2.0, -1.0, 0.0, H - 1.0, H - 0.5, H, H + 1.0], dtype=f64)
    coords = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)[None]
    image = torch.randn(1, 2, H, W, generator=torch.Generator().manual_seed(5), dtype=f64)
    res = {}
    for backend in ("native", "torch"):
        im, co = image.clone().requires_grad_(True), coords.clone().requires_grad_(True)
        out = bilinear_sample(im, co, backend=backend)
        g_im, g_co = torch.autograd.grad((out * torch.arange(out.numel()).view(out.shape)).sum(), (im, co))
        res[backend] = (out, g_im, g_co)
    for a, b in zip(res["native"], res["torch"]):
        assert torch.allclose(a, b, atol=1e-12)


@requires_native
def test_native_large_maps_work_in_channel_groups():
    # a 600x600 map holds only two channels per scratch pass: three channels take two passes
    image, coords = random_inputs(1, 3, 600, 600, 9, 10, seed=6)
    res = {}
    for backend in ("native", "torch"):
        im, co = image.clone().requires_grad_(True), coords.clone().requires_grad_(True)
        out = bilinear_sample(im, co, backend=backend)
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(7), dtype=f64)
        res[backend] = (out, *torch.autograd.grad((out * weights).sum(), (im, co)))
    for a, b in zip(res["native"], res["torch"]):
        assert torch.allclose(a, b, atol=1e-12)


@requires_native
@pytest.mark.parametrize("B", [1, 3, 6])
def test_native_forward_same_for_any_thread_count(B):
    # B < threads splits each element's rows across threads, B >= threads splits the batch
    image, coords = random_inputs(B, 2, 9, 11, 13, 7, dtype=torch.float32, seed=8)
    old = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 4):
            torch.set_num_threads(n)
            outs.append(bilinear_sample(image, coords, backend="native"))
    finally:
        torch.set_num_threads(old)
    assert torch.equal(outs[0], outs[1])
    assert torch.allclose(outs[0], bilinear_sample(image, coords, backend="torch"), atol=1e-5)


@requires_native
@pytest.mark.parametrize("B,C", [(1, 1), (1, 3), (3, 1), (6, 2)])
def test_native_backward_same_for_any_thread_count(B, C):
    # with fewer batch elements than threads each thread scatters a share of the rows into its own map
    image, coords = random_inputs(B, C, 9, 11, 13, 7, seed=9)
    weights = torch.randn(B, C, 13, 7, generator=torch.Generator().manual_seed(10), dtype=f64)
    old = torch.get_num_threads()
    res = {}
    try:
        for n in (1, 4):
            torch.set_num_threads(n)
            im, co = image.clone().requires_grad_(True), coords.clone().requires_grad_(True)
            res[n] = torch.autograd.grad((bilinear_sample(im, co, backend="native") * weights).sum(), (im, co))
    finally:
        torch.set_num_threads(old)
    im, co = image.clone().requires_grad_(True), coords.clone().requires_grad_(True)
    ref = torch.autograd.grad((bilinear_sample(im, co, backend="torch") * weights).sum(), (im, co))
    for a, b, r in zip(res[1], res[4], ref):
        assert torch.allclose(a, b, atol=1e-13) and torch.allclose(a, r, atol=1e-12)
