"""sweep_stop's analysis: which loops a threshold skips, in millimetres or in diameters, and their cost."""

import numpy as np
import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def sweep():
    return load_benchmark("sweep_stop")


def _shift(mm: float) -> np.ndarray:
    G = np.eye(4)
    G[0, 3] = mm / 1e3
    return G


def _trace(motions_mm: list[list[float]], obj_ids: list[int]) -> dict:
    """3 outer x 4 inner loops; object i's last inner step of loop k moves it by motions_mm[i][k] mm."""
    steps, finals = [], []
    for motions in motions_mm:
        poses, x = [], 0.0
        for k in range(3):
            for j in range(4):
                poses.append(_shift(x))
                if j == 3:
                    x += motions[k]
        steps.append(np.stack(poses + [_shift(x)]))  # the pose after the last loop closes the record
        finals.append(_shift(x))
    return {"outer_loops": 3, "inner_loops": 4, "steps": np.stack([s[:12] for s in steps]),
            "final": np.stack(finals), "obj_id": np.array(obj_ids), "loop_views": np.array([3, 3, 7])}


def test_a_diameter_threshold_scales_with_each_object(sweep):
    # both objects move 4 mm in each loop's last step; one is 1 m across, the other 0.1 m
    trace = _trace([[4, 4, 4], [4, 4, 4]], [1, 2])
    points = {1: np.zeros((1, 3)), 2: np.zeros((1, 3))}
    _, loops_mm = sweep.stopped(trace, points, "last1", 5.0)
    assert loops_mm.tolist() == [1, 1]
    _, loops_rel = sweep.stopped(trace, points, "last1", 1.0, diameters={1: 1.0, 2: 0.1})
    assert loops_rel.tolist() == [1, 3]  # 4 mm < 1 % of 1 m (10 mm), not of 0.1 m (1 mm)


def test_a_stop_keeps_the_pose_its_loop_left(sweep):
    trace = _trace([[1, 50, 50]], [1])
    poses, loops = sweep.stopped(trace, {1: np.zeros((1, 3))}, "last1", 2.0)
    assert loops.tolist() == [1]
    assert poses[0][0, 3] == pytest.approx(1e-3)


def test_cost_share_weighs_each_loop_by_its_views(sweep):
    views = np.array([3, 3, 7])
    assert sweep.cost_share(np.array([3]), views) == pytest.approx(1.0)
    assert sweep.cost_share(np.array([2]), views) == pytest.approx(6 / 13)
    assert sweep.cost_share(np.array([1, 3]), views) == pytest.approx((3 / 13 + 1) / 2)


def test_older_traces_keep_one_view_count(sweep):
    assert sweep.loop_views({"outer_loops": 3, "views": np.array(7)}).tolist() == [7, 7, 7]


def test_a_recorded_sweep_describes_its_set_and_reanalyses_the_same(sweep, tmp_path_factory, monkeypatch,
                                                                    one_torch_thread):
    import json

    from conftest import synth_dataset

    ds = synth_dataset(tmp_path_factory, "sweep_stop_tiny", images=1, seed=5)
    out = tmp_path_factory.mktemp("sweep_stop_out")
    common = ["--thresholds", "3", "--diameter-thresholds", "2", "--criteria", "last1", "--out", str(out)]
    monkeypatch.setattr("sys.argv", ["sweep_stop.py", "--data", ds.root, "--seed", "5", "--method", "dis",
                                     "--set", "outer_loops:2,inner_loops:2,num_views:3x1", *common, "--name", "rec"])
    sweep.main()
    recorded = json.loads((out / "rec.json").read_text())
    assert recorded["dataset"]["scenes"] == 1 and recorded["dataset"]["images_per_scene"] == 1
    assert recorded["dataset"]["seed"] == 5 and recorded["loop_views"] == [3, 1]
    assert recorded["method"] == "dis" and "--set outer_loops:2" in recorded["recorded_with"]
    assert [(r["threshold"], r["unit"]) for r in recorded["rows"]] == [(None, None), (3.0, "mm"), (2.0, "% diameter")]
    monkeypatch.setattr("sys.argv", ["sweep_stop.py", "--trace", str(out / "rec_trace.npz"), *common, "--name", "again"])
    sweep.main()
    again = json.loads((out / "again.json").read_text())
    assert again["recorded_with"] == recorded["recorded_with"] and again["dataset"] == recorded["dataset"]
    assert [r["ar"] for r in again["rows"]] == [r["ar"] for r in recorded["rows"]]
