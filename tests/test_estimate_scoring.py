"""The batched hypothesis scorer: GT first on clean renders, per-rotation translation, speed."""
import math
import time

import numpy as np
import pytest
import torch

from cir.data.synth import intrinsics, random_rotation
from cir.estimate.hypotheses import grid_spacing, model_centre, rotation_angle, rotation_grid
from cir.estimate.scoring import HypothesisScorer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene():
    from cir.data.procedural import procedural_objects
    from cir.render import Renderer

    objects = procedural_objects(3, seed=11)
    return objects, Renderer(objects, 640, 480)


def _clean_view(objects, renderer, obj_id, rng):
    K = intrinsics(640, 480)
    obj = objects[obj_id]
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    centre = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.5, 0.9)])
    T[:3, 3] = centre - T[:3, :3] @ model_centre(obj)
    depth = renderer.render(obj_id, T, K, rgb=False).depth[0]
    mask = depth > 0
    ys, xs = np.nonzero(mask)
    box = np.array([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
    return K, T, centre, depth, mask, box


@pytest.mark.parametrize("mode", ["rgbd", "rgb"])
def test_scorer_ranks_gt_rotation_first_on_clean_renders(scene, mode):
    from cir.estimate.hypotheses import initial_translation

    objects, renderer = scene
    scorer = HypothesisScorer(objects)
    n = 600
    grid = rotation_grid(n)
    rng = np.random.default_rng(0)
    near, first = [], []
    for obj_id in sorted(objects):
        for _ in range(2):
            K, T, centre, depth, mask, box = _clean_view(objects, renderer, obj_id, rng)
            d = depth if mode == "rgbd" else None
            R = torch.from_numpy(np.concatenate([grid, T[None, :3, :3]])).float()
            t0, _ = initial_translation(box, K, objects[obj_id], d, mask)
            obs = scorer.observe(box, K, mask, d)
            rotated = scorer.rotate(obj_id, R)
            t = scorer.adjust(obj_id, rotated, obs, t0, K)
            s = scorer.score(obj_id, rotated, obs, t)["score"].numpy()
            assert np.all(np.isfinite(s)) and s.min() >= 0 and s.max() <= 1
            # the GT is at the top; a near-symmetric shape (object 2 has a square section, object 3
            # is nearly a box) may tie it with a grid rotation within half a percent
            assert s[n] >= s.max() - 0.005, f"obj {obj_id}: GT scored {s[n]:.3f}, best {s.max():.3f}"
            first.append(int(np.argmax(s)) == n)
            # the GT hypothesis's adjusted centre lies close to the true one
            assert np.linalg.norm(t[n].numpy() - centre) < (0.02 if mode == "rgbd" else 0.1 * centre[2])
            best = int(np.argmax(s[:n]))
            near.append(rotation_angle(grid[best], T[:3, :3]))
    assert sum(first) >= (5 if mode == "rgbd" else 3), first  # strictly first in most views
    if mode == "rgbd":
        # among grid rotations only, the best is usually near the truth (these shapes have near-symmetries)
        assert np.median(near) < 2 * grid_spacing(n)


def test_scoring_600_hypotheses_costs_less_than_one_refinement(scene):
    """The issue's design target, measured in one process so that machine load cancels out:
    scoring 600 hypotheses of a detection against one DIS refinement of that object."""
    import cir

    objects, renderer = scene
    scorer = HypothesisScorer(objects)
    rng = np.random.default_rng(1)
    obj_id = sorted(objects)[0]
    K, T, centre, depth, mask, box = _clean_view(objects, renderer, obj_id, rng)
    rgb = renderer.render(obj_id, T, K).rgb[0]
    R = torch.from_numpy(rotation_grid(600)).float()
    scorer.points(obj_id)
    refiner = cir.Refiner(model="dis", objects=cir.Objects(objects))
    refiner.refine(rgb, depth, K, [obj_id], T)  # warm-up (GL context, buffers)
    scoring, refining = [], []
    for _ in range(2):
        start = time.perf_counter()
        obs = scorer.observe(box, K, mask, depth)
        rotated = scorer.rotate(obj_id, R)
        t = scorer.adjust(obj_id, rotated, obs, centre, K)
        scorer.score(obj_id, rotated, obs, t)
        scoring.append(time.perf_counter() - start)
        start = time.perf_counter()
        refiner.refine(rgb, depth, K, [obj_id], T)
        refining.append(time.perf_counter() - start)
    assert min(scoring) < min(refining), (scoring, refining)


def test_scorer_argument_errors(scene):
    objects, _ = scene
    with pytest.raises(ValueError, match="resolution"):
        HypothesisScorer(objects, resolution=4)
    with pytest.raises(ValueError, match="n_points"):
        HypothesisScorer(objects, n_points=3)
