"""Detections to poses end to end on a small synthetic set (DIS refiner), and `cir estimate`."""
import json
import os
import shutil

import numpy as np
import pytest

import cir
from cir.cli import main
from cir.data.results import read_results
from cir.data.detections import by_image, read_detections
from cir.data.noisy_detections import noisy_detections, write_noisy_detections
from conftest import synth_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory, "estimate_synth", images=2, seed=21, width=320, height=240,
                         objects_per_image=(3, 3), num_procedural=3)


def test_noisy_detections_are_noisy_and_reproducible(dataset):
    a = noisy_detections(dataset, seed=4, miss=0.0, false_positives=1.0)
    b = noisy_detections(dataset, seed=4, miss=0.0, false_positives=1.0)
    assert [(d.obj_id, tuple(d.box)) for d in a] == [(d.obj_id, tuple(d.box)) for d in b]
    gt = [(im.scene_id, im.im_id, inst) for im in dataset.images() for inst in im.instances
          if inst.visib_fract >= 0.1]
    true = [d for d in a if d.score >= 0.5]
    assert len(true) >= len(gt)
    fp = [d for d in a if d.score < 0.5]
    assert fp  # two images at one false positive each on average (seeded)
    moved = [np.abs(np.asarray(inst.info["bbox_obj"]) - d.box).max() for (_, _, inst), d in zip(gt, true)]
    assert max(moved) > 0.5  # boxes are jittered
    none_missed = noisy_detections(dataset, seed=4, miss=1.0, false_positives=0.0)
    assert none_missed == []
    with pytest.raises(ValueError, match="miss"):
        noisy_detections(dataset, miss=2.0)


def _recall(dataset, estimates):
    from cir.eval import score_estimates

    return score_estimates(dataset, estimates).average_recall


def test_estimator_beats_no_rotation_baseline(dataset):
    from cir.data.results import PoseEstimate
    from cir.estimate.hypotheses import initial_translation, model_centre

    objects = cir.Objects(dataset.load_objects())
    refiner = cir.Refiner(model="dis", objects=objects, preset="fast")
    est = cir.Estimator(objects=objects, refiner=refiner, refine_top=3)
    dets = by_image(noisy_detections(dataset, seed=0, miss=0.0, false_positives=0.0))
    ours, base = [], []
    for (scene_id, im_id), ds in dets.items():
        image = dataset.image(scene_id, im_id)
        rgb, depth = image.rgb(), image.depth()
        out = est.estimate(rgb, depth, image.K, ds)
        assert out.poses.shape == (len(ds), 4, 4) and np.all(np.isfinite(out.poses))
        assert np.all((out.scores >= 0) & (out.scores <= 1))
        assert set(out.timings) >= {"hypotheses", "scoring", "refine", "final", "total"}
        assert np.all(out.hypotheses >= 0) and np.all(out.ranks < 3)
        ours += [PoseEstimate(scene_id, im_id, d.obj_id, p, s) for d, p, s in zip(ds, out.poses, out.scores)]
        # the baseline: the same translation, the identity rotation, refined by the same refiner
        init = []
        for d in ds:
            obj = objects[d.obj_id]
            c, _ = initial_translation(d.box_xyxy, image.K, obj, depth, d.get_mask())
            T = np.eye(4)
            T[:3, 3] = c - model_centre(obj)
            init.append(T)
        res = refiner.refine(rgb, depth, image.K, [d.obj_id for d in ds], np.stack(init))
        base += [PoseEstimate(scene_id, im_id, d.obj_id, p) for d, p in zip(ds, res.poses)]
    ar, ar_base = _recall(dataset, ours), _recall(dataset, base)
    assert ar > ar_base + 0.15, (ar, ar_base)
    # RGB works too (translation from the box)
    image = dataset.image(*next(iter(dets)))
    out = est.estimate(image.rgb(), None, image.K, next(iter(dets.values())))
    assert out.translation_source == ["box"] * len(out.poses) and np.all(np.isfinite(out.poses))


