"""Appearance in the estimator's scores, and the coarse-to-fine funnel (DIS first, the refiner on the best)."""
import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

import cir
from cir.data.objects import make_object
from cir.data.procedural import _box_uv, _unshare, random_texture
from cir.estimate.appearance import appearance
from cir.estimate.scoring import HypothesisScorer, colour_agreement
from cir.geometry import so3_exp

pytestmark = pytest.mark.usefixtures("one_torch_thread")

K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
W, H = 320, 240


def _cube(textured: bool):
    mesh = _unshare(trimesh.creation.box((0.08, 0.08, 0.08)))
    if textured:
        mesh = _box_uv(mesh)
        mesh.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv,
                                                    image=Image.fromarray(random_texture(np.random.default_rng(3))))
    else:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.array([200, 60, 60, 255], np.uint8))
    return cir.Objects({1: make_object(mesh, 1)})


def _scene(objects):
    from cir.render import Renderer

    gt = np.eye(4)
    gt[:3, :3] = so3_exp(torch.tensor([[0.5, -0.4, 0.3]], dtype=torch.float64))[0].numpy()
    gt[:3, 3] = [0.01, -0.005, 0.5]
    quarter = gt.copy()  # a quarter turn about the cube's own z: the same silhouette and depth
    quarter[:3, :3] = gt[:3, :3] @ so3_exp(torch.tensor([[0.0, 0.0, np.pi / 2]], dtype=torch.float64))[0].numpy()
    renderer = Renderer(dict(objects), W, H)
    view = renderer.render(1, gt, K, width=W, height=H)
    return renderer, view.rgb[0].astype(np.float32) / 255, view.depth[0], np.stack([gt, quarter])


def _detection(depth):
    """The cube's detection: its rendered silhouette and box."""
    mask = depth > 0
    ys, xs = np.nonzero(mask)
    return cir.Detection(obj_id=1, box=(xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1), mask=mask)


def _scores(objects, rgb, depth, poses, weight):
    scorer = HypothesisScorer(objects, appearance_weight=weight)
    det = _detection(depth)
    obs = scorer.observe(det.box_xyxy, K, det.get_mask(depth.shape), depth, rgb=rgb)
    off = objects[1].bbox_min + 0.5 * objects[1].bbox_size
    R = torch.from_numpy(poses[:, :3, :3]).float()
    t = torch.from_numpy(poses[:, :3, 3] + poses[:, :3, :3] @ off).float()
    return scorer.score(1, scorer.rotate(1, R), obs, t)


def test_colours_tell_a_textured_cube_from_its_quarter_turn_where_masks_and_depth_cannot():
    objects = _cube(textured=True)
    _, rgb, depth, poses = _scene(objects)
    geometric = _scores(objects, rgb, depth, poses, weight=0.0)
    assert "appearance" not in geometric
    assert abs(float(geometric["score"][0] - geometric["score"][1])) < 0.03  # a tie without colours
    with_colour = _scores(objects, rgb, depth, poses, weight=0.3)
    agree = with_colour["appearance"]
    assert agree[0] > 0.5 and agree[0] > agree[1] + 0.3, agree
    assert with_colour["score"][0] > with_colour["score"][1] + 0.05
    # a flat-coloured cube has nothing to tell: no appearance term in either pose
    flat = _cube(textured=False)
    _, rgb, depth, poses = _scene(flat)
    assert torch.equal(_scores(flat, rgb, depth, poses, weight=0.3)["appearance"], torch.zeros(2))


def test_colour_agreement_is_a_correlation_that_ignores_gain_and_offset():
    g = torch.Generator().manual_seed(0)
    observed = torch.rand(8, 8, 3, generator=g)
    cells = torch.ones(3, 8, 8, dtype=torch.bool)
    rendered = torch.stack([0.5 * observed + 0.2, torch.rand(8, 8, 3, generator=g), torch.full((8, 8, 3), 0.4)])
    a = colour_agreement(rendered, observed, cells)
    assert a[0] == pytest.approx(1.0, abs=1e-5) and a[1] < 0.3 and a[2] == 0  # flat: no verdict
    cells[0] = False
    cells[0, :1, :3] = True  # fewer than 4 cells: no verdict
    assert colour_agreement(rendered, observed, cells)[0] == 0


