"""Detections: both COCO RLE forms decoded as pycocotools does, the targets filter, clear errors."""
import json

import numpy as np
import pytest
from pycocotools import mask as mask_utils

import cir
from cir.data.detections import (Detection, as_detections, decode_rle, encode_rle, filter_detections,
                                     read_detections, rle_area, write_detections)


def _known_masks():
    rng = np.random.default_rng(0)
    a = np.zeros((7, 5), bool)
    a[1:4, 2:5] = True  # touches the right border
    b = np.ones((4, 6), bool)  # starts with foreground
    c = rng.random((30, 41)) > 0.6
    d = np.zeros((3, 3), bool)
    d[2, 2] = True  # last pixel only
    return [a, b, c, d]


def _bop_uncompressed(mask):
    """bop_toolkit's binary_mask_to_rle written out independently: column-major runs, background first."""
    flat = mask.ravel(order="F").astype(int)
    counts, last, run = [], 0, 0
    for v in flat:
        if v != last:
            counts.append(run)
            run, last = 0, v
        run += 1
    counts.append(run)
    return {"counts": counts, "size": list(mask.shape)}


@pytest.mark.parametrize("i", range(4))
def test_both_rle_forms_decode_like_pycocotools(i):
    m = _known_masks()[i]
    comp = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    ref = mask_utils.decode(comp).astype(bool)
    assert np.array_equal(ref, m)
    compressed = {"counts": comp["counts"].decode(), "size": comp["size"]}
    uncompressed = _bop_uncompressed(m)
    assert np.array_equal(decode_rle(compressed), ref)
    assert np.array_equal(decode_rle(uncompressed), ref)
    assert rle_area(compressed) == rle_area(uncompressed) == int(m.sum())
    # our writers give the same two forms back
    assert encode_rle(m, compressed=False) == uncompressed
    assert np.array_equal(decode_rle(encode_rle(m)), m)


def test_rle_errors_name_the_entry():
    m = _known_masks()[2]
    bad = _bop_uncompressed(m)
    bad["counts"][-1] += 3
    with pytest.raises(ValueError, match="entry 7.*sum to"):
        decode_rle(bad, "entry 7")
    comp = encode_rle(m)
    with pytest.raises(ValueError, match="sum to"):
        decode_rle({"counts": comp["counts"], "size": [30, 40]}, "x")  # size disagrees with the runs
    with pytest.raises(ValueError, match="not valid"):
        decode_rle({"counts": comp["counts"][:-1] + "~", "size": [30, 41]}, "x")
    with pytest.raises(ValueError, match="COCO RLE"):
        decode_rle([1, 2, 3], "x")
    with pytest.raises(ValueError, match="size"):
        decode_rle({"counts": [4], "size": [2]}, "x")


def _entry(scene, im, obj, score, box=(10, 10, 20, 20), mask=None, size=(48, 64), compressed=True):
    if mask is None:
        mask = np.zeros(size, bool)
        x, y, w, h = (int(v) for v in box)
        mask[y:y + h, x:x + w] = True
    return {"scene_id": scene, "image_id": im, "category_id": obj, "score": score, "bbox": list(box),
            "segmentation": encode_rle(mask, compressed=compressed), "time": 0.5}


def _write(tmp_path, entries, name="dets.json"):
    p = tmp_path / name
    p.write_text(json.dumps(entries))
    return str(p)


def test_read_detections_both_forms_and_lazy_masks(tmp_path):
    path = _write(tmp_path, [_entry(1, 0, 3, 0.9), _entry(1, 0, 4, 0.8, compressed=False)])
    dets = read_detections(path, obj_ids=[3, 4], image_size=(48, 64))
    assert [d.obj_id for d in dets] == [3, 4] and dets[0].mask is None  # not decoded yet
    for d in dets:
        m = d.get_mask((48, 64))
        assert m.shape == (48, 64) and m.sum() == 400 and m[10:30, 10:30].all()
        assert d.time == 0.5 and d.scene_id == 1 and d.im_id == 0
    with pytest.raises(ValueError, match="image is 40x64"):
        dets[0].get_mask((40, 64))
    # the writer round-trips
    out = tmp_path / "again.json"
    write_detections(out, dets)
    again = read_detections(out)
    assert np.array_equal(again[1].get_mask(), dets[1].get_mask())