def test_estimator_inputs(dataset):
    objects = cir.Objects(dataset.load_objects())
    est = cir.Estimator(objects=objects, refiner=None, refine_top=0, hypotheses=100)
    image = dataset.image(*dataset.image_keys[0])
    rgb, depth, K = image.rgb(), image.depth(), image.K
    empty = est.estimate(rgb, depth, K, [])
    assert empty.poses.shape == (0, 4, 4)
    oid = objects[sorted(objects)[0]].obj_id
    box_only = est.estimate(rgb, depth, K, {"obj_ids": [oid], "boxes": [[100, 80, 60, 50]]})
    assert box_only.poses.shape == (1, 4, 4) and np.isfinite(box_only.scores).all()
    with pytest.raises(ValueError, match="unknown obj_id 99"):
        est.estimate(rgb, depth, K, [cir.Detection(99, (10, 10, 20, 20))])
    with pytest.raises(ValueError, match="outside"):
        est.estimate(rgb, depth, K, [cir.Detection(oid, (400, 10, 20, 20))])
    with pytest.raises(ValueError, match="mask is 10x10"):
        est.estimate(rgb, depth, K, [cir.Detection(oid, (10, 10, 5, 5), mask=np.ones((10, 10)))])
    with pytest.raises(ValueError, match="refine_top"):
        cir.Estimator(objects=objects, refine_top=-1)
    with pytest.raises(ValueError, match="hypotheses"):
        cir.Estimator(objects=objects, refiner=None, refine_top=0, hypotheses=0)


@pytest.fixture(scope="module")
def hidden_split(dataset, tmp_path_factory):
    """A copy of the dataset whose test split has only rgb/, depth/ and scene_camera.json (as BOP's hidden
    test sets), with the detections written from the original's ground truth."""
    root = tmp_path_factory.mktemp("hidden")
    dets = str(root / "dets.json")
    write_noisy_detections(dataset.root, dets, seed=1, false_positives=0.5, compressed=False)
    for name in ("models", "camera.json", "test_targets_bop19.json"):
        src = os.path.join(dataset.root, name)
        (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, os.path.join(root, name))
    for scene in os.listdir(os.path.join(dataset.root, "test")):
        for part in ("rgb", "depth", "scene_camera.json"):
            src = os.path.join(dataset.root, "test", scene, part)
            dst = os.path.join(root, "test", scene, part)
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, dst)
    return str(root), dets


def test_estimate_cli_on_a_hidden_split(hidden_split, tmp_path, capsys):
    root, dets = hidden_split
    out_csv = tmp_path / "out.csv"
    # break the second image
    scene = sorted(os.listdir(os.path.join(root, "test")))[0]
    rgb_dir = os.path.join(root, "test", scene, "rgb")
    broken = os.path.join(rgb_dir, sorted(os.listdir(rgb_dir))[1])
    saved = open(broken, "rb").read()
    with open(broken, "wb") as f:
        f.write(b"not a png")
    try:
        rc = main(["estimate", "--dataset", root, "--detections", dets, "--out", str(out_csv), "--flow", "dis",
                   "--preset", "fast", "--hypotheses", "150", "--refine-top", "1", "--threads", "1", "--quiet"])
    finally:
        with open(broken, "wb") as f:
            f.write(saved)
    captured = capsys.readouterr()
    assert rc == 1, captured.err  # finished, one image skipped (the exit codes of every command)
    assert "image 1" in captured.err and "skipped" in captured.err and "could not decode" in captured.err
    rows = read_results(out_csv)
    targets = json.load(open(os.path.join(root, "test_targets_bop19.json")))
    want = sum(t["inst_count"] for t in targets if t["im_id"] == 0)
    assert 0 < len(rows) <= want and {r.im_id for r in rows} == {0}
    assert len({r.time for r in rows}) == 1 and rows[0].time > 0  # one wall time per image
    assert all(0 <= r.score <= 1 for r in rows)
    # without the targets file every detection is estimated (false positives too), above --min-score
    all_dets = read_detections(dets)
    rc = main(["estimate", "--dataset", root, "--detections", dets, "--out", str(out_csv), "--flow", "dis",
               "--hypotheses", "60", "--refine-top", "0", "--no-targets", "--min-score", "0.3", "--quiet"])
    assert rc == 0
    assert len(read_results(out_csv)) == sum(d.score >= 0.3 for d in all_dets)