def test_rendered_texture_agreement_prefers_the_true_pose():
    objects = _cube(textured=True)
    renderer, rgb, _, poses = _scene(objects)
    pts = torch.from_numpy(np.asarray(objects[1].points, np.float64))[None].expand(2, -1, -1)
    a = appearance(torch.from_numpy(rgb).permute(2, 0, 1), torch.from_numpy(K), torch.from_numpy(poses), pts,
                   [1, 1], renderer)
    assert a.agreement[0] > 0.6 and a.agreement[0] > a.agreement[1] + 0.3, a.agreement
    assert (a.texture > 0).all()


def _rotation_error_deg(R_true, R):
    return np.degrees(np.arccos(np.clip((np.trace(R_true.T @ R) - 1) / 2, -1, 1)))


def test_hypothesis_scores_with_colours_rank_the_true_face_first():
    objects = _cube(textured=True)
    _, rgb, depth, poses = _scene(objects)
    det = _detection(depth)
    errors = {}
    for weight in (0.0, 0.3):  # 0: the scores of masks and depth alone, which tie over the cube's 24 turns
        out = cir.Estimator(objects=objects, refiner=None, refine_top=0, appearance_weight=weight).estimate(
            rgb, depth, K, [det])
        errors[weight] = _rotation_error_deg(poses[0, :3, :3], out.poses[0, :3, :3])
    assert errors[0.3] < 15 < errors[0.0], errors


class _Recording:
    """A Refiner that notes the poses it is asked to refine."""

    def __init__(self, refiner):
        self.refiner, self.calls = refiner, []

    def refine(self, rgb, depth, K, obj_ids, poses, **kwargs):
        self.calls.append((list(obj_ids), np.array(poses)))
        return self.refiner.refine(rgb, depth, K, obj_ids, poses, **kwargs)

    def renderer_for(self, objects):
        return self.refiner.renderer_for(objects)

    def setup(self, rgb_only):
        return self.refiner.setup(rgb_only)

    def split(self, first):
        halves = [_Recording(r) for r in self.refiner.split(first)]
        for h in halves:
            h.calls = self.calls  # one record, in call order
        return tuple(halves)


def test_the_funnel_refines_the_best_coarse_results_with_the_refiner():
    objects = _cube(textured=True)
    _, rgb, depth, poses = _scene(objects)
    det = _detection(depth)
    coarse = _Recording(cir.Refiner(model="dis", preset="fast", objects=objects))
    fine = _Recording(cir.Refiner(model="dis", preset="fast", objects=objects))
    est = cir.Estimator(objects=objects, refiner=fine, coarse=coarse, refine_top=3, fine_top=1, accept_score=None)
    out = est.estimate(rgb, depth, K, [det, det])
    # the coarse refiner's second loop on each detection's best after its first (the default coarse_keep)
    assert [len(ids) for ids, _ in coarse.calls] == [6, 2] and [len(ids) for ids, _ in fine.calls] == [2]
    # the refiner starts from coarse results, the best re-scored of each detection
    started = fine.calls[0][1]
    best = np.nanargmax(out.coarse_scores, axis=1)
    assert np.isfinite(out.coarse_scores).all() and out.coarse_scores.shape == (2, 3)
    assert all(np.allclose(p, out.coarse_poses[i, best[i]]) for i, p in enumerate(started))
    assert np.isfinite(out.refined_scores).sum() == 2 and set(out.ranks) <= {0, 1, 2}
    assert {"coarse", "rescore", "refine", "final"} <= set(out.timings) and out.timings["coarse"] > 0
    for pose in out.poses:  # the textured cube's face turned to the camera
        assert _rotation_error_deg(poses[0, :3, :3], pose[:3, :3]) < 15
    # a coarse result that agrees well enough is kept: the refiner never runs
    fine.calls.clear()
    kept = cir.Estimator(objects=objects, refiner=fine, coarse=coarse, refine_top=3, accept_score=0.0).estimate(
        rgb, depth, K, [det])
    assert fine.calls == [] and np.allclose(kept.poses[0], kept.coarse_poses[0, kept.ranks[0]])
    # what bench_estimate's accept sweep assumes: the kept pose is the best-agreeing coarse result
    assert kept.ranks[0] == np.nanargmax(kept.coarse_scores[0])
    # without depth the masks' agreement is no evidence: every detection goes on to the refiner
    cir.Estimator(objects=objects, refiner=fine, coarse=coarse, refine_top=3, accept_score=0.0).estimate(
        rgb, None, K, [det])
    assert [len(ids) for ids, _ in fine.calls] == [1]


