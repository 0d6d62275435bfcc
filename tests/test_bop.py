"""BOP reader/writer and results CSV: round trips, layout variants, lazy loading, bad input."""
from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cir.data.bop import BopDataset, BopWriter, PoseEstimate, read_results, write_camera, write_results
from cir.data.results import metres_to_mm

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
W, H = 64, 48


def rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def pose(a: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot(a)
    T[:3, 3] = t
    return T


@pytest.fixture()
def dataset(tmp_path):
    """A two-scene dataset written with BopWriter (no rendering needed)."""
    root = str(tmp_path / "ds")
    rng = np.random.default_rng(0)
    write_camera(root, K, W, H, 0.1)
    os.makedirs(os.path.join(root, "models"))
    with open(os.path.join(root, "models", "models_info.json"), "w") as f:
        json.dump({"1": {"diameter": 100.0}, "2": {"diameter": 50.0}}, f)
    truth = {}
    with BopWriter(root, "test") as w:
        for scene_id in (1, 3):
            for im_id in (0, 5):
                rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
                depth = rng.uniform(0.3, 2.0, (H, W)).astype(np.float32)
                depth[:4] = 0.0
                masks = [rng.random((H, W)) > 0.5 for _ in range(2)]
                visib = [m & (rng.random((H, W)) > 0.3) for m in masks]
                poses = [pose(0.3 * im_id, [0.01, -0.02, 0.5]), pose(-1.0, [0.1, 0.0, 0.8])]
                info = [{"bbox_visib": [1, 2, 3, 4], "visib_fract": 0.7}, {"bbox_visib": [-1, -1, -1, -1], "visib_fract": 0.0}]
                w.add_image(scene_id, im_id, rgb=rgb, depth=depth, depth_scale=0.1, K=K, obj_ids=[1, 2], poses=poses,
                            masks=masks, masks_visib=visib, gt_info=info)
                truth[(scene_id, im_id)] = dict(rgb=rgb, depth=depth, masks=masks, visib=visib, poses=poses, info=info)
    with open(os.path.join(root, "test_targets_bop19.json"), "w") as f:
        json.dump([{"scene_id": 3, "im_id": 5, "obj_id": 1, "inst_count": 1}], f)
    return root, truth


def test_round_trip(dataset):
    root, truth = dataset
    ds = BopDataset(root, "test")
    assert ds.scene_ids == [1, 3]
    assert ds.image_keys == [(1, 0), (1, 5), (3, 0), (3, 5)]
    assert len(ds) == 4 and ds.image_size == (W, H) and ds.obj_ids == [1, 2]
    for im in ds.images():
        t = truth[(im.scene_id, im.im_id)]
        np.testing.assert_allclose(im.K, K)
        assert im.depth_scale == 0.1
        np.testing.assert_array_equal(im.rgb(), t["rgb"])
        depth = im.depth()
        assert depth.dtype == np.float32
        # Stored as uint16 in units of 0.1 mm.
        np.testing.assert_allclose(depth, t["depth"], atol=0.05e-3 + 1e-7)
        assert (depth[:4] == 0).all()
        raw = cv2.imread(os.path.join(root, "test", f"{im.scene_id:06d}", "depth", f"{im.im_id:06d}.png"), cv2.IMREAD_ANYDEPTH)
        assert raw.dtype == np.uint16
        np.testing.assert_array_equal(im.depth_mm(), raw.astype(np.float32) * np.float32(0.1))
        assert [i.obj_id for i in im.instances] == [1, 2]
        for gt_id, inst in enumerate(im.instances):
            np.testing.assert_allclose(inst.pose, t["poses"][gt_id], atol=1e-12)
            assert inst.info == t["info"][gt_id]
            np.testing.assert_array_equal(im.mask(gt_id), t["masks"][gt_id])
            np.testing.assert_array_equal(im.mask_visib(gt_id), t["visib"][gt_id])
    pairs = list(ds.instances(min_visib_fract=0.5))
    assert len(pairs) == 4 and all(inst.obj_id == 1 for _, inst in pairs)
    assert len(list(ds.instances(obj_ids=[2]))) == 4
    assert ds.targets == [{"scene_id": 3, "im_id": 5, "obj_id": 1, "inst_count": 1}]
    assert [(im.scene_id, im.im_id) for im in ds.images(targets_only=True)] == [(3, 5)]


def test_layout_variants_gray_jpg_padding(dataset):
    root, truth = dataset
    scene = os.path.join(root, "test", "000001")
    # Grey images, jpg, other zero padding; models_eval instead of models.
    os.makedirs(os.path.join(scene, "gray"))
    for name in os.listdir(os.path.join(scene, "rgb")):
        im = cv2.imread(os.path.join(scene, "rgb", name))
        stem = int(os.path.splitext(name)[0])
        cv2.imwrite(os.path.join(scene, "gray", f"{stem:04d}.jpg"), cv2.cvtColor(im, cv2.COLOR_BGR2GRAY))
    shutil.rmtree(os.path.join(scene, "rgb"))
    shutil.move(os.path.join(root, "models"), os.path.join(root, "models_eval"))
    ds = BopDataset(root, "test", models="models_eval")
    assert ds.obj_ids == [1, 2]
    rgb = ds.image(1, 5).rgb()
    assert rgb.shape == (H, W, 3) and (rgb[..., 0] == rgb[..., 2]).all()
    grey = cv2.cvtColor(truth[(1, 5)]["rgb"], cv2.COLOR_RGB2GRAY).astype(int)
    assert np.abs(rgb[..., 0].astype(int) - grey).mean() < 12  # jpg is lossy


def test_reading_is_lazy(dataset):
    root, _ = dataset
    with open(os.path.join(root, "test", "000003", "scene_gt.json"), "w") as f:
        f.write("{broken")
    ds = BopDataset(root, "test")  # nothing parsed yet
    assert ds.image(1, 0).instances[0].obj_id == 1  # scene 1 is fine
    with pytest.raises(ValueError, match=r"000003.scene_gt.json.*JSON"):
        ds.image(3, 0)


def _edit_json(path, edit):
    with open(path) as f:
        data = json.load(f)
    edit(data)
    with open(path, "w") as f:
        json.dump(data, f)


def test_bad_input_names_file_and_key(dataset):
    root, _ = dataset
    scene = os.path.join(root, "test", "000001")
    with pytest.raises(FileNotFoundError, match="nosuchsplit"):
        BopDataset(root, "nosuchsplit")
    # cam_K missing.
    _edit_json(os.path.join(scene, "scene_camera.json"), lambda d: d["0"].pop("cam_K"))
    ds = BopDataset(root, "test")
    with pytest.raises(KeyError, match=r"scene_camera.json, im_id 0: missing key 'cam_K'"):
        ds.image(1, 0)
    # depth_scale of the wrong type.
    _edit_json(os.path.join(scene, "scene_camera.json"), lambda d: d["5"].__setitem__("depth_scale", "0.1"))
    with pytest.raises(ValueError, match=r"scene_camera.json, im_id 5: 'depth_scale' must be a finite number.*str"):
        BopDataset(root, "test").image(1, 5)
    # cam_t_m2c missing, obj_id not an integer.
    scene3 = os.path.join(root, "test", "000003")
    _edit_json(os.path.join(scene3, "scene_gt.json"), lambda d: d["0"][1].pop("cam_t_m2c"))
    with pytest.raises(KeyError, match=r"scene_gt.json, im_id 0, instance 1: missing key 'cam_t_m2c'"):
        BopDataset(root, "test").image(3, 0)
    _edit_json(os.path.join(scene3, "scene_gt.json"), lambda d: d["5"][0].__setitem__("obj_id", "one"))
    with pytest.raises(ValueError, match="'obj_id' must be an integer"):
        BopDataset(root, "test").image(3, 5)
    _edit_json(os.path.join(scene3, "scene_gt.json"), lambda d: d["0"][1].__setitem__("cam_t_m2c", [0, 0, 500]))
    # Missing files.
    os.remove(os.path.join(scene3, "depth", "000005.png"))
    os.remove(os.path.join(scene3, "mask_visib", "000000_000001.png"))
    ds = BopDataset(root, "test")
    im = ds.scene(3).image(0)
    with pytest.raises(FileNotFoundError, match=r"mask_visib/ file for im_id 0, gt_id 1"):
        im.mask_visib(1)
    with pytest.raises(IndexError, match="gt_id 7 out of range"):
        im.mask(7)
    _edit_json(os.path.join(scene3, "scene_gt.json"), lambda d: d["5"][0].__setitem__("obj_id", 1))
    with pytest.raises(FileNotFoundError, match="no depth image for im_id 5"):
        BopDataset(root, "test").image(3, 5).depth()
    with pytest.raises(KeyError, match="scene 2 not in"):
        ds.image(2, 0)
    with pytest.raises(KeyError, match="no entry for im_id 9"):
        ds.image(3, 9)
    os.remove(os.path.join(scene, "scene_camera.json"))
    with pytest.raises(FileNotFoundError, match=r"000001.scene_camera.json"):
        BopDataset(root, "test").image(1, 0)
    # Unknown obj_id when loading models.
    with pytest.raises(KeyError, match="obj_id 42"):
        BopDataset(root, "test").load_objects([42])


# -- results CSV ---------------------------------------------------------------
finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 999999), st.integers(0, 999999), st.integers(1, 99), st.lists(finite, min_size=12, max_size=12),
                          st.floats(0, 1), st.one_of(st.just(-1.0), st.floats(0, 100))), min_size=1, max_size=5))
