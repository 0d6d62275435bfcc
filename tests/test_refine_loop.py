"""The refinement loop with an oracle estimator must reach the ground truth (RGB-D and RGB)."""
import math

import numpy as np
import pytest
import torch

from cir.data.procedural import procedural_objects
from cir.geometry import se3_inv, so3_log
from cir.refine.loop import refine_objects
from cir.data.perturb import perturb_poses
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
    assert all(preset(n, learned=True).object_batch == 1 for n in ("fast", "default", "accurate", "authors"))
    assert preset("default").object_batch is None  # DIS batches
    assert preset("fast", inner_loops=5).inner_loops == 5
    with pytest.raises(ValueError, match="unknown preset"):
        preset("slow")
    with pytest.raises(ValueError, match="outer_loops"):
        RefineConfig(outer_loops=0).validate()


class _BrokenForObject:
    """The oracle, except that object ``b``'s targets are NaN (a diverged network)."""

    def __init__(self, oracle, b):
        self.oracle, self.b = oracle, b

    def begin(self, pairs):
        return self.oracle.begin(pairs)

    def revise(self, state, G, r2i, i2r):
        rev = self.oracle.revise(state, G, r2i, i2r)
        rev.tgt_r2i[self.b] = float("nan")
        return rev


def test_a_stalled_solver_is_flagged_per_object_and_keeps_the_pose(scene):
    s = scene
    est = _BrokenForObject(OracleEstimator(s["gt"], s["renderer"], s["ids"]), b=1)
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                         s["renderer"], est, RefineConfig(outer_loops=1, inner_loops=2, crop_size=CROP))
    assert res.stalled.tolist() == [False, True]
    assert torch.equal(res.poses[1], s["init"][1].to(res.poses.dtype))  # no NaN: the pose kept its value
    t_mm, _ = _errors(res.poses[:1], s["gt"][:1])
    assert (t_mm < 1.0).all()  # the other object refined as usual


def test_make_pairs_conventions_and_object_masks(scene):
    from cir.refine.step import make_pairs

    s = scene
    masks = torch.zeros(2, H, W, dtype=torch.bool)
    masks[:, 60:180, 80:240] = True
    kw = dict(crop_size=(96, 64), num_views=2)
    args = (s["rgb"], s["depth"], torch.from_numpy(K), s["init"], s["points"], s["ids"], s["renderer"])
    plain = make_pairs(*args, **kw)
    masked = make_pairs(*args, **kw, masks=masks)
    authors = make_pairs(*args, **kw, masks=masks, conventions="authors")
    # no mask: all ones, as before; a mask: the crop's object mask on the grid
    assert plain.pairs.crop_mask.all() and plain.pairs.crop_mask_full is None
    assert not masked.pairs.crop_mask.all() and masked.pairs.crop_mask.any()
    assert torch.equal(masked.pairs.crop_mask, authors.pairs.crop_mask)
    # grid intrinsics: (c - 1) / 4 for cir, c / 4 for the authors; the grid itself is [1::4, 1::4] either way
    Kc = plain.crop_K
    assert torch.allclose(plain.pairs.K[:, 0, 2], (Kc[:, 0, 2] - 1) / 4)
    assert torch.allclose(authors.pairs.K[:, 0, 2], Kc[:, 0, 2] / 4)
    assert torch.allclose(authors.pairs.K[:, 1, 1], Kc[:, 1, 1] / 4)
    assert torch.equal(plain.pairs.render_invd, authors.pairs.render_invd)
    # the authors' full-resolution masks: the crop's object mask and render depth > 1 mm
    assert authors.pairs.crop_mask_full.shape == (2, 64, 96)
    assert torch.equal(authors.pairs.render_mask_full[..., 1::4, 1::4], authors.pairs.render_mask)
    # RGB: cir's crop mask is view 0's silhouette; the authors' is the object mask
    rgb_cir = make_pairs(s["rgb"], None, *args[2:], **kw, masks=masks)
    rgb_auth = make_pairs(s["rgb"], None, *args[2:], **kw, masks=masks, conventions="authors")
    assert torch.equal(rgb_cir.pairs.crop_mask, rgb_cir.pairs.render_mask[:, 0])
    assert torch.equal(rgb_auth.pairs.crop_mask, masked.pairs.crop_mask)


