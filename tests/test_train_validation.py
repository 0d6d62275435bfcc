"""Validation AR during training, TensorBoard logging, and `cir plot-train`."""
import csv
import os
import shutil

import pytest

from _train_data import CROP, TINY_SMALL, make_dataset
from cir.cli import main
from cir.model import CIRNetwork
from cir.train.step import TrainConfig
from cir.train.trainer import Trainer, TrainerConfig
from cir.train.validate import ValidationConfig, Validator

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("vds")
    train = str(make_dataset(root / "train"))
    held_out = str(make_dataset(root / "held_out", split="test"))
    return train, held_out


def _config(train, out, held_out, **kw):
    return TrainerConfig(dataset=train, out=str(out), split="train", steps=2, batch_size=2, warmup_steps=1,
                         lr=1e-3, checkpoint_every=2, progress=False, step=TrainConfig(inner_loops=2),
                         validation=ValidationConfig(dataset=held_out, every=1, outer_loops=1, inner_loops=2),
                         **CROP, **kw)


def test_validator_scores_the_network_on_held_out_images(data):
    _, held_out = data
    val = Validator(ValidationConfig(dataset=held_out, outer_loops=1, inner_loops=2), rgb_only=False)
    network = CIRNetwork(TINY_SMALL).train()
    row = val(network)
    assert network.training  # put back in training mode
    assert 0 <= row["ar"] <= 1 and 0 <= row["ar_init"] <= 1
    assert all(0 <= row[f"ar_{m}"] <= 1 for m in ("vsd", "mssd", "mspd"))
    assert abs(row["ar"] - (row["ar_vsd"] + row["ar_mssd"] + row["ar_mspd"]) / 3) < 1e-9
    assert row["objects"] == len(val.init) > 0


def test_fit_logs_validation_and_tensorboard(data, tmp_path):
    train, held_out = data
    trainer = Trainer(_config(train, tmp_path / "run", held_out))
    trainer.fit()
    with open(tmp_path / "run" / "val.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [1, 2]
    assert all(0 <= float(r["ar"]) <= 1 for r in rows)
    pytest.importorskip("tensorboard")  # an optional extra; CI installs it with the test extra
    events = os.listdir(tmp_path / "run" / "tensorboard")
    assert any(e.startswith("events.out.tfevents") for e in events)

    png = tmp_path / "curves.png"
    assert main(["plot-train", str(tmp_path / "run"), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000


def test_validation_bad_input(data, tmp_path, capsys):
    train, held_out = data
    with pytest.raises(FileNotFoundError):
        Validator(ValidationConfig(dataset=held_out, split="nope"), rgb_only=False)
    no_depth = tmp_path / "no_depth"
    shutil.copytree(held_out, no_depth)
    shutil.rmtree(no_depth / "test" / "000001" / "depth")
    with pytest.raises(ValueError, match="has no depth; RGB-D validation needs depth"):
        Validator(ValidationConfig(dataset=str(no_depth)), rgb_only=False)
    with pytest.raises(ValueError, match="every must be a positive int"):
        ValidationConfig(dataset=held_out, every=0).validate()
    # the CLI reports a bad validation set before training starts
    code = main(["train", train, "--out", str(tmp_path / "r"), "--split", "train", "--crop", "96", "64",
                 "--val-dataset", str(no_depth), "--steps", "1", "--no-progress"])
    assert code == 2 and "RGB-D validation needs depth" in capsys.readouterr().err
    assert not (tmp_path / "r" / "log.csv").exists()


def test_plot_train_bad_input(tmp_path, capsys):
    assert main(["plot-train", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "no training log" in capsys.readouterr().err
    bad = tmp_path / "log.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["plot-train", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    assert "not a cir train log" in capsys.readouterr().err


def test_cli_bad_numbers(data, tmp_path, capsys):
    train, _ = data
    assert main(["train", train, "--out", str(tmp_path / "r"), "--split", "train", "--threads", "-1"]) == 2
    assert "--threads must be >= 0, got -1" in capsys.readouterr().err
    assert main(["train", train, "--out", str(tmp_path / "r"), "--split", "train", "--crop", "96", "64",
                 "--val-dataset", train, "--val-split", "train", "--val-every", "0", "--no-progress"]) == 2
    assert "every must be a positive int, got 0" in capsys.readouterr().err
    assert main(["plot-train", str(tmp_path), "--out", str(tmp_path / "x.png"), "--smooth", "0"]) == 2
    assert "--smooth must be >= 1, got 0" in capsys.readouterr().err
