"""Fuzzing the BOP detections-JSON reader: random bytes and mutations of a valid file give clean errors only."""
import json

import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st
from pycocotools import mask as mask_utils

from _fuzz import edits, mutate

from cir.data.detections import read_detections


def _valid_json() -> bytes:
    mask = np.zeros((12, 16), bool)
    mask[3:8, 4:10] = True
    counts, run, last = [], 0, False  # uncompressed COCO RLE, column-major, starting with zeros
    for v in mask.flatten(order="F"):
        if v != last:
            counts.append(run)
            run, last = 0, v
        run += 1
    counts.append(run)
    dets = [{"scene_id": 1, "image_id": 2, "category_id": 3, "score": 0.9, "bbox": [4, 3, 6, 5],
             "segmentation": {"counts": counts, "size": [12, 16]}, "time": 0.1},
            {"scene_id": 1, "image_id": 2, "category_id": 3, "score": 0.4, "bbox": [4, 3, 6, 5],
             "segmentation": {"counts": mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))["counts"].decode(),
                              "size": [12, 16]}, "time": 0.1}]
    return json.dumps(dets).encode()


def _check_reader(tmp_path, data: bytes) -> None:
    path = tmp_path / "dets.json"
    path.write_bytes(data)
    try:
        out = read_detections(path, obj_ids=[3], image_size=(12, 16))
        for d in out:
            d.get_mask() if d.mask is None else d.mask  # decoding may be lazy: make it happen here
    except ValueError as err:  # the only error a file's contents may cause, and it names the file
        assert str(path) in str(err)
        return
    for d in out:
        assert d.obj_id == 3 and len(d.box) == 4


def test_the_valid_file_reads():
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dets.json"
        path.write_bytes(_valid_json())
        dets = read_detections(path, obj_ids=[3], image_size=(12, 16))
    assert len(dets) == 2 and dets[0].score == 0.9
    assert all(int(np.asarray(d.get_mask() if d.mask is None else d.mask).sum()) == 30 for d in dets)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400))
def test_fuzz_detections_reader_random_bytes(tmp_path, data):
    _check_reader(tmp_path, data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=edits([b",", b"[", b"]", b"{", b"}", b'"', b"-1", b"1e999", b"NaN", b"null", b"\xef\xbb\xbf",
                      b"9" * 30, b"\x00", b'"counts"', b"true"]))
def test_fuzz_detections_reader_mutations(tmp_path, changes):
    _check_reader(tmp_path, mutate(_valid_json(), changes))
