"""Synthetic generator: synth -> read back -> annotations agree with the geometry; determinism."""
from __future__ import annotations

import hashlib
import json
import os

import cv2
import numpy as np
import pytest

from cir.cli import main
from cir.data.bop import BopDataset
from cir.data.sensor import DepthNoise, sensor_depth
from cir.render import Renderer

W, H = 320, 240


def tree_digest(root: str) -> dict[str, str]:
    out = {}
    for base, _, files in os.walk(root):
        for name in files:
            path = os.path.join(base, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, root)] = hashlib.sha1(f.read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synth") / "ds")
    rc = main(["synth", root, "--scenes", "2", "--images", "3", "--seed", "7", "--width", str(W), "--height", str(H),
               "--num-objects", "6", "--quiet"])
    assert rc == 0
    return root


def test_layout_is_complete(synth_root):
    for name in ("camera.json", "test_targets_bop19.json", "models/models_info.json"):
        assert os.path.isfile(os.path.join(synth_root, name)), name
    for scene in ("000001", "000002"):
        d = os.path.join(synth_root, "test", scene)
        for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
            assert os.path.isfile(os.path.join(d, name))
        for folder in ("rgb", "depth", "mask", "mask_visib"):
            assert len(os.listdir(os.path.join(d, folder))) >= 3
    info = json.load(open(os.path.join(synth_root, "models", "models_info.json")))
    assert sorted(map(int, info)) == list(range(1, 7))
    assert any("symmetries_discrete" in e or "symmetries_continuous" in e for e in info.values())
    for e in info.values():
        assert 50.0 - 1e-6 <= e["diameter"] <= 300.0 + 1e-6  # 5-30 cm, in mm


@pytest.fixture(scope="module")
def rich_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synth_rich") / "ds")
    rc = main(["synth", root, "--scenes", "2", "--images", "3", "--seed", "3", "--width", str(W), "--height", str(H),
               "--num-objects", "8", "--variety", "rich", "--quiet"])
    assert rc == 0
    return root


def test_annotations_agree_with_geometry(synth_root):
    check_annotations(synth_root)


def test_rich_variety_annotations_and_objects(rich_root, synth_root):
    check_annotations(rich_root)
    from cir.data.procedural import RICH_KINDS, procedural_objects

    objs = procedural_objects(8, seed=3, variety="rich")
    assert [o.info["kind"] for o in objs.values()] == list(RICH_KINDS)
    assert all("metallic" in o.info["material"] for o in objs.values())
    a, b = tree_digest(rich_root), tree_digest(synth_root)
    assert a["test/000001/rgb/000000.png"] != b["test/000001/rgb/000000.png"]


def check_annotations(root):
    ds = BopDataset(root, "test")
    objects = ds.load_objects(n_points=500)
    renderer = Renderer(objects, W, H)
    counts, occluded, n_instances = [], 0, 0
    for im in ds.images():
        assert im.rgb().shape == (H, W, 3)
        depth = im.depth()
        # 1 mm quantisation: depth_scale 1 and whole millimetres.
        mm = im.depth_mm()
        np.testing.assert_array_equal(mm, np.round(mm))
        assert 0.01 < (depth == 0).mean() < 0.5  # holes and edge dropouts, but mostly valid
        counts.append(len(im.instances))
        for inst in im.instances:
            n_instances += 1
            mask, visib = im.mask(inst.gt_id), im.mask_visib(inst.gt_id)
            rendered = renderer.render(inst.obj_id, inst.pose, im.K, rgb=False)
            # The GT pose reproduces the stored silhouette exactly...
            np.testing.assert_array_equal(rendered.mask[0], mask)
            # ... the visible part lies inside it ...
            assert not (visib & ~mask).any()
            info = inst.info
            assert info["px_count_visib"] == visib.sum()
            assert info["px_count_all"] >= mask.sum()
            if info["px_count_all"] == 0:  # out of view altogether (a video's leaving object)
                assert info["visib_fract"] == 0.0 and not mask.any()
                continue
            assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
            if info["visib_fract"] < 0.95:
                occluded += 1
            if visib.sum() == 0:
                continue
            # ... projected model points land on the silhouette ...
            pts = objects[inst.obj_id].points.astype(np.float64)
            X = pts @ inst.pose[:3, :3].T + inst.pose[:3, 3]
            u = np.rint(im.K[0, 0] * X[:, 0] / X[:, 2] + im.K[0, 2]).astype(int)
            v = np.rint(im.K[1, 1] * X[:, 1] / X[:, 2] + im.K[1, 2]).astype(int)
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            assert grown[v[inside], u[inside]].all()
            assert mask[v[inside], u[inside]].mean() > 0.9
            # ... and the sensor depth on the visible mask matches the object's depth at the GT pose.
            d_obj = rendered.depth[0][visib]
            d_sensor = depth[visib]
            valid = d_sensor > 0
            if valid.sum() > 20:
                err = np.abs(d_sensor[valid] - d_obj[valid])
                assert np.median(err) < 0.005
            # bbox_visib encloses mask_visib.
            x, y, w, h = info["bbox_visib"]
            ys, xs = np.nonzero(visib)
            assert (x, y, x + w, y + h) == (xs.min(), ys.min(), xs.max(), ys.max())
    assert min(counts) >= 3 and max(counts) <= 8
    assert occluded >= 2, "scenes should contain real occlusions"
    targets = ds.targets
    assert targets and all(t["inst_count"] >= 1 for t in targets)


def test_same_seed_same_files_other_seed_other_files(tmp_path, synth_root):
    args = ["--scenes", "2", "--images", "3", "--width", str(W), "--height", str(H), "--num-objects", "6", "--quiet"]
    again = str(tmp_path / "again")
    assert main(["synth", again, "--seed", "7", *args]) == 0
    assert tree_digest(again) == tree_digest(synth_root)
    other = str(tmp_path / "other")
    assert main(["synth", other, "--seed", "8", "--scenes", "1", "--images", "1", "--width", str(W), "--height", str(H), "--quiet"]) == 0
    a, b = tree_digest(other), tree_digest(synth_root)
    assert a["test/000001/rgb/000000.png"] != b["test/000001/rgb/000000.png"]


def test_objects_from_a_models_folder(tmp_path, synth_root):
    out = str(tmp_path / "from_dir")
    rc = main(["synth", out, "--objects", os.path.join(synth_root, "models"), "--images", "1",
               "--width", "160", "--height", "120", "--min-per-image", "3", "--max-per-image", "3", "--quiet"])
    assert rc == 0
    ds = BopDataset(out, "test")
    assert len(ds.image(1, 0).instances) == 3
    src = os.path.join(synth_root, "models", "obj_000001.ply")
    assert open(os.path.join(out, "models", "obj_000001.ply"), "rb").read() == open(src, "rb").read()


def test_first_obj_id_moves_the_ids_and_keeps_the_shapes(tmp_path, synth_root, capsys):
    from cir.data.procedural import procedural_objects

    a, b = procedural_objects(3, seed=4), procedural_objects(3, seed=4, first_id=101)
    assert sorted(a) == [1, 2, 3] and sorted(b) == [101, 102, 103]
    for i in (1, 2, 3):
        assert np.array_equal(a[i].mesh.vertices, b[i + 100].mesh.vertices)
    out = str(tmp_path / "moved")
    assert main(["synth", out, "--first-obj-id", "101", "--num-objects", "2", "--images", "1",
                 "--width", "160", "--height", "120", "--quiet"]) == 0
    ds = BopDataset(out, "test")
    assert sorted(ds.obj_ids) == [101, 102]
    assert {i.obj_id for i in ds.image(1, 0).instances} <= {101, 102}
    with pytest.raises(ValueError, match="first_id must be an int"):
        procedural_objects(2, first_id=0)
    assert main(["synth", str(tmp_path / "v"), "--first-obj-id", "5", "--objects",
                 os.path.join(synth_root, "models"), "--quiet"]) == 2
    assert "first_obj_id applies to procedural objects" in capsys.readouterr().err


def test_bad_arguments(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "x"), "--scenes", "0", "--quiet"]) == 2  # usage error: exit 2, as every command
    assert "scenes must be at least 1" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "y"), "--objects", str(tmp_path / "nowhere"), "--quiet"]) == 2
    assert "models_info.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["synth", str(tmp_path / "z"), "--variety", "fancy", "--quiet"])
    assert "--variety" in capsys.readouterr().err
    from cir.data.synth import generate

    with pytest.raises(ValueError, match="variety must be one of"):
        generate(str(tmp_path / "w"), variety="fancy", progress=False)