def test_stop_mm_ends_the_loops_of_converged_objects(scene):
    s = scene
    est = OracleEstimator(s["gt"], s["renderer"], s["ids"])
    cfg = RefineConfig(outer_loops=3, inner_loops=4, crop_size=CROP)
    args = (s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"], s["renderer"], est)
    full = refine_objects(*args, cfg)
    assert full.iterations.tolist() == [12, 12] and len(full.history) == 3
    early = refine_objects(*args, RefineConfig(outer_loops=3, inner_loops=4, crop_size=CROP, stop_mm=0.5))
    # the oracle lands in one or two steps: each outer loop stops early, the last outer loops are skipped
    assert (early.iterations < 6).all(), early.iterations
    assert len(early.history) < 3
    t_mm, deg = _errors(early.poses, s["gt"])
    assert (t_mm < 1.0).all() and (deg < 0.1).all()


class _Schedule:
    """Moves object b by steps_mm[b][k] mm along x at inner iteration k of every outer loop."""

    def __init__(self, steps_mm):
        self.steps_mm, self.calls = steps_mm, 0

    def begin(self, pairs):
        self.calls = 0
        return pairs

    def revise(self, p, G, r2i, i2r):
        from cir.correspondence import Revision
        from cir.refine import induced as _induced

        Gt = G.clone()
        for b, steps in enumerate(self.steps_mm):
            Gt[b, 0, 3] += 1e-3 * steps[self.calls]
        self.calls += 1
        tgt_r2i = _induced.induced_r2i(Gt, p.Gr, p.K, p.render_invd)
        tgt_i2r = _induced.induced_i2r(Gt, p.Gr, p.K, p.crop_invd)
        ones = lambda t: torch.ones_like(t)  # noqa: E731
        return Revision(tgt_r2i, ones(tgt_r2i), tgt_i2r, ones(tgt_i2r))


def test_stop_mm_keeps_going_while_objects_move(scene):
    s = scene
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"], s["renderer"],
                         _Schedule([[5.0] * 3] * 2), RefineConfig(outer_loops=2, inner_loops=3, crop_size=CROP, stop_mm=1.0))
    assert res.iterations.tolist() == [6, 6]
    assert len(res.history) == 2


