"""`cir refine` / `cir estimate` under torchrun: each rank a shard, rank 0 one CSV, a failed rank reported."""
import os
import subprocess
import sys

import numpy as np
import pytest

from cir.data.noisy_detections import write_noisy_detections
from cir.data.results import HEADER, PoseEstimate, read_results, write_results
from cir.distributed import DistInfo, ShardedResults, leftover_problem, shard
from cir.data.perturb import perturbed_ground_truth
from conftest import synth_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")

IMAGES = [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1)]


def _rows(key, n=2):
    return [PoseEstimate(key[0], key[1], o + 1, np.eye(4) + np.diag([0, 0, 0, 0]), 0.5, 1.0) for o in range(n)]


@pytest.fixture
def token(monkeypatch):
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "test-run")


def _rank(path, r, world=2, resume=False):
    return ShardedResults(path, DistInfo(rank=r, world_size=world), resume=resume, poll=0.01)


def _work(out, images):
    skip = out.skip_others(images)
    mine = [k for k in images if k not in skip]
    for k in mine:
        out.append(_rows(k))
    return mine


def test_two_ranks_split_the_images_and_rank_0_merges_them_in_order(tmp_path, token):
    path = str(tmp_path / "out.csv")
    r1, r0 = _rank(path, 1), _rank(path, 0)
    assert _work(r1, IMAGES) == [(1, 1), (2, 0)] and _work(r0, IMAGES) == [(1, 0), (1, 2), (2, 1)]
    assert r1.finish(IMAGES) is False  # only rank 0 writes
    assert not os.path.exists(path)
    assert r0.finish(IMAGES) is True
    got = read_results(path)
    assert [(e.scene_id, e.im_id) for e in got] == [k for k in IMAGES for _ in range(2)]
    assert sorted(os.listdir(tmp_path)) == ["out.csv"]  # partials and status files gone
    with open(path) as f:
        assert f.readline().strip() == HEADER


def test_a_failed_rank_is_reported_and_resume_finishes_the_job(tmp_path, token):
    path = str(tmp_path / "out.csv")
    r1, r0 = _rank(path, 1), _rank(path, 0)
    r1.append(_rows((1, 1)))  # then it fails before (2, 0)
    r1.finish(IMAGES, ok=False, message="RuntimeError: out of memory")
    _work(r0, IMAGES)
    said = []
    assert r0.finish(IMAGES, report=said.append) is False
    assert not os.path.exists(path)
    assert any("rank 1 failed: RuntimeError: out of memory" in m for m in said)
    assert any("1 image(s) not finished (first: scene 2 image 0)" in m and "--resume" in m for m in said)
    # without --resume nothing starts; with it, one process does what is left and merges everything
    assert "--resume" in leftover_problem(path, DistInfo(), resume=False)
    single = ShardedResults(path, DistInfo(), resume=True)
    assert single.skip_others(IMAGES) == set(IMAGES) - {(2, 0)}
    single.append(_rows((2, 0)))
    assert single.finish(IMAGES) is True
    assert [(e.scene_id, e.im_id) for e in read_results(path)][::2] == IMAGES


def test_status_files_of_another_launch_are_not_waited_for(tmp_path, monkeypatch):
    path = str(tmp_path / "out.csv")
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "old")
    old = _rank(path, 1)
    old.finish(IMAGES)
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "new")
    r0 = _rank(path, 0, resume=True)
    import threading

    done = threading.Event()
    t = threading.Thread(target=lambda: (r0.finish(IMAGES), done.set()), daemon=True)
    t.start()
    assert not done.wait(0.3)  # the old launch's status does not count
    _rank(path, 1, resume=True).finish(IMAGES)
    assert done.wait(10)


def test_leftovers_and_shards():
    assert shard(list(range(7)), DistInfo(1, 3)) == [1, 4]
    assert shard([], DistInfo(1, 3)) == []


def test_leftover_problem_per_rank(tmp_path):
    path = str(tmp_path / "o.csv")
    assert leftover_problem(path, DistInfo(), False) is None
    open(path + ".rank1.partial", "w").close()
    assert leftover_problem(path, DistInfo(), False).startswith(path + ".rank1.partial")  # one process: any
    assert leftover_problem(path, DistInfo(0, 2), False) is None  # rank 1's, of this run maybe: rank 1 checks it
    assert leftover_problem(path, DistInfo(1, 2), False).startswith(path + ".rank1.partial")
    assert leftover_problem(path, DistInfo(), True) is None
    open(path + ".rank3.partial", "w").close()
    assert leftover_problem(path, DistInfo(0, 2), False).startswith(path + ".rank3.partial")  # no such rank now


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory, "sharded", images=3, seed=5, width=320, height=240,
                         objects_per_image=(2, 2), num_procedural=3)


