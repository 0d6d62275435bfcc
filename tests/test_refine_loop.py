"""The refinement loop with an oracle estimator must reach the ground truth (RGB-D and RGB)."""
import math

import numpy as np
import pytest
import torch

from cir.data.procedural import procedural_objects
from cir.geometry import se3_inv, so3_log
from cir.refine.loop import refine_objects
from cir.refine.noise import perturb_poses
from cir.testing import OracleEstimator
from cir.refine.presets import RefineConfig, preset
from cir.refine.views import grid_intrinsics, render_poses, to_grid


pytestmark = pytest.mark.usefixtures("one_torch_thread")

W, H = 320, 240
K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
CROP = (320, 240)  # the authors' crop size (what the Refiner picks for the oracle)


@pytest.fixture(scope="module")
def scene():
    from cir.render import Renderer

    objs = procedural_objects(2, seed=1)
    ids = sorted(objs)
    renderer = Renderer(objs, 320, 240)
    rng = np.random.default_rng(0)
    gt = np.stack([np.eye(4)] * 2)
    gt[0, :3, 3] = [-0.07, 0.0, 0.7]
    gt[1, :3, 3] = [0.07, 0.02, 0.8]
    gt[:, :3, :3] = perturb_poses(np.stack([np.eye(4)] * 2), rng, euler_std_deg=60)[:, :3, :3]
    view = renderer.render_scene(ids, gt, K, width=W, height=H)
    rgb = torch.from_numpy(view.rgb).permute(2, 0, 1).float() / 255
    depth = torch.from_numpy(view.depth).double()
    init = perturb_poses(gt, np.random.default_rng(1))
    points = torch.stack([torch.from_numpy(objs[i].points).double() for i in ids])
    return dict(objs=objs, ids=ids, renderer=renderer, gt=torch.from_numpy(gt), rgb=rgb, depth=depth,
                init=torch.from_numpy(init), points=points)


def _errors(G, Gt):
    t_mm = (G[:, :3, 3] - Gt[:, :3, 3]).norm(dim=1) * 1000
    deg = so3_log((G @ se3_inv(Gt))[:, :3, :3]).norm(dim=1) * 180 / math.pi
    return t_mm, deg


@pytest.mark.parametrize("mode", ["rgbd", "rgb"])
def test_oracle_reaches_ground_truth(scene, mode):
    s = scene
    t0, r0 = _errors(s["init"], s["gt"])
    assert (t0 > 5).all() or (r0 > 5).all()  # the start is really off
    est = OracleEstimator(s["gt"], s["renderer"], s["ids"])
    res = refine_objects(s["rgb"], s["depth"] if mode == "rgbd" else None, torch.from_numpy(K), s["ids"],
                         s["points"], s["init"], s["renderer"], est, RefineConfig(outer_loops=2, inner_loops=2, crop_size=CROP))
    t_mm, deg = _errors(res.poses, s["gt"])
    assert (t_mm < 1.0).all(), t_mm
    assert (deg < 0.1).all(), deg
    assert set(res.timings) >= {"crop", "render", "flow", "solve", "total"}
    assert len(res.history) == 2 and res.scores.shape == (2,)


def test_wrong_oracle_is_followed(scene):
    """The loop goes where the targets say: an oracle of a shifted pose gives that pose, not the truth."""
    s = scene
    shifted = s["gt"].clone()
    shifted[:, 0, 3] += 0.01
    est = OracleEstimator(shifted, s["renderer"], s["ids"])
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                         s["renderer"], est, RefineConfig(outer_loops=2, inner_loops=1, crop_size=CROP))
    t_mm, _ = _errors(res.poses, shifted)
    assert (t_mm < 1.0).all()
    t_gt, _ = _errors(res.poses, s["gt"])
    assert (t_gt > 9).all()


def test_grid_matches_rendering_at_grid_intrinsics(scene):
    """Subsampling a crop render at [1::4, 1::4] equals rendering straight at the grid intrinsics."""
    s = scene
    G = s["gt"][:1]
    full = s["renderer"].render(s["ids"][0], G[0].numpy(), K, rgb=False, width=W, height=H).depth
    K4 = grid_intrinsics(torch.from_numpy(K), 4).numpy()
    grid = s["renderer"].render(s["ids"][0], G[0].numpy(), K4, rgb=False, width=W // 4, height=H // 4).depth
    sub = to_grid(torch.from_numpy(full[0]), 4).numpy()
    both = (sub > 0) & (grid[0] > 0)
    assert both.sum() > 50
    assert np.abs(sub[both] - grid[0][both]).max() < 1e-4
    assert ((sub > 0) != (grid[0] > 0)).mean() < 0.02


def test_render_poses_rotate_about_object_axes():
    G = torch.eye(4, dtype=torch.float64)[None].clone()
    G[0, :3, 3] = torch.tensor([0.1, 0.0, 0.6])
    Gr = render_poses(G, 7)
    assert Gr.shape == (1, 7, 4, 4)
    assert torch.allclose(Gr[0, 0], G[0])
    assert torch.allclose(Gr[0, :, :3, 3], G[0, :3, 3].expand(7, 3))  # centre stays put
    angles = so3_log(Gr[0, 1:, :3, :3]).norm(dim=-1) * 180 / math.pi
    assert torch.allclose(angles, torch.full((6,), 22.5, dtype=torch.float64))
    assert render_poses(G, 13).shape[1] == 13


def test_presets():
    fast, default, accurate = (preset(n) for n in ("fast", "default", "accurate"))
    assert fast.outer_loops * fast.inner_loops < default.outer_loops * default.inner_loops
    assert default.outer_loops * default.inner_loops <= accurate.outer_loops * accurate.inner_loops
    paper = preset("default", learned=True)  # the paper's test setting is the learned default
    assert (paper.outer_loops, paper.inner_loops) == (4, 40)
    assert preset("accurate", learned=True).outer_loops > paper.outer_loops
    learned = preset("default", learned=True)
    assert learned.views_for(False) == 7 and learned.views_for(True) == 13
    assert preset("default").views_for(True) == 7  # DIS: the +-45 deg views do not help flow
    assert preset("fast", inner_loops=5).inner_loops == 5
    with pytest.raises(ValueError, match="unknown preset"):
        preset("slow")
    with pytest.raises(ValueError, match="outer_loops"):
        RefineConfig(outer_loops=0).validate()
