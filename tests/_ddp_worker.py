"""One rank of the data-parallel gradient test (tests/test_train_distributed.py), started by torchrun.

Each rank takes its half of a fixed global batch, computes the DDP gradient,
and rank 0 saves it; then all ranks train two steps together (rank 0 checkpoints).
"""
import faulthandler
import sys

import torch

faulthandler.dump_traceback_later(90, exit=True)  # a hung rank prints where it is and exits

torch.set_num_threads(1)

from _ddp_common import config, global_samples  # noqa: E402
from cir.train.trainer import Trainer  # noqa: E402


def main(dataset: str, out_dir: str, grad_file: str) -> None:
    trainer = Trainer(config(dataset, out_dir))
    rank, world = trainer.dist.rank, trainer.dist.world_size
    assert world == 2, world
    samples = global_samples(dataset)
    per_rank = len(samples) // world
    trainer.gradients(*trainer.inputs(samples[rank * per_rank:(rank + 1) * per_rank]))
    grads = {n: p.grad.detach().clone() for n, p in trainer.network.named_parameters() if p.grad is not None}
    if rank == 0:
        torch.save({"grads": grads, "shard": len(trainer.sampler.items)}, grad_file)
    trainer.fit(steps=2)
    params = torch.cat([p.detach().flatten() for p in trainer.network.parameters()])
    gathered = [torch.zeros_like(params) for _ in range(world)]
    torch.distributed.all_gather(gathered, params)
    assert torch.equal(gathered[0], gathered[1]), "ranks diverged after two steps"
    trainer.close()


if __name__ == "__main__":
    main(*sys.argv[1:4])