def _torchrun(args, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT", "TORCHELASTIC_RUN_ID"):
        env.pop(name, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "cir", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)


def _same_rows(a, b):
    key = lambda e: (e.scene_id, e.im_id, e.obj_id)  # noqa: E731
    a, b = sorted(a, key=key), sorted(b, key=key)
    assert [key(e) for e in a] == [key(e) for e in b] and a
    for x, y in zip(a, b):
        assert np.allclose(x.pose, y.pose, atol=1e-9) and x.score == pytest.approx(y.score, abs=1e-9)


def test_refine_under_torchrun_equals_one_process(dataset, tmp_path):
    from cir.cli import main

    init = tmp_path / "init.csv"
    write_results(init, perturbed_ground_truth(dataset, seed=0))
    common = ["refine", "--dataset", dataset.root, "--init", str(init), "--flow", "dis", "--preset", "fast",
              "--quiet", "--threads", "1"]
    assert main(common + ["--out", str(tmp_path / "one.csv")]) == 0
    proc = _torchrun(common + ["--out", str(tmp_path / "two.csv")], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    assert "rank 1" in proc.stdout and "wrote" in proc.stdout
    _same_rows(read_results(tmp_path / "one.csv"), read_results(tmp_path / "two.csv"))
    assert not [p for p in os.listdir(tmp_path) if ".rank" in p]


def test_a_rank_with_nothing_to_do_or_a_bad_image_does_not_stop_rank_0(dataset, tmp_path):
    # a rank that exits nonzero makes torchrun stop the others: rank 1's empty shard (exit 2) or its
    # skipped image (exit 1) used to cost rank 0 its work and the merged file
    import shutil

    from cir.cli import main
    from cir.data.bop import BopDataset

    init = perturbed_ground_truth(dataset, seed=0)
    first = dataset.image_keys[0]
    write_results(tmp_path / "one_image.csv", [e for e in init if (e.scene_id, e.im_id) == first])
    common = ["refine", "--flow", "dis", "--preset", "fast", "--quiet", "--threads", "1"]
    proc = _torchrun(common + ["--dataset", dataset.root, "--init", "one_image.csv", "--out", "two.csv"], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    assert {(e.scene_id, e.im_id) for e in read_results(tmp_path / "two.csv")} == {first}

    root = tmp_path / "bad"
    shutil.copytree(dataset.root, root)
    bad_ds = BopDataset(root)
    bad = bad_ds.image_keys[1]  # the second image with work: rank 1's
    with open(bad_ds.scene(bad[0]).files("rgb")[(bad[1],)], "wb") as f:
        f.write(b"not an image")
    write_results(tmp_path / "init.csv", init)
    args = common + ["--dataset", str(root), "--init", str(tmp_path / "init.csv")]
    assert main(args + ["--out", str(tmp_path / "one.csv")]) == 1
    proc = _torchrun(args + ["--out", "two_bad.csv"], tmp_path)
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-6000:]  # rank 0: some skipped
    assert "scene %d image %d" % bad in proc.stdout + proc.stderr
    _same_rows(read_results(tmp_path / "one.csv"), read_results(tmp_path / "two_bad.csv"))
    assert bad not in {(e.scene_id, e.im_id) for e in read_results(tmp_path / "two_bad.csv")}
    assert not [p for p in os.listdir(tmp_path) if ".rank" in p]


def test_estimate_under_torchrun_equals_one_process(dataset, tmp_path):
    from cir.cli import main

    dets = tmp_path / "dets.json"
    write_noisy_detections(dataset.root, dets, seed=0)
    common = ["estimate", "--dataset", dataset.root, "--detections", str(dets), "--refine-top", "0",
              "--hypotheses", "60", "--quiet", "--threads", "1"]
    assert main(common + ["--out", str(tmp_path / "one.csv")]) in (0, 1)
    proc = _torchrun(common + ["--out", str(tmp_path / "two.csv")], tmp_path)
    assert proc.returncode in (0, 1), proc.stdout[-3000:] + proc.stderr[-6000:]
    _same_rows(read_results(tmp_path / "one.csv"), read_results(tmp_path / "two.csv"))


def test_messages_name_the_rank_only_when_there_are_several():
    assert DistInfo().label("cir refine") == "cir refine"
    assert DistInfo(rank=1, world_size=2).label("cir estimate") == "cir estimate (rank 1)"