def test_skip_mm_measures_the_last_iterations_of_an_outer_loop(scene):
    s = scene
    args = (s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"], s["renderer"])
    # object 0 moves 5 mm in the first two steps of each loop and 0.1 mm in the last two; object 1 always 5 mm
    steps = [[5.0, 5.0, 0.1, 0.1], [5.0] * 4]
    cfg = dict(outer_loops=3, inner_loops=4, crop_size=CROP)
    full = refine_objects(*args, _Schedule(steps), RefineConfig(**cfg))
    last2 = refine_objects(*args, _Schedule(steps), RefineConfig(**cfg, skip_mm=1.0, skip_window=2))
    assert last2.iterations.tolist() == [4, 12]  # object 0 skips loops 2 and 3
    assert len(last2.history) == 3
    assert torch.equal(last2.poses[0], full.history[0][0])  # its pose after loop 1, to the bit
    assert torch.equal(last2.history[2][0], full.history[0][0])  # and it stays there
    assert torch.equal(last2.poses[1], full.poses[1])  # the other object runs the full schedule
    last3 = refine_objects(*args, _Schedule(steps), RefineConfig(**cfg, skip_mm=1.0, skip_window=3))
    assert last3.iterations.tolist() == [12, 12]  # a 5 mm step inside the window: no skip
    assert torch.equal(last3.poses, full.poses)


def test_skip_fraction_is_a_share_of_each_objects_diameter(scene):
    s = scene
    args = (s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"], s["renderer"])
    steps = [[5.0, 5.0, 0.1, 0.1], [5.0] * 4]  # as above: object 0 settles at the end of each loop
    cfg = dict(outer_loops=3, inner_loops=4, crop_size=CROP, skip_window=2)
    diameters_mm = [1e3 * float(torch.cdist(p.double(), p.double()).max()) for p in s["points"]]
    in_mm = refine_objects(*args, _Schedule(steps), RefineConfig(**cfg, skip_mm=1.0))
    # 1 mm as a fraction of object 0's diameter skips as skip_mm=1 does
    share = refine_objects(*args, _Schedule(steps), RefineConfig(**cfg, skip_fraction=1.0 / diameters_mm[0]))
    assert share.iterations.tolist() == [4, 12]
    assert torch.equal(share.poses, in_mm.poses)
    # 0.05 mm: object 0's last steps (0.2 mm) no longer qualify
    tight = refine_objects(*args, _Schedule(steps), RefineConfig(**cfg, skip_fraction=0.05 / diameters_mm[0]))
    assert tight.iterations.tolist() == [12, 12]


def test_skip_mm_with_a_large_threshold_runs_one_outer_loop(scene):
    s = scene
    est = OracleEstimator(s["gt"], s["renderer"], s["ids"])
    args = (s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"], s["renderer"], est)
    full = refine_objects(*args, RefineConfig(outer_loops=3, inner_loops=2, crop_size=CROP))
    one = refine_objects(*args, RefineConfig(outer_loops=3, inner_loops=2, crop_size=CROP, skip_mm=1e6, skip_window=5))
    assert one.iterations.tolist() == [2, 2] and len(one.history) == 1  # a window longer than the loop: all of it
    assert torch.equal(one.poses, full.history[0])


def test_object_batch_refines_in_chunks_with_the_same_result(scene):
    from cir.refine.estimators import make_estimator

    s = scene
    est = make_estimator("dis")
    args = (s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"], s["renderer"], est)
    together = refine_objects(*args, RefineConfig(outer_loops=2, inner_loops=2, crop_size=CROP))
    apart = refine_objects(*args, RefineConfig(outer_loops=2, inner_loops=2, crop_size=CROP, object_batch=1))
    assert torch.allclose(together.poses, apart.poses, atol=1e-9)
    assert apart.scores.shape == (2,) and apart.boxes.shape == (2, 4) and apart.stalled.shape == (2,)
    assert len(apart.history) == 2 and apart.history[0].shape == (2, 4, 4)
    assert apart.iterations.tolist() == [4, 4]
    assert set(apart.timings) == set(together.timings)


@pytest.mark.parametrize("field, value", [("stop_mm", 0), ("stop_mm", -1.0), ("stop_mm", float("nan")),
                                          ("stop_mm", True), ("skip_mm", 0), ("skip_mm", float("inf")),
                                          ("skip_mm", "5"), ("skip_fraction", 0), ("skip_fraction", 1.0),
                                          ("skip_fraction", "0.02"), ("skip_fraction", True), ("skip_window", 0), ("skip_window", 2.0),
                                          ("skip_window", True), ("object_batch", 0), ("object_batch", 1.5),
                                          ("parallel_batches", 1), ("parallel_batches", None)])
def test_adaptive_settings_are_checked(field, value):
    with pytest.raises(ValueError, match=f"RefineConfig.{field}"):
        RefineConfig(**{field: value}).validate()


def test_skip_mm_and_skip_fraction_are_not_both_set():
    with pytest.raises(ValueError, match="skip_mm .* or skip_fraction"):
        RefineConfig(skip_mm=3.0, skip_fraction=0.02).validate()


class _Recording:
    """The oracle, noting the number of views of each outer loop and the inner iterations run in it."""

    def __init__(self, oracle):
        self.oracle, self.loops = oracle, []

    def begin(self, pairs):
        self.loops.append([pairs.Gr.shape[1], 0])
        return self.oracle.begin(pairs)

    def revise(self, state, G, r2i, i2r):
        self.loops[-1][1] += 1
        return self.oracle.revise(state, G, r2i, i2r)


def test_views_and_inner_loops_per_outer_loop(scene):
    s = scene
    rec = _Recording(OracleEstimator(s["gt"], s["renderer"], s["ids"]))
    cfg = RefineConfig(outer_loops=3, inner_loops=(3, 2, 1), num_views=(7, 3, 1), crop_size=CROP)
    assert cfg.loops(False) == [(7, 3), (3, 2), (1, 1)] and cfg.total_inner_loops == 6
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                         s["renderer"], rec, cfg)
    assert rec.loops == [[7, 3], [3, 2], [1, 1]]
    assert res.iterations.tolist() == [6, 6] and len(res.history) == 3
    assert res.confidence is None or res.confidence["r2i"].shape[1] == 1
    t_mm, deg = _errors(res.poses, s["gt"])
    assert (t_mm < 1.0).all() and (deg < 0.1).all()
    # an int applies to every loop, as before
    assert RefineConfig(outer_loops=2, inner_loops=4).loops(True) == [(13, 4), (13, 4)]


def test_chunks_ending_with_different_view_counts_keep_their_shared_views(scene):
    from cir.refine.loop import _cat_objects

    a, b = torch.rand(1, 7, 5, 6), torch.rand(2, 1, 5, 6)
    joined = _cat_objects([a, b])
    assert joined.shape == (3, 1, 5, 6)
    assert torch.equal(joined[0], a[0, :1]) and torch.equal(joined[1:], b)
    assert torch.equal(_cat_objects([a, a]), torch.cat([a, a]))
    s = scene
    # one object per chunk: object 0 settles in loop 1 (7 views) and skips the rest, object 1 ends in loop 3 (1 view)
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                         s["renderer"], _ChunkSchedule([[5.0, 5.0, 0.1, 0.1], [5.0] * 4]),
                         RefineConfig(outer_loops=3, inner_loops=4, num_views=(7, 3, 1), crop_size=CROP,
                                      skip_mm=1.0, skip_window=2, object_batch=1))
    assert res.iterations.tolist() == [4, 12]
    assert res.confidence["r2i"].shape[:2] == (2, 1) and res.confidence["i2r"].shape[:2] == (2, 1)
    assert res.extras["confidence_r2i"].shape[:2] == (2, 1)


class _ChunkSchedule(_Schedule):
    """_Schedule for one object per chunk (object_batch=1): the first chunk's single outer loop moves
    it by steps_mm[0], every later loop by steps_mm[1]; confidence maps of every view, as a network's."""

    def __init__(self, steps_mm):
        super().__init__(steps_mm)
        self.begins = 0

    def begin(self, pairs):
        self.begins += 1
        return super().begin(pairs)

    def revise(self, p, G, r2i, i2r):
        steps = self.steps_mm
        self.steps_mm = [steps[0 if self.begins == 1 else 1]]
        try:
            rev = super().revise(p, G, r2i, i2r)
        finally:
            self.steps_mm = steps
        B, N = p.Gr.shape[:2]
        H, W = rev.w_r2i.shape[2:4]
        rev.extras = {"confidence_r2i": torch.ones(B, N, H, W), "confidence_i2r": torch.ones(B, N, H, W)}
        return rev


@pytest.mark.parametrize("field, value", [("num_views", (7, 3)), ("num_views", (7, 0, 1)), ("num_views", (7, 3, 14)),
                                          ("num_views", 14), ("num_views", (7, True, 1)), ("inner_loops", (3, 2)),
                                          ("inner_loops", (3, 0, 1)), ("inner_loops", 0), ("inner_loops", (3, 2.0, 1)),
                                          ("inner_loops", None), ("outer_loops", True)])
def test_per_loop_schedules_are_checked(field, value):
    with pytest.raises(ValueError, match=f"RefineConfig.{field}"):
        RefineConfig(**{"outer_loops": 3, field: value}).validate()


def test_coarse_loops_revise_with_the_coarse_estimator_then_the_refiner_own(scene):
    s = scene
    coarse = _Recording(OracleEstimator(s["gt"], s["renderer"], s["ids"]))
    fine = _Recording(OracleEstimator(s["gt"], s["renderer"], s["ids"]))
    cfg = RefineConfig(outer_loops=3, inner_loops=(2, 3, 1), num_views=(7, 3, 1), crop_size=CROP, coarse_loops=2,
                       skip_mm=1e3)  # the adaptive stop judges the fine loop only: the coarse loops all run
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                         s["renderer"], fine, cfg, coarse_estimator=coarse)
    assert coarse.loops == [[7, 2], [3, 3]] and fine.loops == [[1, 1]]
    assert len(res.history) == 3 and res.iterations.tolist() == [6, 6]
    t_mm, deg = _errors(res.poses, s["gt"])
    assert (t_mm < 1.0).all() and (deg < 0.1).all()
    with pytest.raises(ValueError, match="coarse_estimator"):
        refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                       s["renderer"], fine, cfg)


