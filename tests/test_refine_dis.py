"""DIS flow: the training-free mode must improve MSSD on a tiny synthetic scene (fixed seeds)."""
import numpy as np
import pytest

import cir
from cir.eval import mssd
from cir.geometry.symmetry import symmetries
from cir.data.perturb import perturbed_ground_truth
from conftest import synth_dataset


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory, "dis_synth", images=1, seed=5, objects_per_image=(4, 4), num_procedural=4)


def _mssd_rel(obj, P, gt):
    e = mssd(P[:3, :3], P[:3, 3:] * 1000, gt[:3, :3], gt[:3, 3:] * 1000, obj.points * 1000, symmetries(obj.info))
    return e / (obj.diameter * 1000)


@pytest.mark.parametrize("mode", ["rgbd", "rgb"])
def test_dis_improves_mssd(dataset, mode):
    objects = cir.Objects.from_bop_models(dataset.models_dir)
    init = perturbed_ground_truth(dataset, seed=0, min_visib_fract=0.5)
    image = dataset.image(init[0].scene_id, init[0].im_id)
    gt = {i.obj_id: i.pose for i in image.instances}
    assert len(init) >= 3
    ref = cir.Refiner(model="dis", objects=objects, preset="fast" if mode == "rgbd" else "default")
    out = ref.refine(image.rgb(), image.depth() if mode == "rgbd" else None, image.K,
                     [e.obj_id for e in init], np.stack([e.pose for e in init]))
    before = np.array([_mssd_rel(objects[e.obj_id], e.pose, gt[e.obj_id]) for e in init])
    after = np.array([_mssd_rel(objects[e.obj_id], p, gt[e.obj_id]) for e, p in zip(init, out.poses)])
    # RGB-D must halve the median error and land close (MSSD under 5% of the diameter) on most objects;
    # RGB (scale from flow alone) must cut the median error by a third
    assert np.median(after) < (0.5 if mode == "rgbd" else 0.67) * np.median(before), (before, after)
    if mode == "rgbd":
        assert (after < 0.05).mean() >= 0.5, after
    assert out.scores.shape == (len(init),) and np.all((out.scores >= 0) & (out.scores <= 1))
    assert {"crop", "render", "flow", "solve", "total"} <= set(out.timings)


def test_dis_scores_rank_failures_low(dataset):
    """A pose far from the object (here: shifted 8 cm sideways) gets a lower confidence than a good one."""
    objects = cir.Objects.from_bop_models(dataset.models_dir)
    image = next(dataset.images())
    inst = max(image.instances, key=lambda i: i.visib_fract)
    good = inst.pose.copy()
    far = inst.pose.copy()
    far[0, 3] += 0.08
    ref = cir.Refiner(model="dis", objects=objects, preset="fast")
    out = ref.refine(image.rgb(), image.depth(), image.K, [inst.obj_id, inst.obj_id], np.stack([good, far]))
    assert out.scores[0] > out.scores[1]


def test_dis_flows_in_threads_match_one_thread(dataset):
    """Pairs run side by side with threads > 1; every target and weight equals the one-thread run's,
    and the estimator still pickles after use (its OpenCV objects live per thread, not on it)."""
    import pickle

    import torch

    from cir.refine.dis import DisEstimator
    from cir.refine.step import make_pairs

    objects = cir.Objects.from_bop_models(dataset.models_dir)
    init = perturbed_ground_truth(dataset, seed=0, min_visib_fract=0.5)
    image = dataset.image(init[0].scene_id, init[0].im_id)
    ref = cir.Refiner(model="dis", objects=objects)
    ids = [e.obj_id for e in init]
    G = torch.from_numpy(np.stack([e.pose for e in init]))
    pts = torch.stack([torch.from_numpy(objects[i].points).double() for i in ids])
    rgb = torch.from_numpy(image.rgb()).permute(2, 0, 1).float() / 255
    depth = torch.from_numpy(image.depth()).double()
    made = make_pairs(rgb, depth, torch.from_numpy(image.K), G, pts, ids, ref.renderer_for(objects),
                      crop_size=(320, 240), num_views=7)
    one, two = DisEstimator(threads=1), DisEstimator(threads=2)
    a, b = one.begin(made.pairs), two.begin(made.pairs)
    for name in ("tgt_r2i", "base_r2i", "tgt_i2r", "base_i2r", "depth_scale"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert pickle.loads(pickle.dumps(two)).threads == 2
    with pytest.raises(ValueError, match="threads"):
        DisEstimator(threads=0)
