"""bench_estimate's accept sweep: the picks an ``accept_score`` would give, from one funnel run."""
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_estimate")


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def test_a_detection_over_the_threshold_keeps_its_best_coarse_result(bench):
    coarse = np.stack([np.stack([_pose(1.0), _pose(2.0)]), np.stack([_pose(3.0), _pose(4.0)])])
    out = SimpleNamespace(obj_ids=[5, 6], poses=np.stack([_pose(10.0), _pose(20.0)]), scores=np.array([0.9, 0.8]),
                          coarse_poses=coarse, coarse_scores=np.array([[0.4, 0.7], [0.2, np.nan]]))
    run = SimpleNamespace(outputs={(1, 0): out})
    ests, share = bench._accepted(run, 0.5)
    assert share == 0.5
    assert ests[0].pose[0, 3] == 2.0 and ests[0].score == pytest.approx(0.7)  # kept: its best coarse result
    assert ests[1].pose[0, 3] == 20.0 and ests[1].score == pytest.approx(0.8)  # refined as in the run
    ests, share = bench._accepted(run, 0.0)
    assert share == 1.0 and [e.pose[0, 3] for e in ests] == [2.0, 3.0]
    ests, share = bench._accepted(run, 1.0)
    assert share == 0.0 and [e.pose[0, 3] for e in ests] == [10.0, 20.0]


@pytest.mark.parametrize("spec", ["0.5,x", "1.5", "-0.1,0.5", ","])
def test_bad_thresholds_are_named(bench, spec):
    with pytest.raises(SystemExit, match="--accept-sweep"):
        bench.parse_thresholds(spec)
    assert bench.parse_thresholds("0.6, 0.8") == [0.6, 0.8]


@pytest.mark.parametrize("spec, match", [("small-synth:rgbd:600", "METHOD:MODE"),
                                         ("small-synth:rgbd:600:3:1::::fast", "FINE must be"),
                                         ("small-synth:rgbd:600:3:1:::1.5", "ACCEPT must be"),
                                         ("dis:rgbd:600:4,small-synth:rgbd:600:3:1:::high", "ACCEPT must be"),
                                         ("small-synth:rgbd:600:3:1:::::0", "KEEP must be"),
                                         ("small-synth:rgbd:600:3:1:::::none", "KEEP must be"),
                                         ("small-synth:rgbd:600:3:1::::refiner;outer_loops=1", "FINE must be"),
                                         ("small-synth:rgbd:600:3:1::::funnel;outer_loop=1", "'outer_loop' is not"),
                                         ("small-synth:rgbd:600:3::::::1", "KEEP needs a funnel"),
                                         ("small-synth:rgbd:600:3:1::::::num_view=3", "'num_view' is not"),
                                         ("small-synth:rgbd:600:3:::::::num_views=3", "COARSE needs a funnel")])
def test_bad_configs_are_named_before_any_run(bench, spec, match):
    with pytest.raises(SystemExit, match=match):
        bench.check_configs(spec)
    bench.check_configs("small-synth:rgbd:600:3:1:::none:refiner,dis:rgbd:600:4,"
                        "small-synth:rgbd:600:3:1::::funnel;outer_loops=1:1:num_views=3x7,small-synth:rgbd:600:3:1:::::all")