@pytest.mark.parametrize("changes", [dict(coarse_loops=4), dict(coarse_loops=-1), dict(coarse_loops=True),
                                     dict(coarse_loops=1, coarse=""), dict(coarse=None)])
def test_coarse_settings_are_checked(changes):
    with pytest.raises(ValueError, match="RefineConfig.coarse"):
        RefineConfig(outer_loops=3, **changes).validate()


def test_per_loop_tuples_refit_to_a_new_number_of_outer_loops():
    from cir.refine.presets import fit_per_loop

    assert fit_per_loop((3, 3, 7), 1) == (7,) and fit_per_loop((3, 3, 7), 2) == (3, 7)
    assert fit_per_loop((3, 3, 7), 4) == (3, 3, 3, 7) and fit_per_loop((5,), 3) == (5, 5, 5)
    assert fit_per_loop(7, 2) == 7 and fit_per_loop(None, 2) is None and fit_per_loop((3, 7), 2) == (3, 7)


def test_configure_outer_loops_keeps_a_per_loop_schedule_valid():
    import cir

    ref = cir.Refiner(model="dis").configure(num_views=(3, 3, 7), inner_loops=(2, 2, 4))
    ref.configure(outer_loops=2)
    assert ref.config.loops(False) == [(3, 2), (7, 4)]
    ref.configure(outer_loops=1, inner_loops=5)  # given fields are taken as they are
    assert ref.config.loops(False) == [(7, 5)]
    with pytest.raises(ValueError, match="RefineConfig.outer_loops"):
        ref.configure(outer_loops="2")
    with pytest.raises(ValueError, match="RefineConfig.num_views"):
        ref.configure(outer_loops=2, num_views=(3, 3, 7))


