"""End-to-end BOP19 scoring and ``cir eval`` on a tiny hand-written BOP dataset.

The dataset is written here file by file (integer mm everywhere, so that
expected errors are exact): two objects, a box and a cylinder with a
continuous symmetry about z, two images, depth rendered with ``cir.render``.
"""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import trimesh

from cir.data.ply import write_ply
from cir.eval.score import score_results
from cir.eval.settings import EvalSettings
from cir.geometry.symmetry import axis_angle_matrix

W, H = 120, 90
K = np.array([[150.0, 0.0, 59.5], [0.0, 150.0, 44.5], [0.0, 0.0, 1.0]])
DEPTH_SCALE = 0.1
INFO = {
    "1": {"diameter": 100.0},
    "2": {"diameter": 80.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
}
I3 = np.eye(3)
# image -> [(obj_id, R, t mm, visib_fract)]
GT = {
    0: [(1, I3, [-60, 0, 500], 1.0), (2, I3, [60, 0, 500], 0.9), (1, I3, [0, 40, 550], 0.05)],
    1: [(1, I3, [0, 0, 500], 1.0)],
}
TIMES = {0: 0.25, 1: 0.5}


def _meshes():
    box = trimesh.Trimesh(*_box(30, 20, 40), process=False)
    cyl = trimesh.creation.cylinder(radius=25.0, height=60.0, sections=24)
    return {1: box, 2: cyl}


def _box(a, b, c):
    m = trimesh.creation.box((2 * a, 2 * b, 2 * c))
    return np.round(m.vertices), m.faces  # integer vertices, exact in float32


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop") / "tiny"
    models = root / "models"
    models.mkdir(parents=True)
    meshes = _meshes()
    for obj_id, mesh in meshes.items():
        write_ply(str(models / f"obj_{obj_id:06d}.ply"), mesh)
    (models / "models_info.json").write_text(json.dumps(INFO))
    (root / "camera.json").write_text(json.dumps({"fx": 150.0, "fy": 150.0, "cx": 59.5, "cy": 44.5,
                                                  "width": W, "height": H, "depth_scale": DEPTH_SCALE}))
    scene = root / "test" / "000001"
    (scene / "depth").mkdir(parents=True)

    from cir.render import Renderer

    renderer = Renderer({k: m.copy().apply_scale(0.001) for k, m in meshes.items()}, W, H)
    cams, gts, infos = {}, {}, {}
    for im_id, insts in GT.items():
        poses = []
        for obj_id, R, t, _ in insts:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, np.asarray(t) / 1000.0
            poses.append(T)
        depth_m = renderer.render_scene([o for o, *_ in insts], np.stack(poses), K, rgb=False, labels=False).depth
        raw = np.round(depth_m * 1000.0 / DEPTH_SCALE).astype(np.uint16)
        cv2.imwrite(str(scene / "depth" / f"{im_id:06d}.png"), raw)
        cams[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": DEPTH_SCALE}
        gts[str(im_id)] = [{"obj_id": o, "cam_R_m2c": np.asarray(R).reshape(-1).tolist(), "cam_t_m2c": list(t)}
                           for o, R, t, _ in insts]
        infos[str(im_id)] = [{"visib_fract": v} for *_, v in insts]
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    (scene / "scene_gt.json").write_text(json.dumps(gts))
    (scene / "scene_gt_info.json").write_text(json.dumps(infos))
    return root


def _line(im_id, obj_id, R, t, score=1.0, time=None):
    time = TIMES[im_id] if time is None else time
    R = " ".join(repr(float(x)) for x in np.asarray(R, dtype=np.float64).reshape(-1))
    return f"1,{im_id},{obj_id},{score},{R},{' '.join(str(x) for x in t)},{time}"


def _write(tmp_path, lines, name="est_tiny-test.csv"):
    path = tmp_path / name
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "\n".join(lines) + "\n")
    return path


def _gt_lines():
    return [_line(im_id, o, R, t) for im_id, insts in GT.items() for o, R, t, _ in insts]


def test_ground_truth_scores_one(dataset, tmp_path):
    scores = score_results(dataset, _write(tmp_path, _gt_lines()))
    assert scores.average_recall == 1.0
    for metric in ("vsd", "mssd", "mspd"):
        assert scores.average_recall_of(metric) == 1.0
    # No targets file: instances with visib_fract >= 0.1, so the 5 % visible box is not one.
    assert scores.targets_count == 3
    assert scores.per_object() == {1: {"vsd": 1.0, "mssd": 1.0, "mspd": 1.0, "average": 1.0},
                                   2: {"vsd": 1.0, "mssd": 1.0, "mspd": 1.0, "average": 1.0}}
    assert scores.average_time_per_image == pytest.approx(0.375)
    out = scores.to_json()
    for key in ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
                "bop19_average_recall_mspd", "bop19_average_time_per_image", "per_object_average_recall"):
        assert key in out
    json.dumps(out)  # serialisable


