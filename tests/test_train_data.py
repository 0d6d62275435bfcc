"""cir.train.data: augmentation, depth-hole filling, and samples of visible instances."""
import numpy as np
import pytest

from _train_data import make_dataset
from cir.train.data import NO_AUGMENT, AugmentConfig, InstanceSampler, augment, fill_depth_holes

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_fill_depth_holes_takes_the_nearest_valid_depth():
    d = np.array([[1.0, 0.0, 0.0, 2.0], [1.0, 1.0, 0.0, 2.0]], dtype=np.float32)
    out = fill_depth_holes(d)
    assert np.all(out > 0)
    assert out[0, 1] == 1.0 and out[0, 2] == 2.0
    assert np.array_equal(fill_depth_holes(np.zeros((2, 2))), np.zeros((2, 2)))


def test_augment_stays_in_range_and_is_off_with_zero_probabilities():
    rng = np.random.default_rng(0)
    img = rng.random((20, 30, 3)).astype(np.float32)
    assert np.array_equal(augment(img, rng, NO_AUGMENT), img)
    always = AugmentConfig(brightness_prob=1.0, contrast_prob=1.0, blur_prob=1.0)
    out = augment(img, rng, always)
    assert out.shape == img.shape and out.min() >= 0 and out.max() <= 1
    assert not np.allclose(out, img)
    with pytest.raises(ValueError, match="blur_prob"):
        AugmentConfig(blur_prob=2.0).validate()


def test_samples_are_visible_instances_with_perturbed_poses(tmp_path):
    from cir.data.bop import BopDataset

    ds = BopDataset(make_dataset(tmp_path), "train")
    sampler = InstanceSampler(ds, augment=NO_AUGMENT)
    rng = np.random.default_rng(0)
    for s in sampler.batch(rng, 6):
        image = ds.image(s.key[0], s.key[1])
        inst = next(i for i in image.instances if i.gt_id == s.key[2])
        assert inst.visib_fract is None or inst.visib_fract >= 0.1
        assert np.array_equal(s.gt, inst.pose) and not np.allclose(s.init, s.gt)
        assert s.rgb.shape[0] == 3 and s.depth is not None and np.all(s.depth > 0)
        shift = np.abs(s.init[:3, 3] - s.gt[:3, 3])
        assert np.all(shift < [0.06, 0.06, 0.3])