def test_coarse_keep_runs_the_later_coarse_loops_on_the_best_only():
    objects = _cube(textured=True)
    _, rgb, depth, _ = _scene(objects)
    det = _detection(depth)
    fine = cir.Refiner(model="dis", preset="fast", objects=objects)

    def run(keep):
        coarse = _Recording(cir.Refiner(model="dis", preset="fast", objects=objects))
        est = cir.Estimator(objects=objects, refiner=fine, coarse=coarse, refine_top=3, coarse_keep=keep,
                            accept_score=None)
        return est, coarse, est.estimate(rgb, depth, K, [det, det])

    _, whole, plain = run(None)
    assert [len(ids) for ids, _ in whole.calls] == [6]
    # keeping every hypothesis is the plain funnel, in two calls: the split loses nothing
    _, both, kept_all = run(3)
    assert [len(ids) for ids, _ in both.calls] == [6, 6]
    np.testing.assert_allclose(kept_all.coarse_poses, plain.coarse_poses, atol=1e-9)
    np.testing.assert_allclose(kept_all.poses, plain.poses, atol=1e-9)
    # keeping one: the second loop refines only each detection's best after the first
    est, coarse, out = run(1)
    assert [len(ids) for ids, _ in coarse.calls] == [6, 1 * 2]
    after_first = coarse.calls[1][1]
    (head, _), _ = est._coarse_stages
    first = head.refine(rgb, depth, K, [1] * 6, whole.calls[0][1], objects=objects).poses
    first = first.reshape(2, 3, 4, 4)
    assert all(any(np.allclose(p, q, atol=1e-9) for q in first[i]) for i, p in enumerate(after_first))
    continued = np.isfinite(out.coarse_scores) & np.array([[np.allclose(out.coarse_poses[i, j], first[i, j], atol=1e-9)
                                                             for j in range(3)] for i in range(2)])
    assert continued.sum(axis=1).tolist() == [2, 2]  # the other two of each detection keep their first-loop pose
    assert np.isfinite(out.coarse_scores).all()


def test_coarse_keep_is_checked():
    objects = _cube(textured=False)
    fine = cir.Refiner(model="dis", objects=objects)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="coarse_keep"):
            cir.Estimator(objects=objects, refiner=fine, coarse=cir.Refiner(model="dis", objects=objects),
                          coarse_keep=bad)
    one_loop = cir.Refiner(model="dis", preset="fast", objects=objects).configure(outer_loops=1)
    with pytest.raises(ValueError, match="coarse_keep needs a coarse refiner of at least 2 outer loops"):
        cir.Estimator(objects=objects, refiner=fine, coarse=one_loop, coarse_keep=1)


def test_the_image_is_checked_once_for_every_stage(monkeypatch):
    from cir.refine import validate

    objects = _cube(textured=True)
    _, rgb, depth, _ = _scene(objects)
    det = _detection(depth)
    counts = {"rgb": 0, "depth": 0, "pose": 0}
    for name, key in (("check_rgb", "rgb"), ("check_depth", "depth"), ("pose_problem", "pose")):
        real = getattr(validate, name)

        def counted(*a, _real=real, _key=key, **k):
            counts[_key] += 1
            return _real(*a, **k)

        monkeypatch.setattr(validate, name, counted)
    from cir.data import detections as det_module
    from cir.estimate.scoring import HypothesisScorer

    for name, key, owner in (("decode_rle", "decode", det_module), ("observe", "observe", HypothesisScorer)):
        real = getattr(owner, name)
        counts[key] = 0

        def counted(*a, _real=real, _key=key, **k):
            counts[_key] += 1
            return _real(*a, **k)

        monkeypatch.setattr(owner, name, counted)
    coarse = cir.Refiner(model="dis", preset="fast", objects=objects)
    fine = cir.Refiner(model="dis", preset="fast", objects=objects)
    est = cir.Estimator(objects=objects, refiner=fine, coarse=coarse, refine_top=3, fine_top=1, accept_score=None)
    rle = det_module.encode_rle(det.get_mask())
    dets = [cir.Detection(obj_id=1, box=det.box, rle=rle), cir.Detection(obj_id=1, box=det.box, rle=rle)]
    est.estimate(rgb, depth, K, dets)
    # one image check for the coarse and the fine refinement; each pose checked once: the 6
    # hypotheses, the 6 results of the coarse first loop, the 2 of its second (the best of each
    # detection); each detection's mask decoded and observed once
    assert counts == {"rgb": 1, "depth": 1, "pose": 14, "decode": 2, "observe": 2}


