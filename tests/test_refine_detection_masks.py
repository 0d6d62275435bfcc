"""`cir refine --detections`: each initial pose gets its detection's mask (the authors' test does this)."""
import json

import numpy as np
import pytest

from cir.cli import main
from cir.data.detections import Detection, box_iou, match_detections
from cir.data.noisy_detections import write_noisy_detections
from cir.data.results import write_results
from cir.refine import cli_refine
from cir.data.perturb import perturbed_ground_truth
from conftest import synth_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _det(obj_id, x1, y1, x2, y2, fill=True):
    mask = np.zeros((40, 60), bool)
    mask[int(y1):int(y2), int(x1):int(x2)] = fill
    return Detection(obj_id, (x1 + 0.5, y1 + 0.5, x2 - x1 - 1, y2 - y1 - 1), mask)


def test_box_iou():
    a = np.array([[0, 0, 10, 10], [0, 0, 0, 0]], float)
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30]], float)
    assert np.allclose(box_iou(a, b), [[50 / 150, 0], [0, 0]])


def test_match_detections_pairs_by_object_and_overlap_each_once():
    d_left, d_right, d_other = _det(1, 0, 0, 20, 20), _det(1, 30, 0, 50, 20), _det(2, 0, 0, 20, 20)
    poses = np.array([[31, 1, 49, 19], [1, 1, 21, 19], [0, 0, 20, 20], [2, 2, 18, 18]], float)
    # pose 3 (obj 1) overlaps d_left too, but pose 1 overlaps it more: it gets nothing
    got = match_detections([d_left, d_right, d_other], [1, 1, 2, 1], poses)
    assert got[0] is d_right and got[1] is d_left and got[2] is d_other and got[3] is None
    # too little overlap: no match
    assert match_detections([d_left], [1], np.array([[18, 18, 40, 40]], float)) == [None]
    assert match_detections([], [1], np.zeros((1, 4))) == [None]
    with pytest.raises(ValueError, match="2 obj_ids but 1 boxes"):
        match_detections([d_left], [1, 1], np.zeros((1, 4)))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory, "refine_masks", images=2, seed=3, width=320, height=240,
                         objects_per_image=(2, 2), num_procedural=3)


class _Spy:
    """Stands in for the refiner: records the masks it is given and returns the poses unchanged."""

    def __init__(self, objects):
        self.objects, self.masks = objects, []

    def refine(self, rgb, depth, K, obj_ids, poses, masks=None):
        from types import SimpleNamespace

        self.masks.append(masks)
        return SimpleNamespace(poses=poses, scores=np.ones(len(poses)), stalled=None, confidence=None, timings={})


def test_refine_gives_each_pose_its_detection_mask(dataset, tmp_path):
    import cir

    dets_path = tmp_path / "dets.json"
    write_noisy_detections(dataset.root, dets_path, seed=0, miss=0.0, false_positives=1.0, compressed=False)
    init = perturbed_ground_truth(dataset, seed=0)
    first = (init[0].scene_id, init[0].im_id)
    from cir.data.detections import by_image, read_detections

    dets = by_image(read_detections(dets_path))
    # drop one object's detections in the first image: that pose refines without a mask
    dropped = init[0].obj_id
    dets[first] = [d for d in dets[first] if d.obj_id != dropped]
    spy = _Spy(cir.Objects(dataset.load_objects()))
    messages = []
    run = cli_refine.refine_estimates(dataset, init, spy, progress=False, report=messages.append, detections=dets)
    assert run.images == 2 and len(spy.masks) == 2
    gt_masks = 0
    for masks, key in zip(spy.masks, sorted({(e.scene_id, e.im_id) for e in init})):
        rows = [e for e in init if (e.scene_id, e.im_id) == key]
        assert masks.shape == (len(rows), 240, 320) and masks.dtype == bool
        for m, e in zip(masks, rows):
            if key == first and e.obj_id == dropped:
                assert m.all()
                continue
            # the mask is the one of a detection of that object (noisy: eroded/dilated GT), near its GT mask
            own = [d.get_mask() for d in dets[key] if d.obj_id == e.obj_id]
            assert any(np.array_equal(m, o) for o in own)
            image = dataset.image(*key)
            gt = image.mask_visib([g.obj_id for g in image.instances].index(e.obj_id))
            inter, union = (m & gt).sum(), (m | gt).sum()
            assert inter / union > 0.5
            gt_masks += 1
    assert gt_masks == sum(1 for e in init) - 1
    assert any(f"obj_id {dropped}: no detection" in msg and "without a mask" in msg for msg in messages)


def test_refine_cli_detections_errors(dataset, tmp_path, capsys):
    init_csv = tmp_path / "init.csv"
    write_results(init_csv, perturbed_ground_truth(dataset, seed=0))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"scene_id": 1, "image_id": 0, "category_id": 999, "bbox": [1, 1, 5, 5]}]))
    rc = main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(tmp_path / "o.csv"),
               "--flow", "dis", "--detections", str(bad), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and f"{bad} entry 0" in err and "unknown obj_id 999" in err
    assert not (tmp_path / "o.csv").exists()
    rc = main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(tmp_path / "o.csv"),
               "--flow", "dis", "--detections", str(tmp_path / "missing.json"), "--quiet"])
    assert rc == 2 and "detections file not found" in capsys.readouterr().err


def test_refine_cli_with_detections_end_to_end(dataset, tmp_path, capsys):
    dets_path, init_csv, out_csv = tmp_path / "dets.json", tmp_path / "init.csv", tmp_path / "out.csv"
    write_noisy_detections(dataset.root, dets_path, seed=0)
    write_results(init_csv, perturbed_ground_truth(dataset, seed=0))
    rc = main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(out_csv),
               "--flow", "dis", "--preset", "fast", "--detections", str(dets_path), "--quiet"])
    assert rc in (0, 1), capsys.readouterr().err
    assert out_csv.exists()