def test_per_target_shares_add_up_to_the_ar(dataset, tmp_path):
    # one box off by 5 mm (an MSSD miss at the first threshold), the other right: shares differ by target
    lines = _gt_lines()[:3] + [_line(1, 1, I3, [5, 0, 500])]
    scores = score_results(dataset, _write(tmp_path, lines))
    rows = scores.per_target()
    assert {(r["scene_id"], r["im_id"], r["obj_id"]) for r in rows} == {(1, 0, 1), (1, 0, 2), (1, 1, 1)}
    assert sum(r["instances"] for r in rows) == scores.targets_count == 3
    assert sum(r["found"] for r in rows) / 3 == pytest.approx(scores.average_recall, abs=1e-12)
    shares = {(r["im_id"], r["obj_id"]): r["found"] / r["instances"] for r in rows}
    assert shares[(0, 1)] == shares[(0, 2)] == 1.0 and shares[(1, 1)] < 1.0


def test_no_estimates_score_zero(dataset, tmp_path):
    scores = score_results(dataset, _write(tmp_path, []))
    assert scores.average_recall == 0.0 and scores.targets_count == 3
    assert scores.average_time_per_image == -1.0


def test_translation_of_one_threshold_step_is_on_the_right_side(dataset, tmp_path):
    # Box in image 1 off by exactly 5 mm = 0.05 x diameter: MSSD / d == 0.05, not < 0.05.
    lines = _gt_lines()[:3] + [_line(1, 1, I3, [5, 0, 500])]
    table = score_results(dataset, _write(tmp_path, lines), settings=EvalSettings(metrics=("mssd",))).tables["mssd"]
    assert table.obj_recall[1][0].tolist() == [0.5] + [1.0] * 9
    lines = _gt_lines()[:3] + [_line(1, 1, I3, [4.999, 0, 500])]
    table = score_results(dataset, _write(tmp_path, lines), settings=EvalSettings(metrics=("mssd",))).tables["mssd"]
    assert table.obj_recall[1][0].tolist() == [1.0] * 10


def test_far_translation_takes_the_mssd_shortcut(dataset, tmp_path):
    lines = _gt_lines()[:3] + [_line(1, 1, I3, [100, 0, 500])]  # centres exactly a diameter apart
    scores = score_results(dataset, _write(tmp_path, lines), settings=EvalSettings(metrics=("mssd", "mspd")))
    assert scores.tables["mssd"].obj_recall[1][0].tolist() == [0.5] * 10


def test_symmetric_object_rotated_by_its_symmetry_is_correct(dataset, tmp_path):
    R = axis_angle_matrix(50 * 2 * math.pi / 315, [0, 0, 1])  # one of the discretised rotations
    lines = [line for line in _gt_lines() if ",2," not in line[:8]] + [_line(0, 2, R, [60, 0, 500])]
    scores = score_results(dataset, _write(tmp_path, lines), settings=EvalSettings(metrics=("mssd", "mspd")))
    assert scores.per_object()[2]["mssd"] == 1.0 and scores.per_object()[2]["mspd"] == 1.0
    # Rotating the box the same way is wrong.
    lines = _gt_lines()[1:] + [_line(0, 1, R, [-60, 0, 500])]
    scores = score_results(dataset, _write(tmp_path, lines), settings=EvalSettings(metrics=("mssd",)))
    assert scores.per_object()[1]["mssd"] < 1.0