@pytest.mark.parametrize("content, message", [
    ("[{", "not valid JSON"),
    ('{"a": 1}', "expected a list"),
    ('[{"scene_id": 1, "image_id": 0, "score": 1, "bbox": [0, 0, 2, 2]}]', "entry 0.*missing key 'category_id'"),
    ('[{"scene_id": 1, "image_id": 0, "category_id": 3, "score": 1}]', "entry 0.*missing key 'bbox'"),
    ('[{"scene_id": 1, "image_id": 0, "category_id": 3, "score": 1, "bbox": [0, 0, -2, 2]}]', "entry 0.*width or height"),
    ('[{"scene_id": 1, "image_id": 0, "category_id": 3, "score": "high", "bbox": [0, 0, 2, 2]}]', "entry 0.*'score'"),
    ('[{"scene_id": 1.5, "image_id": 0, "category_id": 3, "bbox": [0, 0, 2, 2]}]', "entry 0.*'scene_id' must be an integer"),
])
def test_malformed_files(tmp_path, content, message):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(ValueError, match=message) as err:
        read_detections(p, obj_ids=[3])
    assert str(p) in str(err.value)


def test_entry_errors_name_file_and_entry(tmp_path):
    good = _entry(1, 0, 3, 0.9)
    cases = [
        (_entry(1, 0, 99, 0.9), "entry 1.*unknown obj_id 99"),
        (_entry(1, 0, 3, 0.9, size=(40, 64)), "entry 1.*RLE's size is 40x64.*image is 48x64"),
        (_entry(1, 0, 3, 0.9, mask=np.zeros((48, 64), bool)), "entry 1.*mask is empty"),
        (_entry(1, 0, 3, 0.9, box=(70, 10, 20, 20), mask=np.ones((48, 64), bool)), "entry 1.*outside the 64x48 image"),
        (_entry(1, 0, 3, 0.9, box=(-40, 10, 20, 20), mask=np.ones((48, 64), bool)), "entry 1.*outside"),
    ]
    for bad, message in cases:
        path = _write(tmp_path, [good, bad])
        with pytest.raises(ValueError, match=message) as err:
            read_detections(path, obj_ids=[3, 4], image_size=(48, 64))
        assert path in str(err.value)
    # a box partly outside the image is fine (amodal boxes of truncated objects)
    path = _write(tmp_path, [_entry(1, 0, 3, 0.9, box=(50, 10, 30, 20), mask=np.ones((48, 64), bool))])
    assert len(read_detections(path, obj_ids=[3], image_size=lambda s, i: (48, 64))) == 1
    with pytest.raises(FileNotFoundError, match="nope.json"):
        read_detections(tmp_path / "nope.json")


def test_targets_filter_keeps_best_inst_count():
    d = lambda s, i, o, sc: Detection(o, (0, 0, 5, 5), score=sc, scene_id=s, im_id=i)  # noqa: E731
    dets = [d(1, 0, 3, 0.2), d(1, 0, 3, 0.9), d(1, 0, 3, 0.5), d(1, 0, 4, 0.7), d(1, 1, 3, 0.4), d(2, 0, 3, 0.8)]
    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 3, "inst_count": 2},
               {"scene_id": 1, "im_id": 1, "obj_id": 3, "inst_count": 1},
               {"scene_id": 1, "im_id": 0, "obj_id": 4, "inst_count": 1}]
    kept = filter_detections(dets, targets=targets)
    assert [(k.scene_id, k.im_id, k.obj_id, k.score) for k in kept] == [(1, 0, 3, 0.9), (1, 0, 3, 0.5), (1, 0, 4, 0.7), (1, 1, 3, 0.4)]
    kept = filter_detections(dets, targets=targets, min_score=0.45)
    assert [k.score for k in kept] == [0.9, 0.5, 0.7]
    assert [k.score for k in filter_detections(dets, min_score=0.5)] == [0.9, 0.5, 0.7, 0.8]
    assert len(filter_detections(dets)) == 6
    with pytest.raises(ValueError, match="targets entry 0"):
        filter_detections(dets, targets=[{"scene_id": 1}])


def test_detection_api():
    det = cir.Detection(5, (1, 2, 10, 20))
    assert det.score == 1.0 and det.mask is None
    assert np.allclose(det.box_xyxy, [0.5, 1.5, 11.5, 22.5])
    with pytest.raises(ValueError, match="box"):
        cir.Detection(5, (1, 2, 3))
    with pytest.raises(ValueError, match="width or height"):
        cir.Detection(5, (1, 2, 0, 3))
    with pytest.raises(ValueError, match="mask is empty"):
        cir.Detection(5, (1, 2, 3, 3), mask=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="obj_id"):
        cir.Detection("5", (1, 2, 3, 3))
    with pytest.raises(ValueError, match="finite"):
        cir.Detection(5, (1, 2, 3, 3), score=float("nan"))
    arrays = as_detections({"obj_ids": [1, 2], "boxes": np.ones((2, 4)), "scores": [0.3, 0.4]})
    assert [a.obj_id for a in arrays] == [1, 2] and arrays[1].score == 0.4
    with pytest.raises(ValueError, match="boxes must be"):
        as_detections({"obj_ids": [1, 2], "boxes": np.ones((3, 4))})
    with pytest.raises(ValueError, match=r"detections\[1\]"):
        as_detections([det, (1, 2)])