def test_split_loops_divides_the_schedule_and_refiner_split_keeps_each_mode():
    import cir
    from cir.refine.presets import RefineConfig

    cfg = RefineConfig(outer_loops=3, inner_loops=(2, 3, 4), num_views=(3, 3, 7), coarse_loops=2).validate()
    head, tail = cfg.split_loops(1)
    assert head.loops(False) == [(3, 2)] and head.coarse_loops == 1
    assert tail.loops(False) == [(3, 3), (7, 4)] and tail.coarse_loops == 1
    head, tail = cfg.split_loops(2)
    assert (head.outer_loops, head.coarse_loops, tail.outer_loops, tail.coarse_loops) == (2, 2, 1, 0)
    for bad in (0, 3, 1.0, True):
        with pytest.raises(ValueError, match="split_loops: first"):
            cfg.split_loops(bad)
    ref = cir.Refiner(model="dis").configure("rgb", outer_loops=4)
    h, t = ref.split(1)
    assert (h.setup(False).config.outer_loops, t.setup(False).config.outer_loops) == (1, 2)
    assert (h.setup(True).config.outer_loops, t.setup(True).config.outer_loops) == (1, 3)
    assert ref.config.outer_loops == 3 and h.estimator is ref.estimator  # the original is left as it was


class _Crops(_Recording):
    """The oracle, noting the crop size of each outer loop (its 1/4 grid)."""

    def begin(self, pairs):
        H4, W4 = pairs.crop_invd.shape[-2:]
        self.loops.append([4 * W4, 4 * H4])
        return self.oracle.begin(pairs)

    def revise(self, state, G, r2i, i2r):
        return self.oracle.revise(state, G, r2i, i2r)


def test_early_crop_size_crops_every_loop_but_the_last_smaller(scene):
    s = scene
    rec = _Crops(OracleEstimator(s["gt"], s["renderer"], s["ids"]))
    cfg = RefineConfig(outer_loops=3, inner_loops=2, crop_size=(160, 120), early_crop_size=(96, 72))
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                         s["renderer"], rec, cfg)
    assert rec.loops == [[96, 72], [96, 72], [160, 120]] and res.crop_size == (160, 120)
    t_mm, deg = _errors(res.poses, s["gt"])
    assert (t_mm < 1.0).all() and (deg < 0.1).all()
    assert [cfg.crop_size_of_loop(k) for k in range(3)] == [(96, 72), (96, 72), (160, 120)]
    assert RefineConfig(outer_loops=2, crop_size=(160, 120)).crop_size_of_loop(0) == (160, 120)  # None: crop_size
    head, tail = cfg.split_loops(2)  # every loop of the head is an early loop
    assert (head.crop_size, head.early_crop_size) == ((96, 72), None)
    assert (tail.crop_size, tail.early_crop_size) == ((160, 120), (96, 72))


def test_chunks_ending_at_different_crop_sizes_join_their_maps_on_the_larger_grid(scene):
    s = scene
    # object 0 settles in loop 1 (early 96 x 72 crops) and skips the rest, object 1 ends in loop 3 (160 x 120)
    res = refine_objects(s["rgb"], s["depth"], torch.from_numpy(K), s["ids"], s["points"], s["init"],
                         s["renderer"], _ChunkSchedule([[5.0, 5.0, 0.1, 0.1], [5.0] * 4]),
                         RefineConfig(outer_loops=3, inner_loops=4, num_views=3, crop_size=(160, 120),
                                      early_crop_size=(96, 72), skip_mm=1.0, skip_window=2, object_batch=1))
    assert res.iterations.tolist() == [4, 12] and res.crop_size == (160, 120)
    for maps in (res.confidence["r2i"], res.confidence["i2r"], res.extras["confidence_r2i"]):
        assert maps.shape == (2, 3, 30, 40)


@pytest.mark.parametrize("value", [(96,), (96, 70), (96.0, 72), (True, 72), "96x72"])
def test_early_crop_size_is_checked(value):
    with pytest.raises(ValueError, match="RefineConfig.early_crop_size"):
        RefineConfig(outer_loops=3, early_crop_size=value).validate()