def test_results_csv_round_trip_is_lossless(tmp_path_factory, rows):
    path = str(tmp_path_factory.mktemp("res") / "res.csv")
    estimates = []
    for scene_id, im_id, obj_id, nums, score, time in rows:
        T = np.eye(4)
        T[:3, :4] = np.asarray(nums).reshape(3, 4) * [1, 1, 1, 1e-3]
        estimates.append(PoseEstimate(scene_id, im_id, obj_id, T, score, time))
    write_results(path, estimates)
    back = read_results(path)
    assert len(back) == len(estimates)
    for e, b in zip(estimates, back):
        assert (b.scene_id, b.im_id, b.obj_id, b.score, b.time) == (e.scene_id, e.im_id, e.obj_id, e.score, e.time)
        np.testing.assert_array_equal(b.pose, e.pose)  # bit for bit
    # The t field holds millimetres.
    first = open(path).read().splitlines()[1].split(",")
    np.testing.assert_array_equal([float(x) for x in first[5].split()], [metres_to_mm(x) for x in estimates[0].pose[:3, 3]])


def test_results_csv_format_and_errors(tmp_path):
    path = tmp_path / "r.csv"
    T = pose(0.5, [0.1, -0.2, 0.75])
    write_results(str(path), [PoseEstimate(48, 1, 5, T, 0.9, 0.25)])
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert fields[:4] == ["48", "1", "5", "0.9"] and fields[6] == "0.25"
    np.testing.assert_allclose([float(x) for x in fields[4].split()], T[:3, :3].reshape(-1))
    np.testing.assert_allclose([float(x) for x in fields[5].split()], [100.0, -200.0, 750.0])
    # A file written by someone else (toolkit style) reads, with line numbers kept.
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,10 20 30,-1\n")
    (e,) = read_results(str(path))
    assert e.line == 2 and e.time == -1.0
    np.testing.assert_allclose(e.pose[:3, 3], [0.01, 0.02, 0.03])
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0 0 0,10 20 30,-1\n")
    with pytest.raises(ValueError, match=r"r.csv:2: R needs 9 numbers"):
        read_results(str(path))
    path.write_text("1,2,3,0.5,1 0 0 0 1 0 0 0 1,10 20 30\n")
    with pytest.raises(ValueError, match=r"r.csv:1: expected 7"):
        read_results(str(path))
    path.write_text("1,2,3,high,1 0 0 0 1 0 0 0 1,10 20 30,-1\n")
    with pytest.raises(ValueError, match=r"r.csv:1: not a number"):
        read_results(str(path))
    with pytest.raises(ValueError, match="finite 4x4"):
        write_results(str(path), [PoseEstimate(1, 1, 1, np.full((4, 4), np.nan))])
    with pytest.raises(FileNotFoundError, match="nothere.csv"):
        read_results(str(tmp_path / "nothere.csv"))