@pytest.mark.parametrize("content, message", [
    ("[{]", "not valid JSON"),
    ('[{"scene_id": 1, "image_id": 0, "category_id": 77, "score": 1, "bbox": [1, 1, 5, 5]}]', "entry 0.*unknown obj_id 77"),
    ('[{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 1, "bbox": [1, 1, 5, 5], '
     '"segmentation": {"counts": [12, 3], "size": [3, 5]}}]', "entry 0.*RLE's size is 3x5 .*image is 240x320"),
    ('[{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 1, "bbox": [1, 1, 5, 5], '
     '"segmentation": {"counts": [76800], "size": [240, 320]}}]', "entry 0.*mask is empty"),
    ('[{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 1, "bbox": [500, 1, 5, 5]}]', "entry 0.*outside"),
])
def test_estimate_cli_errors(hidden_split, tmp_path, capsys, content, message):
    root, _ = hidden_split
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    rc = main(["estimate", "--dataset", root, "--detections", str(bad), "--out", str(tmp_path / "o.csv"),
               "--flow", "dis", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(bad) in err
    import re

    assert re.search(message, err), err
    assert "Traceback" not in err


def test_estimate_cli_argument_errors(hidden_split, tmp_path, capsys):
    root, dets = hidden_split
    base = ["estimate", "--dataset", root, "--detections", dets, "--out", str(tmp_path / "o.csv"), "--quiet"]
    assert main(base + ["--hypotheses", "0"]) == 2
    assert "--hypotheses" in capsys.readouterr().err
    assert main(base + ["--refine-top", "-2"]) == 2
    assert main(base + ["--fine-top", "-1"]) == 2
    assert "--fine-top must be 0 or more" in capsys.readouterr().err
    for bad in ("1.5", "high", "nan"):
        assert main(base + ["--accept-score", bad]) == 2
        assert "--accept-score must be a number in [0, 1] or 'none'" in capsys.readouterr().err
    for bad in ("0", "1.5", "some"):
        assert main(base + ["--coarse-keep", bad]) == 2
        assert "--coarse-keep must be an int >= 1, 'all' or 'auto'" in capsys.readouterr().err
    assert main(["estimate", "--dataset", str(tmp_path / "nothing"), "--detections", dets, "--out", "x.csv"]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(base[:4] + [str(tmp_path / "missing.json")] + base[5:]) == 2
    assert "missing.json" in capsys.readouterr().err
    # the output path is checked before any work: a folder, or a path under a regular file
    assert main(base[:6] + [str(tmp_path)] + base[7:]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(base[:6] + [dets + "/o.csv"] + base[7:]) == 2
    assert "--out" in capsys.readouterr().err


def test_synth_writes_detections(tmp_path, capsys):
    out = tmp_path / "ds"
    dets = tmp_path / "dets.json"
    rc = main(["synth", str(out), "--images", "1", "--width", "160", "--height", "120", "--num-objects", "2",
               "--min-per-image", "2", "--max-per-image", "2", "--quiet", "--detections", str(dets),
               "--det-rle", "uncompressed", "--det-miss", "0", "--det-false-positives", "0"])
    assert rc == 0, capsys.readouterr()
    raw = json.load(open(dets))
    assert raw and all(isinstance(e["segmentation"]["counts"], list) for e in raw)
    assert {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation"} <= set(raw[0])
    read = read_detections(dets, obj_ids=[1, 2], image_size=(120, 160))
    assert all(d.get_mask((120, 160)).any() for d in read)
    assert main(["synth", str(tmp_path / "ds2"), "--images", "1", "--width", "64", "--height", "48", "--quiet",
                 "--detections", str(dets), "--det-miss", "3"]) == 2
    assert "miss" in capsys.readouterr().err


def test_demo_from_detections(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--from-detections", "--flow", "dis", "--images", "1", "--preset", "fast", "--threads", "1",
               "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "best hyp." in text and "final" in text and "AR (mean)" in text
    assert (out / "detections.json").is_file() and (out / "estimated.csv").is_file()
    pngs = sorted(p.name for p in out.iterdir() if p.suffix == ".png")
    assert pngs == ["overlay_000001_000000.png"]
    assert len(read_results(out / "estimated.csv")) == len(read_detections(out / "detections.json"))


def test_demo_refines_perturbed_ground_truth(tmp_path, capsys):
    """`cir demo` without detections: perturb, refine with DIS, score; every output written."""
    out = tmp_path / "demo"
    rc = main(["demo", "--flow", "dis", "--images", "1", "--preset", "fast", "--threads", "1", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "AR (mean)" in text
    init, refined = read_results(out / "init.csv"), read_results(out / "refined.csv")
    assert init and len(refined) == len(init)
    scores = json.load(open(out / "scores.json"))
    assert {"initial", "refined", "mode", "preset"} <= set(scores) and scores["mode"] == "rgbd"
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".png") == ["overlay_000001_000000.png"]


def test_demo_labels_overlapping_stage_times_as_thread_time():
    """Objects refined side by side sum their stages past the wall time: the demo says so."""
    from cir.demo import stage_line

    one = stage_line({"crop": 1.0, "flow": 3.0, "total": 4.2}, 2)
    assert one.startswith("seconds per object by stage: ") and "flow 1.500" in one
    side = stage_line({"crop": 2.0, "flow": 6.0, "total": 4.2}, 2)
    assert side.startswith("thread-seconds per object") and "2.100 s of wall time" in side and "flow 3.000" in side


def test_estimate_cli_keeps_finished_images_and_resumes(hidden_split, tmp_path, monkeypatch, capsys):
    """Ctrl-C after the first image leaves a valid OUT.partial (exit 130); --resume finishes the rest only."""
    from cir.data.results import read_results
    from cir.estimate import cli_estimate

    root, dets = hidden_split
    out_csv = tmp_path / "est.csv"
    args = ["estimate", "--dataset", root, "--detections", dets, "--out", str(out_csv), "--flow", "dis",
            "--hypotheses", "60", "--refine-top", "1", "--preset", "fast", "--quiet", "--no-targets"]
    real = cli_estimate.estimate_dataset
    seen = []

    def interrupted_after_one(*a, sink=None, **kw):
        def first_then_stop(rows):
            sink(rows)
            seen.append(rows[0].im_id)
            raise KeyboardInterrupt
        return real(*a, sink=first_then_stop, **kw)

    monkeypatch.setattr(cli_estimate, "estimate_dataset", interrupted_after_one)
    assert main(args) == 130
    assert "interrupted" in capsys.readouterr().err and not out_csv.exists()
    partial = read_results(str(out_csv) + ".partial")
    assert {r.im_id for r in partial} == set(seen)
    assert main(args) == 2  # a partial file is never overwritten without --resume
    monkeypatch.setattr(cli_estimate, "estimate_dataset", real)
    assert main(args + ["--resume"]) in (0, 1)
    assert "resuming" in capsys.readouterr().err
    rows = read_results(str(out_csv))
    assert len({r.im_id for r in rows}) >= 2 and set(seen) <= {r.im_id for r in rows}
    assert not os.path.exists(str(out_csv) + ".partial")


def test_estimate_cli_funnel_options():
    """--fine-schedule and --set: the fields a user set stay theirs; --accept-score 'none' is None."""
    import argparse

    from cir.estimate.cli_estimate import _fine_schedule, parse_accept_score, parse_coarse_keep
    from cir.estimate.estimator import FUNNEL_SCHEDULE

    args = argparse.Namespace(fine_schedule="funnel", schedule=["outer_loops=3"])
    assert _fine_schedule(args) == {k: v for k, v in FUNNEL_SCHEDULE.items() if k != "outer_loops"}
    assert _fine_schedule(argparse.Namespace(fine_schedule="funnel", schedule=[])) == FUNNEL_SCHEDULE
    assert _fine_schedule(argparse.Namespace(fine_schedule="refiner", schedule=[])) is None
    assert parse_accept_score("none") is None and parse_accept_score("0.25") == 0.25
    for text in ("1.5", "-0.1", "nan", "high"):
        with pytest.raises(ValueError, match="--accept-score must be a number in"):
            parse_accept_score(text)
    with pytest.raises(ValueError, match="--sweep must be a number in \\[0, 1\\], got 'none'"):
        parse_accept_score("none", "--sweep", allow_none=False)
    assert parse_coarse_keep("all") is None and parse_coarse_keep("Auto") == "auto" and parse_coarse_keep(" 2") == 2
