"""Last-iteration confidence maps of a learned model: kept by the Refiner, saved by `cir refine
--save-heatmaps`, drawn by `cir viz --heatmaps`; and the crop size taken from the network's config."""
import os

import cv2
import numpy as np
import pytest
import torch
import trimesh

import cir
from cir.cli import main
from cir.refine import cli_refine
from cir.refine.presets import RefineConfig
from cir.refine.viz import COLOUR_BAR_WIDTH, heatmap_path, load_heatmaps, paste_on_image

model = pytest.importorskip("cir.model")

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = dict(outer_loops=1, inner_loops=1, num_views=2)
from conftest import synth_dataset


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("small") / "small.pth"
    model.save(model.CIRNetwork(model.get_config("small")), path)
    return path


@pytest.fixture(scope="module")
def scene():
    objects = cir.Objects.from_meshes({1: trimesh.creation.box((0.08, 0.06, 0.04))})
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [0.02, -0.01, 0.5]
    from cir.render import Renderer

    view = Renderer(dict(objects), 640, 480).render(1, pose, K)
    return objects, K, pose, view


def _spy_begin(estimator, seen):
    begin = estimator.begin

    def spy(pairs):
        seen.append((tuple(pairs.crop_rgb.shape), tuple(pairs.crop_invd.shape), tuple(pairs.render_rgb.shape)))
        return begin(pairs)

    estimator.begin = spy


def test_small_network_crops_at_its_size_and_keeps_confidence(small_weights, scene):
    objects, K, pose, view = scene
    ref = cir.Refiner.from_pretrained(small_weights, objects=objects, config=RefineConfig(**TINY))
    assert ref.config.crop_size == (224, 160)  # the small config's 160 x 224, not the loop's 320 x 240
    seen = []
    _spy_begin(ref.estimator, seen)
    out = ref.refine(view.rgb[0], view.depth[0], K, [1], pose[None])
    assert seen == [((1, 3, 160, 224), (1, 40, 56), (1, 2, 3, 160, 224))]
    c = out.confidence
    assert c is not None and c.crop_size == (224, 160) and (c.stride, c.offset) == (4, 1)
    assert c.i2r.shape == c.r2i.shape == (1, 2, 40, 56) and c.i2r.dtype == np.float32
    assert c.boxes.shape == (1, 4) and np.all(np.isfinite(c.boxes))
    assert 0 <= c.i2r.min() and c.i2r.max() <= 1 and c.i2r.max() > 0  # on the object, sigmoid weights > 0
    np.testing.assert_allclose(c.i2r, out.extras["confidence_i2r"].numpy(), rtol=1e-6)
    # an explicit crop size still wins
    ref2 = cir.Refiner.from_pretrained(small_weights, objects=objects, config=RefineConfig(crop_size=(256, 192), **TINY))
    seen.clear()
    _spy_begin(ref2.estimator, seen)
    ref2.refine(view.rgb[0], view.depth[0], K, [1], pose[None])
    assert seen[0][0] == (1, 3, 192, 256)


def test_dis_keeps_320x240_and_has_no_confidence(scene):
    objects, K, pose, view = scene
    ref = cir.Refiner(model="dis", objects=objects, config=RefineConfig(**TINY))
    assert ref.config.crop_size == (320, 240)
    seen = []
    _spy_begin(ref.estimator, seen)
    out = ref.refine(view.rgb[0], view.depth[0], K, [1], pose[None])
    assert seen[0][0] == (1, 3, 240, 320)
    assert out.confidence is None
    with pytest.raises(ValueError, match="crop_size"):
        RefineConfig(crop_size=(320,)).validate()


def test_paste_on_image_is_exact():
    # crop 224 x 160 of box (100, 50)-(324, 210): scale 1, so image pixel u is crop pixel u - 100 - 0.5
    grid = np.tile(np.arange(56, dtype=np.float32), (40, 1))  # value = grid column j
    heat = paste_on_image(grid[None], np.array([[100.0, 50.0, 324.0, 210.0]]), (224, 160), (240, 320))
    assert np.isnan(heat[:, :99]).all() and np.isnan(heat[:49]).all() and np.isnan(heat[:, 325:]).all()
    u = np.arange(110, 300)
    expect = (u - 100 - 0.5 - 1) / 4  # crop pixel 1 + 4 j is grid column j
    np.testing.assert_allclose(heat[120, u], expect, atol=1e-4)
    # two overlapping boxes: the larger value
    two = paste_on_image(np.stack([grid, grid * 0 + 100]), np.array([[100.0, 50, 324, 210], [0, 0, 224, 160]]),
                         (224, 160), (240, 320))
    assert two[100, 150] == 100 and two[200, 200] == pytest.approx(heat[200, 200])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory, "heat_synth", images=1, seed=3, width=320, height=240,
                         objects_per_image=(2, 2), num_procedural=2)


