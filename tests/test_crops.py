"""Crops: K_crop vs the crop transform, resampling vs K_crop, the box rule, translation from a box."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from cir.data.crops import (
    crop_boxes,
    crop_inputs,
    crop_intrinsics,
    crop_transform,
    mask_to_box,
    project_points,
    resample,
    translation_from_box,
)
from cir.render import Renderer

K = np.array([[600.0, 0.0, 318.2], [0.0, 590.0, 243.7], [0.0, 0.0, 1.0]])


def pose(t, angles=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = trimesh.transformations.euler_matrix(*angles)
    T[:3, 3] = t
    return T


@settings(max_examples=50, deadline=None)
@given(
    box=st.tuples(st.floats(-200, 500), st.floats(-200, 400), st.floats(10, 600), st.floats(0.2, 5.0)),
    point=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.2, 3.0)),
)
def test_point_projects_to_same_crop_pixel(box, point):
    x1, y1, w, aspect = box
    boxes = torch.tensor([[x1, y1, x1 + w, y1 + w / aspect]], dtype=torch.float64)
    X = np.array(point)
    K_crop = crop_intrinsics(K, boxes, (320, 240))[0].numpy()
    through_crop = K_crop @ X
    through_crop = through_crop[:2] / through_crop[2]
    uv = K @ X
    uv1 = np.array([uv[0] / uv[2], uv[1] / uv[2], 1.0])
    then_transform = (crop_transform(boxes, (320, 240))[0].numpy() @ uv1)[:2]
    np.testing.assert_allclose(through_crop, then_transform, rtol=1e-9, atol=1e-6)


def test_resampling_matches_crop_intrinsics():
    # An image whose channels hold each pixel's own (u, v) coordinates.
    H, W = 480, 640
    vs, us = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    image = torch.stack([us, vs])
    boxes = torch.tensor([[100.3, 50.8, 260.3, 170.8], [400.0, 300.0, 480.0, 360.0]], dtype=torch.float64)
    crops = resample(image, boxes, (320, 240))
    assert crops.shape == (2, 2, 240, 320)
    A = crop_transform(boxes, (320, 240))
    jj, ii = np.meshgrid(np.arange(320), np.arange(240))
    for n in range(2):
        inv = np.linalg.inv(A[n].numpy())
        src = np.einsum("ij,jhw->ihw", inv, np.stack([jj, ii, np.ones_like(jj)]).astype(np.float64))
        # Crop pixel (j, i) shows the source point that the crop transform maps there.
        np.testing.assert_allclose(crops[n, 0].numpy(), src[0], atol=2e-3)
        np.testing.assert_allclose(crops[n, 1].numpy(), src[1], atol=2e-3)


def test_box_rule():
    points = np.random.default_rng(0).uniform(-0.05, 0.05, size=(300, 3)) * [1.0, 0.4, 0.6]
    poses = np.stack([pose([0.05, -0.02, 0.6], (0.1, 0.2, 0.3)), pose([-0.1, 0.05, 1.2], (1.0, -0.5, 2.0))])
    boxes = crop_boxes(K, poses, points).numpy()
    uv = project_points(points, K, poses).numpy()
    centres = project_points(np.zeros((1, 3)), K, poses).numpy()[:, 0]
    for n in range(2):
        x1, y1, x2, y2 = boxes[n]
        # Centred on the projected origin, 4:3, 1.4 x the farthest projected point from the centre.
        np.testing.assert_allclose([(x1 + x2) / 2, (y1 + y2) / 2], centres[n])
        assert (x2 - x1) / (y2 - y1) == pytest.approx(4 / 3)
        dx = np.abs(uv[n, :, 0] - centres[n, 0]).max()
        dy = np.abs(uv[n, :, 1] - centres[n, 1]).max()
        assert (x2 - x1) / 2 == pytest.approx(1.4 * max(dx, dy * 4 / 3))
    # A detection box larger than the object widens the crop to contain it.
    # A tiny detection box around the centre changes nothing.
    cx, cy = centres[1]
    obs = torch.tensor([[0.0, 0.0, 640.0, 480.0], [cx - 0.5, cy - 0.5, cx + 0.5, cy + 0.5]])
    wide = crop_boxes(K, poses, points, obs_boxes=obs).numpy()
    assert wide[0, 2] - wide[0, 0] > boxes[0, 2] - boxes[0, 0]
    assert wide[0, 0] <= 0 and wide[0, 2] >= 640 and wide[0, 1] <= 0 and wide[0, 3] >= 480
    np.testing.assert_allclose(wide[1], boxes[1])


def test_crops_of_renders_match_renders_with_crop_intrinsics():
    mesh = trimesh.creation.box((0.08, 0.05, 0.03))
    mesh.visual.vertex_colors = [200, 100, 50, 255]
    points = trimesh.sample.sample_surface(mesh, 500, seed=0)[0]
    r = Renderer({1: mesh}, 640, 480)
    poses = np.stack([pose([0.05, 0.03, 0.5], (0.5, 0.2, 0.1)), pose([-0.12, -0.05, 0.8], (2.0, 1.0, 0.3))])
    full = r.render(1, poses, K)
    rgb = torch.as_tensor(full.rgb).permute(0, 3, 1, 2)
    crops = crop_inputs(rgb, K, poses, points, depth=full.depth, mask=full.mask)
    assert crops.rgb.shape == (2, 3, 240, 320) and crops.depth.shape == (2, 240, 320) and crops.mask.dtype == torch.bool
    for n in range(2):
        direct = r.render(1, poses[n], crops.K[n].numpy(), width=320, height=240)
        a, b = crops.mask[n].numpy(), direct.mask[0]
        assert (a & b).sum() / (a | b).sum() > 0.95
        both = a & b
        assert np.median(np.abs(crops.depth[n].numpy()[both] - direct.depth[0][both])) < 1e-3
    # Batched equals one at a time; a shared (C, H, W) image works too.
    one = crop_inputs(rgb[1], K, poses[1:], points, depth=full.depth[1], mask=full.mask[1])
    torch.testing.assert_close(one.rgb[0], crops.rgb[1])
    torch.testing.assert_close(one.K[0], crops.K[1])
    torch.testing.assert_close(one.depth[0], crops.depth[1])


def test_valid_depth_resampling_ignores_holes():
    depth = torch.full((1, 1, 40, 40), 2.0)
    depth[..., ::2, ::2] = 0.0  # a quarter of the pixels have no depth
    boxes = torch.tensor([[0.0, 0.0, 40.0, 40.0]])
    valid = resample(depth, boxes, (13, 13), "valid")
    assert torch.allclose(valid[valid > 0], torch.tensor(2.0)) and (valid > 0).float().mean() > 0.7
    plain = resample(depth, boxes, (13, 13), "bilinear")
    assert (plain[plain > 0] < 2.0 - 1e-3).any()  # bilinear blends holes in
    with pytest.raises(ValueError, match="mode"):
        resample(depth, boxes, (13, 13), "cubic")


def test_translation_from_box_round_trip():
    diameter = 0.12
    sphere = trimesh.creation.icosphere(4, radius=diameter / 2)
    t_true = np.array([0.04, -0.03, 0.7])
    r = Renderer({1: sphere}, 640, 480)
    mask = r.render(1, pose(t_true), K).mask[0]
    box = mask_to_box(mask)
    t = translation_from_box(box, K, diameter)[0].numpy()
    # The silhouette of a sphere is slightly larger than its diameter's projection (perspective).
    np.testing.assert_allclose(t, t_true, rtol=0.03, atol=0.002)
    # Batched, with per-box diameters.
    boxes = torch.stack([box, box])
    ts = translation_from_box(boxes, K, torch.tensor([diameter, 2 * diameter])).numpy()
    assert ts[1, 2] == pytest.approx(2 * ts[0, 2])


def test_bad_crop_input():
    with pytest.raises(ValueError, match="mask is empty"):
        mask_to_box(np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match="x2 > x1"):
        translation_from_box([10, 10, 5, 20], K, 0.1)
    with pytest.raises(ValueError, match="diameter"):
        translation_from_box([0, 0, 5, 20], K, -1.0)
    with pytest.raises(ValueError, match="poses"):
        crop_boxes(K, np.eye(4)[None, :3], np.zeros((4, 3)))
    with pytest.raises(ValueError, match="images"):
        resample(torch.zeros(2, 3, 3, 10, 10), torch.tensor([[0.0, 0, 5, 5]]), (4, 3))
