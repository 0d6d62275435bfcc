"""cir track on a synthetic video dataset: rows per frame, tracking metrics, resume by scene, bad input."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from cir.cli import main
from cir.data.results import PoseEstimate, read_results, write_results
from conftest import synth_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    ds = synth_dataset(tmp_path_factory, "track_cli", scenes=2, images=6, seed=6, width=320, height=240,
                       num_procedural=5, objects_per_image=(3, 3), video=True)
    root = Path(ds.root)
    init = root / "init.csv"
    rows = [PoseEstimate(s, 0, i.obj_id, i.pose, 1.0, 0.0) for s in (1, 2) for i in ds.image(s, 0).instances]
    write_results(str(init), rows)
    from cir.data.noisy_detections import write_noisy_detections

    dets = root / "dets.json"
    write_noisy_detections(str(root), str(dets), split="test", seed=0, miss=0.0, false_positives=0.0)
    return root, init, dets


def test_track_writes_rows_per_frame_that_score_well(video, tmp_path, capsys):
    root, init, dets = video
    out = tmp_path / "tracks.csv"
    rc = main(["track", "--dataset", str(root), "--init", str(init), "--detections", str(dets), "--out", str(out),
               "--flow", "dis", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    rows = read_results(str(out))
    assert {(r.scene_id) for r in rows} == {1, 2} and {r.im_id for r in rows} == set(range(6))
    assert all(r.time >= 0 for r in rows)
    scores = tmp_path / "scores.json"
    assert main(["eval", "--dataset", str(root), "--results", str(out), "--out", str(scores), "--tracking",
                 "--no-progress"]) in (0, 1)
    tracking = json.loads(scores.read_text())["tracking"]
    printed = capsys.readouterr().out
    assert tracking["auc_adds"] > 0.8, printed
    assert tracking["returns"] >= 1 and tracking["recovered"] >= 1, printed
    # a picture of the tracks: one GIF per scene, every frame
    from PIL import Image

    viz = tmp_path / "viz"
    assert main(["viz", "--dataset", str(root), "--results", str(out), "--out", str(viz), "--gif"]) == 0
    for scene in (1, 2):
        with Image.open(viz / f"scene_{scene:06d}.gif") as gif:
            assert gif.n_frames == 6 and gif.size == (160, 120)


def test_track_resumes_by_scene_and_names_bad_input(video, tmp_path, capsys, monkeypatch):
    root, init, _ = video
    out = tmp_path / "tracks.csv"
    from cir.track import dataset as track_dataset_module

    real = track_dataset_module.run_images

    def one_scene_then_stop(keys, process, **kw):
        def stop_after_first(rows):
            kw_sink(rows)
            raise KeyboardInterrupt
        kw_sink = kw["sink"]
        return real(keys, process, **{**kw, "sink": stop_after_first})

    monkeypatch.setattr(track_dataset_module, "run_images", one_scene_then_stop)
    args = ["track", "--dataset", str(root), "--init", str(init), "--out", str(out), "--flow", "dis", "--quiet"]
    assert main(args) == 130 and not out.exists()
    partial = read_results(str(out) + ".partial")
    assert {r.scene_id for r in partial} == {1}
    monkeypatch.setattr(track_dataset_module, "run_images", real)
    assert main(args + ["--resume"]) == 0
    assert {r.scene_id for r in read_results(str(out))} == {1, 2}
    capsys.readouterr()
    assert main(["track", "--dataset", str(root), "--out", str(tmp_path / "x.csv"), "--flow", "dis"]) == 2
    assert "give --init" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad:
        main(["track", "--dataset", str(root), "--init", str(init), "--out", str(tmp_path / "z.csv"), "--flow", "dis",
              "--hold-unseen", "2"])
    assert bad.value.code == 2 and "--hold-unseen: expected a number in (0, 1] or 'none', got '2'" in capsys.readouterr().err
    assert main(["track", "--dataset", str(root), "--init", str(init), "--out", str(tmp_path / "z.csv"), "--flow", "dis",
                 "--reacquire-score", "high"]) == 2
    assert "--reacquire-score must be a number in [0, 1], got 'high'" in capsys.readouterr().err
    only_one = tmp_path / "one.csv"
    write_results(str(only_one), [r for r in read_results(str(init)) if r.scene_id == 1])
    assert main(["track", "--dataset", str(root), "--init", str(only_one), "--out", str(tmp_path / "y.csv"),
                 "--flow", "dis", "--quiet"]) == 1
    assert "scene 2: no row of the initial poses in its first frame" in capsys.readouterr().err


def test_a_bad_tracker_setting_fails_the_run_instead_of_skipping_every_scene(video):
    import cir
    from cir.data.bop import BopDataset
    from cir.track.dataset import track_dataset

    root, init, _ = video
    ds = BopDataset(str(root))
    objects = cir.Objects(ds.load_objects())
    refiner = cir.Refiner(model="dis", objects=objects)
    with pytest.raises(ValueError, match="crop_size"):
        track_dataset(ds, lambda: cir.Tracker(objects=objects, refiner=refiner, schedule={"crop_size": "160,120"}),
                      init=read_results(str(init)), progress=False, report=lambda m: None)


def test_the_tracker_options_reach_the_tracker(video, tmp_path, monkeypatch):
    from cir.track import tracker as tracker_module

    root, init, _ = video
    made = []
    real = tracker_module.Tracker

    def recording(*args, **kw):
        made.append(kw)
        return real(*args, **kw)

    monkeypatch.setattr(tracker_module, "Tracker", recording)
    assert main(["track", "--dataset", str(root), "--init", str(init), "--out", str(tmp_path / "t.csv"),
                 "--flow", "dis", "--quiet", "--reacquire-score", "0.4", "--hold-unseen", "none",
                 "--reacquire", "full"]) == 0
    assert made and all(kw["reacquire_score"] == 0.4 and kw["hold_unseen"] is None
                        and kw["reacquire_schedule"] == "full" for kw in made)
    made.clear()
    assert main(["track", "--dataset", str(root), "--init", str(init), "--out", str(tmp_path / "u.csv"),
                 "--flow", "dis", "--quiet"]) == 0
    assert made and all(kw["reacquire_score"] is None for kw in made)  # the schedule's default


def test_the_second_refiner_is_dis_beside_a_learned_model_unless_told_none(video, tmp_path, monkeypatch):
    import argparse

    from cir.track import tracker as tracker_module
    from cir.track.cli_track import configure_parser, second_refiner
    from cir.track.tracker import _is_dis

    root, init, _ = video
    parser = argparse.ArgumentParser()
    configure_parser(parser)
    import cir
    from cir.data.bop import BopDataset

    objects = cir.Objects(BopDataset(str(root)).load_objects())
    base = ["--dataset", str(root), "--init", str(init), "--out", "x.csv"]
    assert _is_dis(second_refiner(parser.parse_args(base), objects))
    assert second_refiner(parser.parse_args(base + ["--second-refiner", "none"]), objects) is None
    assert second_refiner(parser.parse_args(base + ["--flow", "dis"]), objects) is None
    made = []
    real = tracker_module.Tracker
    monkeypatch.setattr(tracker_module, "Tracker", lambda *a, **kw: made.append(kw) or real(*a, **kw))
    assert main(["track", *base[:4], "--out", str(tmp_path / "t.csv"), "--flow", "dis", "--quiet",
                 "--second-refiner", "none"]) == 0
    assert made and all(kw["second_refiner"] is None for kw in made)
    with pytest.raises(SystemExit) as bad:
        main(["track", *base[:4], "--out", str(tmp_path / "u.csv"), "--quiet", "--second-refiner", "sometimes"])
    assert bad.value.code == 2


def test_an_unreadable_frame_is_skipped_with_a_message_and_the_tracks_go_on(video, tmp_path, capsys):
    import shutil

    root, init, _ = video
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    rgb = sorted((broken / "test" / "000001" / "rgb").iterdir())[2]  # scene 1, image 2
    rgb.write_bytes(b"not an image")
    out = tmp_path / "tracks.csv"
    rc = main(["track", "--dataset", str(broken), "--init", str(init), "--out", str(out), "--flow", "dis", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "scene 1 image 2" in err and "frame skipped" in err, err
    rows = read_results(str(out))
    assert {r.im_id for r in rows if r.scene_id == 1} == {0, 1, 3, 4, 5}  # the frames after it are tracked
    assert {r.im_id for r in rows if r.scene_id == 2} == set(range(6))