def test_sensor_depth_model():
    rng = np.random.default_rng(0)
    clean = np.full((120, 160), 1.0, np.float32)
    clean[:, 80:] = 2.0  # a depth edge
    clean[:10] = 0.0  # no surface
    noisy = sensor_depth(clean, rng, DepthNoise(holes=(0, 0), dropout=0.0))
    assert (noisy[:10] == 0).all()
    np.testing.assert_array_equal(noisy, np.round(noisy * 1000) / 1000 * (noisy > 0))
    near, far = noisy[20:, 5:70], noisy[20:, 90:155]
    sd_near, sd_far = near[near > 0].std(), far[far > 0].std()
    assert 0.0008 < sd_near < sd_far  # noise grows with depth
    assert abs(near[near > 0].mean() - 1.0) < 5e-4
    # Dropouts concentrate at the edge.
    edge = noisy[20:, 77:83]
    assert (edge == 0).mean() > 0.3 and (near == 0).mean() < 0.01
    holed = sensor_depth(clean, np.random.default_rng(1), DepthNoise(holes=(5, 5), dropout=0.01))
    assert (holed[10:] == 0).mean() > (noisy[10:] == 0).mean()


@pytest.fixture(scope="module")
def video_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synth_video") / "ds")
    rc = main(["synth", root, "--video", "--scenes", "1", "--images", "9", "--seed", "4", "--width", str(W),
               "--height", str(H), "--num-objects", "6", "--min-per-image", "4", "--max-per-image", "4", "--quiet"])
    assert rc == 0
    return root


def test_video_frames_move_a_little_and_one_object_leaves_and_returns(video_root):
    check_annotations(video_root)
    ds = BopDataset(video_root, "test")
    frames = [ds.image(1, i) for i in range(9)]
    assert all(len(f.instances) == 4 for f in frames)  # every object annotated in every frame
    visib = np.array([[inst.visib_fract for inst in f.instances] for f in frames])  # (frames, objects)
    gone = [o for o in range(4) if visib[0, o] > 0.3 and visib[4, o] < 0.05 and visib[-1, o] > 0.3]
    assert len(gone) == 1, visib.round(2)
    for a, b in zip(frames, frames[1:]):  # the others move little from frame to frame
        for o, (ia, ib) in enumerate(zip(a.instances, b.instances)):
            if o in gone:
                continue
            step = np.linalg.norm(ia.pose[:3, 3] - ib.pose[:3, 3])
            R = ia.pose[:3, :3].T @ ib.pose[:3, :3]
            angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            assert step < 0.04 and angle < 8.0, (o, step, angle)
