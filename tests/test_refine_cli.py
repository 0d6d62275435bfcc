"""`cir refine` end to end on a tiny synthetic BOP dataset: CSV in, CSV out, bad rows reported."""
import os

import cv2
import numpy as np
import pytest

from cir.cli import main
from cir.data.results import HEADER, read_results, write_results
from cir.data.perturb import perturbed_ground_truth
from conftest import synth_dataset


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory, "cli_synth", images=3, seed=2, width=320, height=240,
                         objects_per_image=(2, 2), num_procedural=3)


def test_refine_cli_end_to_end(dataset, tmp_path, capsys):
    init = perturbed_ground_truth(dataset, seed=0)
    keys = sorted({(e.scene_id, e.im_id) for e in init})
    assert len(keys) == 3
    # image 3: empty depth; one pose behind the camera; an unknown object; an unknown image
    empty_key = keys[2]
    depth_path = dataset.scene(empty_key[0]).files("depth")[(empty_key[1],)]
    cv2.imwrite(depth_path, np.zeros((240, 320), np.uint16))
    first = [e for e in init if (e.scene_id, e.im_id) == keys[0]]
    behind = first[0]
    behind.pose = behind.pose.copy()
    behind.pose[2, 3] = -0.4
    rows = list(init)
    extra = [type(init[0])(keys[1][0], keys[1][1], 99, init[0].pose), type(init[0])(1, 999, init[0].obj_id, init[0].pose)]
    init_csv, out_csv = tmp_path / "init.csv", tmp_path / "out.csv"
    write_results(init_csv, rows + extra)

    rc = main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(out_csv),
               "--preset", "fast", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1  # finished, some rows skipped
    assert "obj_id 99 is not in" in err
    assert "image 999 is not in" in err
    assert "behind the camera" in err
    assert "depth" in err and "empty" in err
    assert f"{init_csv}:" in err  # rows are named by their CSV line

    with open(out_csv) as f:
        lines = f.read().splitlines()
    assert lines[0] == HEADER
    assert all(len(line.split(",")) == 7 for line in lines[1:])
    out = read_results(out_csv)
    expect = [e for e in init if (e.scene_id, e.im_id) != empty_key and e is not behind]
    assert [(e.scene_id, e.im_id, e.obj_id) for e in out] == [(e.scene_id, e.im_id, e.obj_id) for e in expect]
    for e in out:
        R = e.pose[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
        assert 0.1 < e.pose[2, 3] < 5  # metres after reading the mm in the file
        assert 0 <= e.score <= 1 and e.time > 0
    # one time per image, as the BOP format wants
    per_image = {}
    for e in out:
        per_image.setdefault((e.scene_id, e.im_id), set()).add(e.time)
    assert all(len(t) == 1 for t in per_image.values())
    # refinement moved the poses towards the ground truth
    gt = {(im.scene_id, im.im_id, i.obj_id): i.pose for im in dataset.images() for i in im.instances}
    err_in = [np.linalg.norm(e.pose[:3, 3] - gt[(e.scene_id, e.im_id, e.obj_id)][:3, 3]) for e in expect]
    err_out = [np.linalg.norm(e.pose[:3, 3] - gt[(e.scene_id, e.im_id, e.obj_id)][:3, 3]) for e in out]
    assert np.median(err_out) < np.median(err_in)


def test_refine_cli_errors(dataset, tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    assert main(["refine", "--dataset", dataset.root, "--init", str(missing), "--out", str(tmp_path / "o.csv")]) == 2
    assert "not found" in capsys.readouterr().err
    init_csv = tmp_path / "init.csv"
    write_results(init_csv, perturbed_ground_truth(dataset, seed=0)[:1])
    rc = main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(tmp_path / "o.csv"),
               "--weights", str(tmp_path / "missing.pth"), "--quiet"])
    assert rc == 2
    assert "missing.pth" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", "x.csv", "--weights", "w", "--flow", "dis"])


def test_viz_writes_overlays(dataset, tmp_path):
    init = perturbed_ground_truth(dataset, seed=1)
    init_csv, out_dir = tmp_path / "init.csv", tmp_path / "viz"
    write_results(init_csv, init)
    refined = [type(e)(e.scene_id, e.im_id, e.obj_id, i.pose) for e in init for im in [dataset.image(e.scene_id, e.im_id)]
               for i in im.instances if i.obj_id == e.obj_id][: len(init)]
    res_csv = tmp_path / "refined.csv"
    write_results(res_csv, refined)
    assert main(["viz", "--dataset", dataset.root, "--results", str(res_csv), "--init", str(init_csv),
                 "--out", str(out_dir)]) == 0
    pngs = sorted(os.listdir(out_dir))
    assert len(pngs) == len({(e.scene_id, e.im_id) for e in refined})
    key = (refined[0].scene_id, refined[0].im_id)
    img = cv2.imread(str(out_dir / f"{key[0]:06d}_{key[1]:06d}.png"))[..., ::-1]
    raw = dataset.image(*key).rgb()
    changed = np.any(img != raw, axis=-1)
    green = (img[..., 1] > 200) & (img[..., 0] < 120) & (img[..., 2] < 120) & changed
    assert green.sum() > 50  # refined contours drawn
