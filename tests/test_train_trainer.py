"""cir.train.trainer and `cir train`: resume continues the same run; bad input fails before training."""
import csv
import os
import shutil

import pytest
import torch

from _train_data import CROP, make_dataset
from cir.cli import main
from cir.train.schedule import learning_rate
from cir.train.step import TrainConfig
from cir.train.trainer import Trainer, TrainerConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return str(make_dataset(tmp_path_factory.mktemp("ds")))


def _config(dataset, out, **kw):
    base = dict(dataset=dataset, out=str(out), split="train", steps=4, batch_size=2, warmup_steps=2,
                decay_every=2, lr=1e-3, checkpoint_every=2, progress=False, step=TrainConfig(inner_loops=2),
                **CROP)
    base.update(kw)
    return TrainerConfig(**base)


def _same_state(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.allclose(sa[k], sb[k], rtol=1e-5, atol=1e-7), k


def _same_optimizer(a, b):
    sa, sb = a.state_dict()["state"], b.state_dict()["state"]
    assert sa.keys() == sb.keys() and sa
    for k in sa:
        assert float(sa[k]["step"]) == float(sb[k]["step"])
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.allclose(sa[k][name], sb[k][name], rtol=1e-5, atol=1e-9), (k, name)


def test_resume_continues_the_same_run(dataset, tmp_path):
    straight = Trainer(_config(dataset, tmp_path / "a"))
    straight.fit()
    assert straight.step == 4

    first = Trainer(_config(dataset, tmp_path / "b"))
    first.fit(steps=2)
    with open(tmp_path / "b" / "log.csv", "a") as fh:  # a crash after logging step 2, before its checkpoint
        fh.write("2" + ",0" * 10 + "\n")
    resumed = Trainer(_config(dataset, tmp_path / "b"), resume=first.checkpoint_path)
    assert resumed.step == 2
    _same_optimizer(resumed.optimizer, first.optimizer)
    _same_state(resumed.network, first.network)
    resumed.fit()
    assert resumed.step == 4
    _same_state(resumed.network, straight.network)
    _same_optimizer(resumed.optimizer, straight.optimizer)
    with open(tmp_path / "b" / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [0, 1, 2, 3]
    with open(tmp_path / "a" / "log.csv") as fh:
        straight_rows = list(csv.DictReader(fh))
    assert float(rows[3]["loss"]) == pytest.approx(float(straight_rows[3]["loss"]), rel=1e-5)


def test_learning_rate_warms_up_then_halves():
    lr = lambda s: learning_rate(s, lr=3e-4, warmup_steps=10000, decay_every=20000, decay_factor=0.5)  # noqa: E731
    assert lr(0) == pytest.approx(3e-8)
    assert lr(4999) == pytest.approx(1.5e-4)
    assert lr(9999) == lr(29999) == pytest.approx(3e-4)
    assert lr(30000) == pytest.approx(1.5e-4)
    assert lr(50000) == pytest.approx(7.5e-5)


def test_noise_curriculum_ramps_to_its_scale_and_checks_it(dataset, tmp_path):
    trainer = Trainer(_config(dataset, tmp_path / "c", noise_scale=2.5, noise_ramp_steps=100))
    assert trainer.noise_scale_at(0) == 1.0
    assert trainer.noise_scale_at(50) == pytest.approx(1.75)
    assert trainer.noise_scale_at(100) == trainer.noise_scale_at(10_000) == pytest.approx(2.5)
    assert Trainer(_config(dataset, tmp_path / "d", noise_scale=2.0)).noise_scale_at(0) == 2.0
    with pytest.raises(ValueError, match="noise_scale must be in"):
        Trainer(_config(dataset, tmp_path / "e", noise_scale=0.5))
    with pytest.raises(ValueError, match="noise_ramp_steps must be an int"):
        Trainer(_config(dataset, tmp_path / "e", noise_ramp_steps=-1))


def test_unknown_object_fails_before_training(dataset, tmp_path):
    with pytest.raises(ValueError, match=r"obj_ids: unknown object\(s\) \[99\]"):
        Trainer(_config(dataset, tmp_path / "x", obj_ids=[99]))
    assert not os.path.exists(tmp_path / "x")


def test_empty_split_fails_before_training(dataset, tmp_path):
    root = tmp_path / "empty_ds"
    shutil.copytree(dataset, root)
    os.makedirs(root / "empty")
    with pytest.raises(ValueError, match="split 'empty'.*no instance"):
        Trainer(_config(str(root), tmp_path / "x", split="empty"))
    with pytest.raises(FileNotFoundError, match="nosuchsplit"):
        Trainer(_config(dataset, tmp_path / "x", split="nosuchsplit"))


def test_rgbd_without_depth_fails_before_training(dataset, tmp_path):
    root = tmp_path / "no_depth"
    shutil.copytree(dataset, root)
    for scene in os.listdir(root / "train"):
        shutil.rmtree(root / "train" / scene / "depth")
    with pytest.raises(ValueError, match="has no depth; RGB-D training needs depth"):
        Trainer(_config(str(root), tmp_path / "x"))
    # RGB training needs no depth
    Trainer(_config(str(root), tmp_path / "y", rgb_only=True))


def test_cli_trains_resumes_and_reports_bad_input(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    common = [dataset, "--split", "train", "--out", str(out), "--batch-size", "1", "--crop", "96", "64",
              "--inner-loops", "2", "--warmup", "1", "--no-progress"]
    assert main(["train", *common, "--steps", "1"]) == 0
    assert os.path.isfile(out / "last.pth")
    assert main(["train", *common, "--steps", "2", "--resume"]) == 0
    assert "step 2" in capsys.readouterr().out
    with open(out / "log.csv") as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [0, 1]
    assert main(["train", *common, "--steps", "1", "--obj-ids", "99"]) == 2
    assert "unknown object" in capsys.readouterr().err


def test_device_choice_and_its_errors(monkeypatch):
    from cir.train import distributed as d

    with pytest.raises(ValueError, match="device must be one of"):
        d.resolve_device("gpu", d.DistInfo())
    assert d.resolve_device("cpu", d.DistInfo()) == torch.device("cpu")
    # each torchrun process takes the GPU of its LOCAL_RANK
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert d.resolve_device("cuda", d.DistInfo(rank=3, world_size=4, local_rank=1)) == torch.device("cuda", 1)
    assert d.resolve_device("auto", d.DistInfo()) == torch.device("cuda", 0)
    with pytest.raises(ValueError, match="LOCAL_RANK=2 but only 2 GPU"):
        d.resolve_device("cuda", d.DistInfo(rank=2, world_size=3, local_rank=2))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert d.resolve_device("auto", d.DistInfo()) == torch.device("cpu")
    with pytest.raises(ValueError, match="sees no CUDA GPU"):
        d.resolve_device("cuda", d.DistInfo())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_run_without_a_gpu_fails_before_training(dataset, tmp_path, capsys):
    with pytest.raises(ValueError, match="no CUDA GPU"):
        Trainer(_config(dataset, tmp_path / "cuda", device="cuda"))
    assert main(["train", dataset, "--out", str(tmp_path / "cli"), "--split", "train", "--device", "cuda",
                 "--steps", "1", "--no-progress"]) == 2
    assert "no CUDA GPU" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "cli" / "last.pth")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_training_steps_and_a_cpu_loadable_checkpoint(dataset, tmp_path):
    trainer = Trainer(_config(dataset, tmp_path / "gpu", device="cuda"))
    assert next(trainer.network.parameters()).device.type == "cuda"
    rows = trainer.fit()
    assert len(rows) == 4 and all(torch.isfinite(torch.tensor(r["loss"])) for r in rows)
    resumed = Trainer(_config(dataset, tmp_path / "gpu", device="cpu"), resume=trainer.checkpoint_path)
    assert resumed.step == 4
    _same_state(resumed.network, trainer.network.cpu())


def test_init_from_warm_starts_an_rgb_run_and_its_errors(dataset, tmp_path, capsys):
    from cir.model import load_network

    rgbd = Trainer(_config(dataset, tmp_path / "rgbd", steps=1))
    rgbd.fit()
    rgb = Trainer(_config(dataset, tmp_path / "rgb", steps=1, rgb_only=True, init_from=rgbd.checkpoint_path))
    assert rgb.network.config.rgb_only and rgb.step == 0
    report = rgb.warm_start
    assert report["copied"] and report["widened"] and report["kept"]
    source = load_network(rgbd.checkpoint_path).state_dict()
    for k in report["copied"]:
        assert torch.equal(rgb.network.state_dict()[k], source[k]), k
    rgb.fit()
    assert rgb.step == 1 and os.path.isfile(rgb.checkpoint_path)
    with pytest.raises(ValueError, match="give one of them"):
        Trainer(_config(dataset, tmp_path / "rgb", rgb_only=True, init_from=rgbd.checkpoint_path),
                resume=rgb.checkpoint_path)
    with pytest.raises(FileNotFoundError, match="init_from: no weights file"):
        Trainer(_config(dataset, tmp_path / "c", init_from=str(tmp_path / "missing.pth")))
    # the CLI: a missing file is a clear error, exit 2
    assert main(["train", dataset, "--out", str(tmp_path / "d"), "--split", "train", "--init-from",
                 str(tmp_path / "missing.pth"), "--steps", "1", "--no-progress"]) == 2
    assert "init_from: no weights file" in capsys.readouterr().err


def test_init_modules_starts_a_tiny_run_from_a_small_ones_encoders(dataset, tmp_path, capsys):
    small = Trainer(_config(dataset, tmp_path / "small", steps=1))
    small.fit()
    tiny = Trainer(_config(dataset, tmp_path / "tiny", steps=1, network="tiny", init_from=small.checkpoint_path,
                           init_modules=["fnet", "cnet"]))
    assert tiny.network.config.hidden_dim == 32 and tiny.warm_start["reshaped"]
    assert all(k.startswith("update.") for k in tiny.warm_start["kept"])
    fnet = {k: v for k, v in small.network.state_dict().items() if k.startswith("fnet.")}
    assert all(torch.equal(tiny.network.state_dict()[k], v) for k, v in fnet.items())
    tiny.fit()
    assert tiny.step == 1 and os.path.isfile(tiny.checkpoint_path)
    with pytest.raises(ValueError, match="init_modules chooses what init_from copies"):
        _config(dataset, tmp_path / "t2", network="tiny", init_modules=["fnet"]).validate()
    # the CLI: a small network's weights do not fit a tiny one without --init-modules
    assert main(["train", dataset, "--out", str(tmp_path / "t3"), "--split", "train", "--network", "tiny",
                 "--init-from", small.checkpoint_path, "--steps", "1", "--no-progress"]) == 2
    assert "do not fit" in capsys.readouterr().err


def test_a_run_trains_on_a_mix_of_datasets(dataset, tmp_path, capsys):
    other = str(make_dataset(tmp_path / "other", first_obj_id=21, seed=3))
    trainer = Trainer(_config([dataset, other], tmp_path / "mix", steps=2, dataset_weights=[1.0, 1.0]))
    assert sorted(trainer.objects) == trainer.sampler.obj_ids and max(trainer.objects) > 20
    trainer.fit()
    assert trainer.step == 2
    restricted = Trainer(_config([dataset, other], tmp_path / "one", obj_ids=[21]))
    assert restricted.sampler.obj_ids == [21]
    common = ["--split", "train", "--out", str(tmp_path / "cli"), "--steps", "1", "--no-progress", "--crop", "96", "64"]
    assert main(["train", dataset, other, *common, "--dataset-weights", "1"]) == 2
    assert "dataset_weights must be 2 positive numbers" in capsys.readouterr().err
    assert main(["train", dataset, dataset, *common]) == 2
    assert "names a dataset twice" in capsys.readouterr().err
    assert main(["train", dataset, other, *common, "--obj-ids", "99"]) == 2
    assert "unknown object(s) [99]" in capsys.readouterr().err
    clash = str(make_dataset(tmp_path / "clash", seed=4))
    assert main(["train", dataset, clash, *common]) == 2
    assert "disjoint object ids" in capsys.readouterr().err