def test_only_the_top_inst_count_estimates_are_scored(dataset, tmp_path):
    # A wrong box in image 1 with a higher score takes the only slot: the right one is never scored.
    lines = _gt_lines() + [_line(1, 1, I3, [0, 80, 500], score=2.0)]
    scores = score_results(dataset, _write(tmp_path, lines), settings=EvalSettings(metrics=("mssd",)))
    assert scores.per_object()[1]["mssd"] == 0.5
    assert scores.estimates_scored == 3
    # With a lower score it is ignored.
    lines = _gt_lines() + [_line(1, 1, I3, [0, 80, 500], score=0.5)]
    assert score_results(dataset, _write(tmp_path, lines), settings=EvalSettings(metrics=("mssd",))).average_recall == 1.0


def test_targets_file_sets_inst_count(dataset, tmp_path, monkeypatch):
    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 2},
               {"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 1}]
    path = dataset / "test_targets_bop19.json"
    path.write_text(json.dumps(targets))
    try:
        scores = score_results(dataset, _write(tmp_path, _gt_lines()), settings=EvalSettings(metrics=("mssd",)))
        assert scores.targets_count == 3 and scores.average_recall == 1.0
        assert list(scores.per_object()) == [1]  # the cylinder is no target now
    finally:
        path.unlink()


@pytest.mark.parametrize("R", ["nan 0 0 0 1 0 0 0 1", "1 0 0 0 1 0 0 0 1.5"])
def test_nan_or_non_orthonormal_rotation_is_a_miss(dataset, tmp_path, R):
    lines = _gt_lines()[:3] + [f"1,1,1,1.0,{R},0 0 500,0.5"]
    with pytest.warns(RuntimeWarning, match="line 5"):
        scores = score_results(dataset, _write(tmp_path, lines))
    for metric in ("vsd", "mssd", "mspd"):
        assert scores.tables[metric].obj_recall[1].max() == 0.5


def test_wrong_field_count_names_the_line(dataset, tmp_path):
    lines = _gt_lines()[:2] + ["1,1,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500"]
    with pytest.raises(ValueError, match=":4:"):
        score_results(dataset, _write(tmp_path, lines))


def test_inconsistent_times_are_an_error(dataset, tmp_path):
    lines = _gt_lines()[:2] + [_line(0, 1, I3, [0, 40, 550], time=0.3)]
    with pytest.raises(ValueError, match="different times"):
        score_results(dataset, _write(tmp_path, lines))


def test_unknown_object_is_an_error(dataset, tmp_path):
    with pytest.raises(ValueError, match="line 2: obj_id 7"):
        score_results(dataset, _write(tmp_path, [_line(0, 7, I3, [0, 0, 500])]))


def test_cli_writes_json_table_and_plot(dataset, tmp_path, capsys):
    from cir.cli import main

    out, plot = tmp_path / "scores.json", tmp_path / "recall.png"
    rc = main(["eval", "--dataset", str(dataset), "--results", str(_write(tmp_path, _gt_lines())),
               "--out", str(out), "--plot", str(plot), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "VSD" in printed and "MSSD" in printed and "1.0000" in printed
    data = json.loads(out.read_text())
    assert data["bop19_average_recall"] == 1.0
    assert data["per_object_average_recall"]["2"]["mspd"] == 1.0
    assert plot.stat().st_size > 1000 and plot.read_bytes()[:4] == b"\x89PNG"


def test_cli_tracking_metrics_in_the_table_and_the_json(dataset, tmp_path, capsys):
    from cir.cli import main

    out = tmp_path / "scores.json"
    rc = main(["eval", "--dataset", str(dataset), "--results", str(_write(tmp_path, _gt_lines())),
               "--out", str(out), "--no-progress", "--tracking"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "ADD-S" in printed and "100.00" in printed and "ADD(-S) (ADD-S for the symmetric objects): 100.00" in printed
    tracking = json.loads(out.read_text())["tracking"]
    assert tracking["auc_add"] == tracking["auc_adds"] == tracking["auc_add_s"] == 1.0 and tracking["missing"] == 0
    assert tracking["object_frames"] >= 1


def test_cli_reports_bad_input_without_a_traceback(dataset, tmp_path, capsys):
    from cir.cli import main

    rc = main(["eval", "--dataset", str(dataset), "--results", str(_write(tmp_path, ["1,2,3"])), "--no-progress"])
    assert rc == 2  # an input error: nothing done
    assert ":2:" in capsys.readouterr().err
