"""The shipped small-synth model: in the package, small, loadable by name, and it refines held-out objects."""
import os
import warnings

import numpy as np
import pytest

import cir
from cir.eval import score_estimates
from cir.model import NetworkEstimator
from cir.model.pretrained import PRETRAINED, WEIGHTS_DIR, get_pretrained, load_estimators
from cir.refine.presets import RefineConfig, Schedule
from cir.refine.shipped import SHIPPED_SCHEDULES
from cir.refine.dataset import refine_estimates
from cir.data.perturb import perturbed_ground_truth
from conftest import synth_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_weights_ship_in_the_package_and_are_small():
    files = [f for f in os.listdir(WEIGHTS_DIR) if f.endswith(".pth")]
    assert PRETRAINED["small-synth"].rgbd_file in files and PRETRAINED["small-synth"].rgb_file in files
    assert sum(os.path.getsize(os.path.join(WEIGHTS_DIR, f)) for f in files) <= 20 * 2**20
    with pytest.raises(ValueError, match="unknown pretrained model 'nope'.*small-synth"):
        get_pretrained("nope")


def test_from_pretrained_small_synth():
    ref = cir.Refiner.from_pretrained("small-synth")
    model = PRETRAINED["small-synth"]
    rgbd, rgb = ref.setup(rgb_only=False), ref.setup(rgb_only=True)
    assert ref.name == rgbd.name == rgb.name == "small-synth" and not rgb.fallback
    assert isinstance(rgbd.estimator, NetworkEstimator) and not rgbd.estimator.config.rgb_only
    assert isinstance(rgb.estimator, NetworkEstimator) and rgb.estimator.config.rgb_only
    assert rgbd.config.crop_size == rgb.config.crop_size == (192, 144)
    for preset, schedule in SHIPPED_SCHEDULES["small-synth"].items():
        for rgb_only in (False, True):
            cfg = cir.Refiner.from_pretrained("small-synth", preset=preset).setup(rgb_only).config
            assert cfg == schedule.config_for(rgb_only), (preset, rgb_only)
    # a mode's own fields: RGB keeps its 7 views in the default schedule
    assert cir.Refiner.from_pretrained("small-synth").setup(True).config.views_for(True) == 7
    # the schedule before the fast path stays, as "accurate", with every outer loop
    accurate = cir.Refiner.from_pretrained("small-synth", preset="accurate")
    for rgb_only in (False, True):
        cfg = accurate.setup(rgb_only).config
        assert (cfg.outer_loops, cfg.inner_loops, cfg.views_for(rgb_only), cfg.skip_mm) == (3, 10, 7, None)


def test_the_default_refiner_is_the_shipped_model_and_dis_is_training_free():
    from cir.refine.dis import DisEstimator

    ref = cir.Refiner()
    # the shipped networks, loaded from the package's own files
    assert ref.name == "small-synth"
    shipped = NetworkEstimator.from_checkpoint(PRETRAINED["small-synth"].path(True)).network.state_dict()
    got = ref.setup(rgb_only=True).estimator.network.state_dict()
    assert all((got[k] == v).all() for k, v in shipped.items())
    dis = cir.Refiner(model="dis")
    assert isinstance(dis.setup(False).estimator, DisEstimator) and dis.setup(True) is dis.setup(False)
    assert dis.config.crop_size == (320, 240)  # the authors' crop when no network names one


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    # objects of seed 123: shapes the model never saw (it trained on the objects of seed 1000)
    return synth_dataset(tmp_path_factory, "held_out", images=2, seed=123, num_procedural=4, objects_per_image=(3, 4))


@pytest.mark.parametrize("mode", ["rgbd", "rgb"])
def test_small_synth_refines_held_out_objects(held_out, mode):
    init = perturbed_ground_truth(held_out, seed=0)
    ref = cir.Refiner.from_pretrained("small-synth", objects=cir.Objects(held_out.load_objects()), preset="fast")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # each mode has its own network: no DIS fallback warning
        run = refine_estimates(held_out, init, ref, mode=mode, progress=False, report=lambda m: None)
    assert run.objects == len(init) and not run.skipped
    assert all(np.isfinite(e.pose).all() for e in run.estimates)
    before, after = score_estimates(held_out, init), score_estimates(held_out, run.estimates)
    assert after.average_recall > before.average_recall + 0.1, (before.average_recall, after.average_recall)