@pytest.mark.parametrize("kwargs, match", [(dict(fine_top=0), "fine_top"), (dict(fine_top=True), "fine_top"),
                                           (dict(appearance_weight=1.5), "appearance_weight"),
                                           (dict(appearance_weight=None), "appearance_weight"),
                                           (dict(coarse="dis"), "coarse must be a cir.Refiner"),
                                           (dict(coarse=3), "coarse must be"), (dict(fine_start="dis"), "fine_start"),
                                           (dict(accept_score=2.0), "accept_score"),
                                           (dict(refine_top=2.0), "refine_top"),
                                           (dict(fine_schedule=[("outer_loops", 1)]), "fine_schedule")])
def test_funnel_settings_are_checked(kwargs, match):
    objects = _cube(textured=False)
    with pytest.raises((ValueError, TypeError), match=match):
        cir.Estimator(objects=objects, refiner=None, refine_top=0, **kwargs)


def test_funnel_defaults_and_the_fine_schedule():
    from cir.estimate.estimator import FUNNEL_ACCEPT, FUNNEL_KEEP, FUNNEL_SCHEDULE, FUNNEL_TOP, REFINE_TOP

    objects = _cube(textured=True)
    _, rgb, depth, _ = _scene(objects)
    det = _detection(depth)
    coarse = _Recording(cir.Refiner(model="dis", preset="fast", objects=objects))
    fine = cir.Refiner(model="dis", preset="default", objects=objects)
    est = cir.Estimator(objects=objects, refiner=fine, coarse=coarse)
    assert est.refine_top == FUNNEL_TOP and est.accept_score == FUNNEL_ACCEPT and est.coarse_keep == FUNNEL_KEEP
    est.estimate(rgb, depth, K, [det])
    assert [len(ids) for ids, _ in coarse.calls] == [FUNNEL_TOP, FUNNEL_KEEP]
    # a coarse refiner of one outer loop has no later loops: "auto" keeps every hypothesis
    one_loop = cir.Refiner(model="dis", preset="fast", objects=objects).configure("rgb", outer_loops=1)
    assert cir.Estimator(objects=objects, refiner=fine, coarse=one_loop).coarse_keep is None
    assert cir.Estimator(objects=objects, refiner=fine, coarse=coarse, coarse_keep=None).coarse_keep is None
    # the network runs the funnel's RGB-D schedule on a copy; RGB and the user's refiner keep theirs
    assert est.refiner is not fine
    rgbd, rgb_cfg = est.refiner.setup(False).config, est.refiner.setup(True).config
    assert all(getattr(rgbd, f) == v for f, v in FUNNEL_SCHEDULE.items())
    assert fine.setup(False).config.outer_loops == 3 and rgb_cfg == fine.setup(True).config
    assert cir.Estimator(objects=objects, refiner=fine, coarse=coarse, fine_schedule=None).refiner is fine
    # without a funnel: every hypothesis by the refiner as it is
    plain = cir.Estimator(objects=objects, refiner=fine, coarse=None)
    assert plain.refine_top == REFINE_TOP and plain.refiner is fine
    # the schedule recorded is the one applied: none without a funnel
    assert est.fine_schedule == FUNNEL_SCHEDULE and plain.fine_schedule is None
    with pytest.raises(ValueError, match="num_view"):
        cir.Estimator(objects=objects, refiner=fine, coarse=coarse, fine_schedule={"num_view": 3})
