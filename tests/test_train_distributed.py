"""Data-parallel training: 2 gloo processes (torchrun) average to the gradient of one process on the global batch."""
import csv
import os
import subprocess
import sys

import pytest
import torch

from _ddp_common import config, global_samples
from _train_data import make_dataset
from cir.train import distributed
from cir.train.trainer import Trainer

HERE = os.path.dirname(os.path.abspath(__file__))
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_two_ranks_average_to_one_process_on_the_global_batch(tmp_path):
    dataset = str(make_dataset(tmp_path / "ds", images=3))
    grad_file, out = tmp_path / "grads.pth", tmp_path / "ddp_run"
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([HERE] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           os.path.join(HERE, "_ddp_worker.py"), dataset, str(out), str(grad_file)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]

    single = Trainer(config(dataset, str(tmp_path / "single")), dist_info=distributed.DistInfo())
    single.gradients(*single.inputs(global_samples(dataset)))
    saved = torch.load(grad_file, weights_only=True)
    expected = {n: p.grad for n, p in single.network.named_parameters() if p.grad is not None}
    assert saved["grads"].keys() == expected.keys() and expected
    assert sum(float(g.abs().sum()) for g in expected.values()) > 0
    # float32 sums over differently composed batches differ in rounding only: compare against the norms
    flat = lambda d: torch.cat([d[n].flatten() for n in sorted(expected)])  # noqa: E731
    total = float(flat(expected).norm())
    assert float((flat(saved["grads"]) - flat(expected)).norm()) <= 1e-5 * total
    for name, g in expected.items():
        err = float((saved["grads"][name] - g).norm())
        assert err <= 1e-3 * float(g.norm()) + 1e-6 * total, (name, err, float(g.norm()))
    # each rank trained on its own half of the instances; rank 0 alone wrote checkpoint and log
    assert saved["shard"] == (len(single.sampler.items) + 1) // 2
    assert os.path.isfile(out / "last.pth")
    with open(out / "log.csv") as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [0, 1]
    assert torch.load(out / "last.pth", weights_only=True)["step"] == 2


def test_environment_and_shards():
    info = distributed.DistInfo(rank=1, world_size=3)
    assert distributed.shard(list(range(7)), info) == [1, 4]
    with pytest.raises(ValueError, match="rank 1 of 3 gets no training instance"):
        distributed.shard([0], info)
    assert distributed.shard([5, 6], distributed.DistInfo()) == [5, 6]


def test_bad_environment(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match=r"RANK=2 must be in \[0, WORLD_SIZE=2\)"):
        distributed.from_environment()
    monkeypatch.setenv("RANK", "x")
    with pytest.raises(ValueError, match="RANK='x' is not an integer"):
        distributed.from_environment()
