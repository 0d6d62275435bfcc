"""Every command: outputs checked first, one bad image never costs the others, Ctrl-C keeps the finished
work, clean one-line errors, the same exit codes (0 done, 1 some skipped, 2 nothing done / usage, 130)."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import torch

from cir.cli import main
from cir.data.bop import BopDataset
from cir.data.results import PoseEstimate, read_results, write_results
from cir.data.perturb import perturbed_ground_truth

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    from cir.data.synth import generate

    root = tmp_path_factory.mktemp("robust_synth")
    generate(root, scenes=1, images=4, seed=3, width=320, height=240, objects_per_image=(2, 2), num_procedural=3,
             progress=False)
    return str(root)


@pytest.fixture
def dataset(pristine, tmp_path):
    """A fresh copy of the tiny dataset, for tests that break one of its files."""
    root = tmp_path / "ds"
    shutil.copytree(pristine, root)
    return BopDataset(root)


def _init_csv(dataset, path, seed=0):
    init = perturbed_ground_truth(dataset, seed=seed)
    write_results(path, init)
    return init


def _refine(dataset, init_csv, out, *extra):
    return main(["refine", "--dataset", dataset.root, "--init", str(init_csv), "--out", str(out), "--flow", "dis",
                 "--preset", "fast", "--threads", "1", "--quiet", *extra])


def _keys(estimates):
    return sorted({(e.scene_id, e.im_id) for e in estimates})


def _one_line_error(err: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err


# --- cir refine ---------------------------------------------------------------------------------------------

def test_refine_checks_the_output_path_before_any_work(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    init = tmp_path / "init.csv"
    init.write_text("")  # never read: the output is checked first
    for out, why in ((tmp_path, "is a folder"), (tmp_path / "file" / "o.csv", "is a file, not a folder"),
                     ("/proc/cir-test/o.csv", "not writable")):
        start = time.perf_counter()
        rc = main(["refine", "--dataset", str(tmp_path / "no-dataset"), "--init", str(init), "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and why in err and time.perf_counter() - start < 1.0
        _one_line_error(err)


def test_refine_skips_an_image_with_bad_metadata_and_its_depth_in_wrong_units(dataset, tmp_path, capsys):
    init = _init_csv(dataset, tmp_path / "init.csv")
    keys = _keys(init)
    scene = dataset.scene(keys[0][0])
    # image 0: no depth_scale (a KeyError in its metadata); image 1: depth x 0.1 (wrong units)
    with open(scene.camera_path) as f:
        cam = json.load(f)
    del cam[str(keys[0][1])]["depth_scale"]
    with open(scene.camera_path, "w") as f:
        json.dump(cam, f)
    depth_path = scene.files("depth")[(keys[1][1],)]
    raw = cv2.imread(depth_path, cv2.IMREAD_UNCHANGED)
    cv2.imwrite(depth_path, (raw // 10).astype(np.uint16))
    out = tmp_path / "out.csv"
    rc = _refine(BopDataset(dataset.root), tmp_path / "init.csv", out)
    err = capsys.readouterr().err
    assert rc == 1  # finished, some skipped
    assert f"scene {keys[0][0]} image {keys[0][1]}:" in err and "depth_scale" in err
    assert f"scene {keys[1][0]} image {keys[1][1]}, obj_id" in err and "wrong units" in err
    assert "2 image(s) done" in err
    assert _keys(read_results(out)) == keys[2:]
    assert not os.path.exists(str(out) + ".partial")


def test_refine_bad_weight_files_get_one_line(pristine, tmp_path, capsys):
    dataset = BopDataset(pristine)
    _init_csv(dataset, tmp_path / "init.csv")
    for name, data in (("text.pth", b"not weights\n"), ("empty.pth", b"")):
        path = tmp_path / name
        path.write_bytes(data)
        rc = main(["refine", "--dataset", pristine, "--init", str(tmp_path / "init.csv"), "--out",
                   str(tmp_path / "o.csv"), "--weights", str(path), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2 and str(path) in err
        _one_line_error(err)


def test_refine_resume_skips_the_images_done(pristine, tmp_path, capsys):
    dataset = BopDataset(pristine)
    init = _init_csv(dataset, tmp_path / "init.csv")
    keys = _keys(init)
    out = tmp_path / "out.csv"
    # an interrupted run left the first image in out.csv.partial (rows in file format)
    done = [e for e in init if (e.scene_id, e.im_id) == keys[0]]
    write_results(str(out) + ".partial", done)
    assert _refine(dataset, tmp_path / "init.csv", out) == 2  # without --resume the partial file is kept
    assert "--resume" in capsys.readouterr().err
    assert _refine(dataset, tmp_path / "init.csv", out, "--resume") == 0
    err = capsys.readouterr().err
    assert "1 image(s) already done" in err
    res = read_results(out)
    assert _keys(res) == keys
    first = [e for e in res if (e.scene_id, e.im_id) == keys[0]]
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(first, done))  # kept, not refined again


def test_sigint_keeps_a_valid_partial_file(pristine, tmp_path):
    dataset = BopDataset(pristine)
    init = _init_csv(dataset, tmp_path / "init.csv")
    out = tmp_path / "out.csv"
    partial = str(out) + ".partial"
    cmd = [sys.executable, "-m", "cir.cli", "refine", "--dataset", pristine, "--init", str(tmp_path / "init.csv"),
           "--out", str(out), "--flow", "dis", "--preset", "accurate", "--threads", "1", "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if os.path.exists(partial) and len(open(partial).read().splitlines()) > 1:  # the first image is in
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and partial in err and "--resume" in err
    kept = read_results(partial)
    assert kept and len(_keys(kept)) < len(_keys(init))
    assert not out.exists()
    # and the run goes on from there (faster: the preset may change, the finished images stay as they are)
    rest = [a if a != "accurate" else "fast" for a in cmd[4:]]
    assert main(["refine", *rest, "--resume"]) == 0
    assert _keys(read_results(out)) == _keys(init)


# --- cir viz ------------------------------------------------------------------------------------------------

def test_viz_gt_objects_missing_from_results_and_a_corrupt_rgb(dataset, tmp_path, capsys):
    gt = [PoseEstimate(im.scene_id, im.im_id, i.obj_id, i.pose) for im in dataset.images() for i in im.instances]
    results = [e for e in gt if e.obj_id == gt[0].obj_id]  # one object only: --gt needs the others too
    write_results(tmp_path / "res.csv", results)
    keys = _keys(results)
    rgb_path = dataset.image(*keys[0]).scene.files("rgb")[(keys[0][1],)]
    with open(rgb_path, "wb") as f:
        f.write(b"\x89PNG not really")
    out = tmp_path / "viz"
    rc = main(["viz", "--dataset", dataset.root, "--results", str(tmp_path / "res.csv"), "--out", str(out), "--gt"])
    err = capsys.readouterr().err
    assert rc == 1 and f"scene {keys[0][0]} image {keys[0][1]}" in err and "Traceback" not in err
    assert sorted(os.listdir(out)) == [f"{s:06d}_{i:06d}.png" for s, i in keys[1:]]


def test_viz_checks_its_output_folder_first(pristine, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    rc = main(["viz", "--dataset", pristine, "--results", str(tmp_path / "none.csv"), "--out", str(tmp_path / "file")])
    assert rc == 2 and "is a file, not a folder" in capsys.readouterr().err


def test_write_png_is_atomic(tmp_path, monkeypatch):
    from cir.refine import viz

    path = tmp_path / "a.png"
    viz.write_png(str(path), np.zeros((4, 4, 3), np.uint8))
    before = path.read_bytes()

    def half_write(p, im):
        open(p, "wb").write(b"\x89PN")
        return False

    monkeypatch.setattr(viz.cv2, "imwrite", half_write)
    with pytest.raises(OSError):
        viz.write_png(str(path), np.ones((4, 4, 3), np.uint8))
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["a.png"]


# --- cir eval -----------------------------------------------------------------------------------------------

def _gt_results(dataset, path):
    gt = [PoseEstimate(im.scene_id, im.im_id, i.obj_id, i.pose) for im in dataset.images() for i in im.instances]
    write_results(path, gt)
    return gt


def test_eval_goes_on_past_a_bad_depth_png_and_reports_unknown_images(dataset, tmp_path, capsys):
    gt = _gt_results(dataset, tmp_path / "res.csv")
    with open(tmp_path / "res.csv", "a") as f:
        f.write(f"{gt[0].scene_id},999,{gt[0].obj_id},1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1\n")
    key = _keys(gt)[0]
    with open(dataset.scene(key[0]).files("depth")[(key[1],)], "wb") as f:
        f.write(b"garbage")
    out = tmp_path / "scores.json"
    rc = main(["eval", "--dataset", dataset.root, "--results", str(tmp_path / "res.csv"), "--out", str(out),
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1
    assert f"scene {key[0]} image {key[1]}:" in err and "VSD misses" in err
    assert "image 999 is not in" in err
    scores = json.loads(out.read_text())
    assert 0.5 < scores["bop19_average_recall_vsd"] < 1.0  # the other images still score
    assert scores["bop19_average_recall_mssd"] == 1.0


def test_eval_cuda_without_cuda_and_bad_outputs(pristine, tmp_path, capsys, monkeypatch):
    _gt_results(BopDataset(pristine), tmp_path / "res.csv")
    base = ["eval", "--dataset", pristine, "--results", str(tmp_path / "res.csv"), "--no-progress"]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(base + ["--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "sees no CUDA GPU" in err
    _one_line_error(err)
    assert main(base + ["--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    assert main(["eval", "--dataset", pristine, "--results", str(empty), "--no-progress", "--metrics", "mssd"]) == 0
    assert "no rows; every target counts as a miss" in capsys.readouterr().err  # scores 0, and says why


# --- cir train ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def train_set(tmp_path_factory):
    from _train_data import make_dataset

    return str(make_dataset(tmp_path_factory.mktemp("train_ds"), images=3))


def test_train_skips_a_corrupt_image_and_counts_it(train_set, tmp_path):
    from cir.train.data import InstanceSampler

    root = tmp_path / "ds"
    shutil.copytree(train_set, root)
    ds = BopDataset(root, "train")
    bad = ds.image_keys[0]
    with open(ds.scene(bad[0]).files("rgb")[(bad[1],)], "wb") as f:
        f.write(b"not an image")
    sampler = InstanceSampler(ds)
    messages = []
    sampler.log = messages.append
    rng = np.random.default_rng(0)
    samples = [sampler.sample(rng) for _ in range(30)]
    assert all(s.key[:2] != bad for s in samples)
    assert list(sampler.bad_images) == [bad]
    assert len(messages) == 1 and f"scene {bad[0]} image {bad[1]}" in messages[0] and "1 bad image(s)" in messages[0]


def test_train_bad_options_and_weight_files(train_set, tmp_path, capsys):
    common = [train_set, "--split", "train", "--out", str(tmp_path / "run"), "--steps", "1", "--no-progress"]
    assert main(["train", *common, "--crop", "64", "48"]) == 2
    err = capsys.readouterr().err
    assert "too small" in err and "64x64" in err
    text = tmp_path / "weights.pth"
    text.write_text("hello\n")
    for option in ("--init-from", "--resume"):
        assert main(["train", *common, "--crop", "96", "64", option, str(text)]) == 2
        err = capsys.readouterr().err
        assert str(text) in err and "text file" in err
        _one_line_error(err)
    (tmp_path / "file").write_text("x")
    assert main(["train", train_set, "--out", str(tmp_path / "file")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_train_interrupt_saves_the_last_step(capsys):
    from cir.train.cli import _fit

    class FakeTrainer:
        step = 0
        saved = None
        checkpoint_path = "run/last.pth"

        class dist:
            is_main = True

        def fit(self, stop):
            while not stop():
                self.step += 1
                if self.step == 3:
                    os.kill(os.getpid(), signal.SIGINT)  # arrives in the middle of step 3

        def save(self):
            self.saved = self.step

    trainer = FakeTrainer()
    assert _fit(trainer) == 130
    assert trainer.saved == 3  # stopped after the step it was in, and saved it
    assert "interrupted at step 3" in capsys.readouterr().err


def test_refine_summary_names_objects_whose_solver_stalled(pristine):
    """A refiner whose output has a per-object ``stalled`` flag gets those objects in the summary."""
    import cir
    from cir.refine.dataset import refine_estimates

    dataset = BopDataset(pristine)
    key = dataset.image_keys[0]
    init = [e for e in perturbed_ground_truth(dataset, seed=0) if (e.scene_id, e.im_id) == key]
    inner = cir.Refiner(model="dis", preset="fast", objects=cir.Objects(dataset.load_objects()))

    class Flagging:
        objects = inner.objects

        def refine(self, *args, **kwargs):
            out = inner.refine(*args, **kwargs)
            out.stalled = np.arange(len(out.poses)) == 0  # the first object stalled
            return out

    run = refine_estimates(dataset, init, Flagging(), progress=False, report=lambda m: None)
    assert run.summary.done == 1
    assert len(run.summary.stalled) == 1 and f"obj_id {init[0].obj_id}" in run.summary.stalled[0]
    assert "1 object(s) whose solver stalled" in run.summary.lines()[0]


@pytest.fixture
def made_refiners(monkeypatch):
    """(keyword arguments, refiner) of every refiner cir refine makes."""
    from cir.refine import cli_refine

    made = []
    real = cli_refine.make_refiner

    def spy(*a, **k):
        made.append((k, real(*a, **k)))
        return made[-1][1]

    monkeypatch.setattr(cli_refine, "make_refiner", spy)
    return made


def _one_object_set(tmp_path):
    from cir.data.synth import generate

    root = tmp_path / "ds"
    generate(root, scenes=1, images=1, seed=3, width=320, height=240, objects_per_image=(1, 1), num_procedural=1,
             progress=False)
    ds = BopDataset(root)
    _init_csv(ds, tmp_path / "init.csv")
    return ds


def test_refine_and_estimate_pass_precision_to_the_refiner(made_refiners, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["refine", "--dataset", str(tmp_path), "--init", "x.csv", "--out", str(tmp_path / "o.csv"),
              "--precision", "half"])
    assert exc.value.code == 2 and "--precision: invalid choice: 'half'" in capsys.readouterr().err
    ds = _one_object_set(tmp_path)
    assert _refine(ds, tmp_path / "init.csv", tmp_path / "out.csv", "--precision", "bfloat16") == 0
    assert [k.get("precision") for k, _ in made_refiners] == ["bfloat16"]


def test_set_changes_the_schedule_and_a_bad_item_is_named(made_refiners, capsys, tmp_path):
    ds = _one_object_set(tmp_path)
    assert _refine(ds, tmp_path / "init.csv", tmp_path / "out.csv", "--flow", "dis", "--set", "outer_loops=1",
                   "--set", "num_views=3") == 0
    cfg = made_refiners[-1][1].setup(False).config
    assert (cfg.outer_loops, cfg.num_views) == (1, 3)
    for item, message in (("views=3", "'views' is not a refinement setting; the settings are outer_loops"),
                          ("num_views", "expected FIELD=VALUE"),
                          ("num_views=30", "num_views must be None, an int in 1..13")):
        rc = _refine(ds, tmp_path / "init.csv", tmp_path / "bad.csv", "--flow", "dis", "--set", item)
        assert rc == 2 and message in capsys.readouterr().err, item


def test_refine_rgbd_without_a_depth_image_says_to_use_rgb(tmp_path, capsys):
    import glob

    ds = _one_object_set(tmp_path)
    for path in glob.glob(str(tmp_path / "ds" / "test" / "*" / "depth" / "*.png")):
        os.remove(path)
    assert _refine(ds, tmp_path / "init.csv", tmp_path / "out.csv", "--flow", "dis") == 2
    assert "no depth image (use --mode rgb)" in capsys.readouterr().err
