import math

import pytest
import torch

from cir.geometry import (
    hat, pixel_grid, project, project_jacobian, rotation_angle, se3_exp, se3_inv, se3_log, so3_exp, so3_log,
    transform_points, unproject, unproject_jacobian,
)

f64 = torch.float64


def twist_matrix(xi):
    """The 4x4 Lie-algebra matrix of a twist, for torch.matrix_exp as an independent reference."""
    M = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    M[..., :3, :3] = hat(xi[..., 3:])
    M[..., :3, 3] = xi[..., :3]
    return M


def random_twists(n, angle, seed=0):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 3, generator=g, dtype=f64)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=f64), dim=-1)
    return torch.cat([v, axis * angle], dim=-1)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.05, 0.0999, 0.1001, 1.0, 3.0, math.pi - 1e-6, math.pi - 1e-10])
def test_se3_exp_matches_matrix_exponential(angle):
    xi = random_twists(64, angle)
    assert torch.allclose(se3_exp(xi), torch.matrix_exp(twist_matrix(xi)), atol=1e-12, rtol=0)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.05, 0.0999, 0.1001, 1.0, 3.0, math.pi - 1e-6, math.pi - 1e-10])
def test_se3_log_inverts_exp(angle):
    xi = random_twists(64, angle, seed=1)
    assert torch.allclose(se3_log(se3_exp(xi)), xi, atol=1e-9, rtol=0)
    # the angle itself is recovered to near machine precision, also next to pi
    assert torch.allclose(rotation_angle(so3_exp(xi[:, 3:])), torch.full((64,), angle, dtype=f64), atol=1e-12)


def test_so3_log_at_exactly_pi_has_angle_pi():
    for axis in torch.eye(3, dtype=f64):
        R = so3_exp(axis * math.pi)
        w = so3_log(R)
        assert abs(w.norm().item() - math.pi) < 1e-12
        assert torch.allclose(so3_exp(w), R, atol=1e-12)


def test_batched_leading_dims():
    xi = random_twists(24, 0.7).view(2, 3, 4, 6)
    G = se3_exp(xi)
    assert G.shape == (2, 3, 4, 4, 4)
    assert se3_log(G).shape == (2, 3, 4, 6)
    assert torch.allclose(se3_inv(G) @ G, torch.eye(4, dtype=f64).expand_as(G), atol=1e-12)


def test_left_update_convention():
    # exp(delta) acts in the camera frame: a pure translation twist moves the object's origin by v
    G = se3_exp(random_twists(1, 0.5))[0]
    delta = torch.tensor([0.1, -0.2, 0.3, 0, 0, 0], dtype=f64)
    G2 = se3_exp(delta) @ G
    assert torch.allclose(G2[:3, 3] - G[:3, 3], delta[:3], atol=1e-15)


@pytest.mark.parametrize("angle", [1e-7, 0.05, 0.5, 3.0])
def test_exp_log_gradcheck(angle):
    xi = random_twists(3, angle, seed=2).requires_grad_(True)
    assert torch.autograd.gradcheck(se3_exp, (xi,))
    G = se3_exp(random_twists(3, angle, seed=3)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda g: se3_log(g), (G,))


def test_exp_gradient_at_zero_is_generator():
    xi = torch.zeros(6, dtype=f64, requires_grad=True)
    J = torch.autograd.functional.jacobian(se3_exp, xi)  # (4, 4, 6)
    for k in range(6):
        e = torch.zeros(6, dtype=f64)
        e[k] = 1
        assert torch.allclose(J[..., k], twist_matrix(e), atol=1e-15)


def test_projection_round_trip_and_jacobians():
    g = torch.Generator().manual_seed(4)
    K = torch.tensor([[500.0, 0, 320], [0, 480, 240], [0, 0, 1]], dtype=f64)
    X = torch.randn(50, 3, generator=g, dtype=f64) * 0.2 + torch.tensor([0, 0, 1.0], dtype=f64)
    uvd = project(X, K)
    assert torch.allclose(uvd[:, 2], 1 / X[:, 2])
    assert torch.allclose(uvd[:, 0], 500 * X[:, 0] / X[:, 2] + 320)
    assert torch.allclose(unproject(uvd, K), X, atol=1e-13)
    for fn, jac, pts in ((project, project_jacobian, X), (unproject, unproject_jacobian, uvd)):
        auto = torch.stack([torch.autograd.functional.jacobian(lambda p: fn(p, K), p) for p in pts])
        assert torch.allclose(jac(pts, K), auto, atol=1e-9)


def test_pixel_grid_and_transform_points():
    grid = pixel_grid(3, 4, dtype=f64)
    assert grid.shape == (3, 4, 2)
    assert grid[2, 1].tolist() == [1.0, 2.0]  # (x, y)
    G = se3_exp(random_twists(1, 1.0))[0]
    X = torch.randn(5, 3, dtype=f64)
    Xh = torch.cat([X, torch.ones(5, 1, dtype=f64)], -1)
    assert torch.allclose(transform_points(G, X), (Xh @ G.T)[:, :3])


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="se3_exp"):
        se3_exp(torch.zeros(5))
    with pytest.raises(ValueError, match="se3_log"):
        se3_log(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="intrinsics"):
        project(torch.ones(3), torch.eye(4))
