"""cir.train.data: augmentation, depth-hole filling, and samples of visible instances."""
import numpy as np
import pytest

from _train_data import make_dataset
from cir.train.data import NO_AUGMENT, AugmentConfig, InstanceSampler, MixedSampler, augment, fill_depth_holes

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


def test_noise_scale_widens_the_perturbation_and_one_keeps_the_draws(tmp_path):
    from cir.data.bop import BopDataset

    ds = BopDataset(make_dataset(tmp_path), "train")
    sampler = InstanceSampler(ds, augment=NO_AUGMENT)

    def errors(scale, n=40):
        rng = np.random.default_rng(3)
        out = []
        for s in sampler.batch(rng, n, noise_scale=scale):
            R = s.init[:3, :3] @ s.gt[:3, :3].T
            out.append((np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))),
                        np.linalg.norm(s.init[:3, 3] - s.gt[:3, 3])))
        return np.array(out)

    paper, wide = errors(1.0), errors(3.0)
    assert np.median(wide[:, 0]) > 1.3 * np.median(paper[:, 0])  # angles saturate towards 180 deg
    assert np.median(wide[:, 1]) > 1.5 * np.median(paper[:, 1])
    # Scale 1 draws nothing extra: the same samples as a sampler without the argument.
    a = sampler.batch(np.random.default_rng(5), 3)
    b = sampler.batch(np.random.default_rng(5), 3, noise_scale=1.0)
    assert all(np.array_equal(x.init, y.init) for x, y in zip(a, b))


def test_background_replacement_keeps_the_objects():
    rng = np.random.default_rng(1)
    img = rng.random((40, 60, 3)).astype(np.float32)
    fg = np.zeros((40, 60), bool)
    fg[10:30, 20:40] = True
    only_bg = AugmentConfig(background_prob=1.0, hue_prob=0.0, sharpness_prob=0.0, brightness_prob=0.0,
                            contrast_prob=0.0, blur_prob=0.0)
    out = augment(img, rng, only_bg, fg)
    assert np.array_equal(out[fg], img[fg])
    assert np.abs(out[~fg] - img[~fg]).mean() > 0.05
    calls = []
    loader = lambda: calls.append(1) or fg  # noqa: E731
    augment(img, rng, NO_AUGMENT, loader)
    assert not calls  # the masks are loaded only when the background is replaced
    assert np.array_equal(augment(img, rng, only_bg, None), img)  # no masks: background stays
    with pytest.raises(ValueError, match="foreground must be"):
        augment(img, rng, only_bg, fg[:10])


def test_hue_and_sharpness():
    rng = np.random.default_rng(2)
    img = rng.random((32, 32, 3)).astype(np.float32)
    hue = AugmentConfig(background_prob=0.0, hue_prob=1.0, hue=0.25, sharpness_prob=0.0, brightness_prob=0.0,
                        contrast_prob=0.0, blur_prob=0.0)
    out = augment(img, rng, hue)
    # a hue rotation keeps each pixel's max and min channel (value and chroma), changes the colours
    np.testing.assert_allclose(out.max(-1), img.max(-1), atol=1e-5)
    np.testing.assert_allclose(out.min(-1), img.min(-1), atol=1e-5)
    assert np.abs(out - img).mean() > 0.01
    keep = AugmentConfig(background_prob=0.0, hue_prob=0.0, sharpness_prob=1.0, sharpness=(1.0, 1.0),
                         brightness_prob=0.0, contrast_prob=0.0, blur_prob=0.0)
    np.testing.assert_allclose(augment(img, rng, keep), img, atol=1e-6)
    sharper = AugmentConfig(background_prob=0.0, hue_prob=0.0, sharpness_prob=1.0, sharpness=(3.0, 3.0),
                            brightness_prob=0.0, contrast_prob=0.0, blur_prob=0.0)
    smooth = np.clip(img.cumsum(1) / np.arange(1, 33)[None, :, None], 0, 1).astype(np.float32)
    grad = lambda x: np.abs(np.diff(x, axis=0)).mean()  # noqa: E731
    assert grad(augment(smooth, rng, sharper)) > grad(smooth)
    for bad, match in ((dict(hue=0.7), "hue must be"), (dict(sharpness=(2.0, 1.0)), "sharpness must be"),
                       (dict(background_prob=-0.1), "background_prob")):
        with pytest.raises(ValueError, match=match):
            AugmentConfig(**bad).validate()


def test_a_mix_draws_every_dataset_by_weight_and_needs_disjoint_ids(tmp_path):
    from cir.data.bop import BopDataset

    a = InstanceSampler(BopDataset(make_dataset(tmp_path / "a", images=3), "train"), augment=NO_AUGMENT)
    b = InstanceSampler(BopDataset(make_dataset(tmp_path / "b", images=3, first_obj_id=11, seed=1), "train"),
                        augment=NO_AUGMENT)
    mix = MixedSampler([a, b], weights=[1, 3])
    assert mix.obj_ids == a.obj_ids + b.obj_ids and len(mix) == len(a) + len(b)
    ids = [s.obj_id for s in mix.batch(np.random.default_rng(0), 200)]
    from_b = sum(i >= 11 for i in ids) / len(ids)
    assert 0.65 < from_b < 0.85  # 3 of 4 samples from b
    clash = InstanceSampler(BopDataset(make_dataset(tmp_path / "c", seed=2), "train"))
    with pytest.raises(ValueError, match=r"object id 1 is in both .*a and .*c.*--first-obj-id"):
        MixedSampler([a, clash])
    with pytest.raises(ValueError, match="2 positive numbers"):
        MixedSampler([a, b], weights=[1, 0])
    bad = a.items[0][:2]  # a failed image is reported with its dataset
    a.bad_images[bad] = "broken"
    messages = []
    mix.log = messages.append
    a.log("scene 1 image 0: broken")
    assert list(mix.bad_images) == [(str(tmp_path / "a"), *bad)]
    assert messages == [f"{tmp_path / 'a'}: scene 1 image 0: broken"]
    even = MixedSampler([a, b])  # default: by instances
    assert np.allclose(even.weights, [len(a) / len(even), len(b) / len(even)])
