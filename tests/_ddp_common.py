"""Shared set-up of the data-parallel test and its torchrun worker."""
import numpy as np

from _train_data import CROP
from cir.train.data import NO_AUGMENT, InstanceSampler
from cir.train.step import TrainConfig
from cir.train.trainer import TrainerConfig

GLOBAL_BATCH = 4


def config(dataset: str, out: str) -> TrainerConfig:
    return TrainerConfig(dataset=dataset, out=out, split="train", steps=2, batch_size=2, warmup_steps=1,
                         lr=1e-3, checkpoint_every=1, progress=False, tensorboard=False, augment=NO_AUGMENT,
                         step=TrainConfig(inner_loops=2, solver_steps=2), **CROP)


def global_samples(dataset: str) -> list:
    """The same GLOBAL_BATCH samples in every process."""
    from cir.data.bop import BopDataset

    sampler = InstanceSampler(BopDataset(dataset, "train"), augment=NO_AUGMENT)
    return sampler.batch(np.random.default_rng(123), GLOBAL_BATCH)