def test_refine_saves_and_viz_draws_heatmaps(dataset, small_weights, tmp_path, monkeypatch, capsys):
    from cir.data.results import write_results
    from cir.data.perturb import perturbed_ground_truth

    make = cli_refine.make_refiner

    def tiny(*args, **kwargs):  # the real CLI path, with a one-iteration schedule
        return make(*args, **kwargs).configure(**TINY)

    monkeypatch.setattr(cli_refine, "make_refiner", tiny)
    init_csv, out_csv, heat_dir, viz_dir = (tmp_path / n for n in ("init.csv", "out.csv", "heat", "viz"))
    write_results(init_csv, perturbed_ground_truth(dataset, seed=0))
    assert main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(out_csv),
                 "--weights", str(small_weights), "--save-heatmaps", str(heat_dir), "--quiet"]) == 0
    (scene_id, im_id), = dataset.image_keys
    data = load_heatmaps(heatmap_path(str(heat_dir), scene_id, im_id))
    assert data["i2r"].shape == (2, 2, 40, 56) and list(data["crop_size"]) == [224, 160]

    assert main(["viz", "--dataset", dataset.root, "--results", str(out_csv), "--init", str(init_csv),
                 "--out", str(viz_dir), "--heatmaps", str(heat_dir)]) == 0
    captured = capsys.readouterr()
    assert "another run" not in captured.err  # the maps match the results
    png = cv2.imread(str(viz_dir / f"{scene_id:06d}_{im_id:06d}.png"))[..., ::-1]
    assert png.shape == (240, 2 * 320 + COLOUR_BAR_WIDTH, 3)
    panel = png[:, 320:640].astype(int)
    colourful = (panel.max(-1) - panel.min(-1)) > 60  # jet colours over a grey, dimmed image
    boxes = data["boxes"]
    in_box = np.zeros((240, 320), bool)
    for x1, y1, x2, y2 in boxes:
        in_box[max(0, int(y1) + 2):int(y2) - 2, max(0, int(x1) + 2):int(x2) - 2] = True
    assert colourful[in_box].mean() > 0.9  # the crops carry the heat map
    outside = ~np.zeros((240, 320), bool)
    for x1, y1, x2, y2 in boxes:
        outside[max(0, int(y1) - 2):int(y2) + 3, max(0, int(x1) - 2):int(x2) + 3] = False
    outside[:24] = False  # the title
    if outside.any():
        assert colourful[outside].mean() < 0.02  # no heat outside the crops
    bar = png[20:220, 640 + 4:640 + 18].astype(int)
    assert bar[0, 0, 0] > 100 and bar[0, 0, 2] < 60 and bar[-1, 0, 2] > 100  # red (1) at the top, blue (0) below

    # a results image without a heat map file: reported, panel left empty
    os.remove(heatmap_path(str(heat_dir), scene_id, im_id))
    assert main(["viz", "--dataset", dataset.root, "--results", str(out_csv), "--out", str(viz_dir),
                 "--heatmaps", str(heat_dir)]) == 0
    assert "no heat map file" in capsys.readouterr().err


def test_heatmap_bad_input(dataset, tmp_path, capsys):
    from cir.data.results import write_results
    from cir.data.perturb import perturbed_ground_truth

    init_csv = tmp_path / "init.csv"
    write_results(init_csv, perturbed_ground_truth(dataset, seed=0))
    base = ["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(tmp_path / "o.csv"), "--quiet"]
    assert main(base + ["--flow", "dis", "--save-heatmaps", str(tmp_path / "h")]) == 2  # DIS has no confidence maps
    assert "--save-heatmaps needs a learned model" in capsys.readouterr().err
    assert main(base + ["--weights", str(tmp_path / "missing.pth"), "--save-heatmaps", str(tmp_path / "h")]) == 2
    assert "missing.pth" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "o.csv")
    assert main(["viz", "--dataset", dataset.root, "--results", str(init_csv), "--out", str(tmp_path / "v"),
                 "--heatmaps", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "--heatmaps" in err and "nowhere" in err and "no such folder" in err
    bad = tmp_path / "bad"
    bad.mkdir()
    (scene_id, im_id), = dataset.image_keys
    with open(heatmap_path(str(bad), scene_id, im_id), "wb") as f:
        f.write(b"not a zip")
    assert main(["viz", "--dataset", dataset.root, "--results", str(init_csv), "--out", str(tmp_path / "v"),
                 "--heatmaps", str(bad)]) == 0
    assert "not a heat map file" in capsys.readouterr().err