def test_a_shipped_model_without_rgb_network_hands_rgb_images_to_dis(held_out, monkeypatch):
    from dataclasses import replace

    import cir.model.pretrained as pretrained

    monkeypatch.setitem(pretrained.PRETRAINED, "small-synth", replace(PRETRAINED["small-synth"], rgb_file=None))
    ref = cir.Refiner.from_pretrained("small-synth", objects=cir.Objects(held_out.load_objects()), preset="fast")
    rgb = ref.setup(rgb_only=True)
    assert rgb.fallback and rgb.name == "dis" and ref.setup(rgb_only=False).name == "small-synth"
    assert rgb.config.crop_size == (320, 240) and ref.config.crop_size == (192, 144)
    init = perturbed_ground_truth(held_out, seed=0)
    with pytest.warns(UserWarning, match="no RGB network; refining images without depth with DIS flow"):
        run = refine_estimates(held_out, init, ref, mode="rgb", progress=False, report=lambda m: None)
    before, after = score_estimates(held_out, init), score_estimates(held_out, run.estimates)
    assert after.average_recall > before.average_recall, (before.average_recall, after.average_recall)


def test_each_mode_runs_its_own_typed_schedule_and_configure_can_change_one(monkeypatch):
    from cir.refine import shipped

    rgbd = RefineConfig(outer_loops=2, inner_loops=4, num_views=3, object_batch=2, crop_size=(160, 120))
    rgb = RefineConfig(outer_loops=1, inner_loops=6, num_views=5, object_batch=1, crop_size=(160, 120))
    monkeypatch.setitem(shipped.SHIPPED_SCHEDULES, "small-synth", {"fast": Schedule(rgbd=rgbd, rgb=rgb)})
    ref = cir.Refiner.from_pretrained("small-synth", preset="fast")
    assert ref.setup(False).config == rgbd and ref.setup(True).config == rgb
    ref.configure(mode="rgb", num_views=7)
    assert ref.setup(True).config.num_views == 7 and ref.setup(False).config.num_views == 3
    ref.configure(inner_loops=2)
    assert ref.setup(True).config.inner_loops == ref.setup(False).config.inner_loops == 2
    with pytest.raises(ValueError, match="mode must be 'rgbd', 'rgb' or None"):
        ref.configure(mode="depth", num_views=3)
    with pytest.raises(ValueError, match="'views' is not a refinement setting"):
        ref.configure(views=3)
    # a preset the model does not tune is the learned preset
    assert cir.Refiner.from_pretrained("small-synth", preset="authors").config.crop_size == (320, 240)


def test_precision_reaches_both_networks_and_dis_ignores_it():
    ref = cir.Refiner.from_pretrained("small-synth")
    # the measured default: mixed where the CPU has bfloat16 instructions
    assert ref.estimator.precision == ref.setup(True).estimator.precision == "auto"
    assert load_estimators("small-synth")[1].precision == "auto"
    assert load_estimators("small-synth", precision="float32")[0].precision == "float32"
    # any other checkpoint (the authors' included) keeps float32 unless asked
    assert cir.Refiner(model=get_pretrained("small-synth").path(False)).estimator.precision == "float32"
    with pytest.raises(ValueError, match="NetworkEstimator: precision must be one of.*'half'"):
        NetworkEstimator.from_checkpoint(get_pretrained("small-synth").path(False), precision="half")
    ref = cir.Refiner.from_pretrained("small-synth", precision="bfloat16")
    assert ref.setup(False).estimator.precision == ref.setup(True).estimator.precision == "bfloat16"
    assert ref.set_precision("auto") is ref and ref.setup(True).estimator.precision == "auto"
    with pytest.raises(ValueError, match="precision must be one of.*'half'"):
        cir.Refiner.from_pretrained("small-synth", precision="half")
    assert cir.Refiner(model="dis", precision="bfloat16").name == "dis"
