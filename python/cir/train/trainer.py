"""The training run: sampler, network, AdamW, schedule, clipping, checkpoints, CSV log, progress.

Every step draws its batch from ``np.random.default_rng([seed, step])``, so a
resumed run sees exactly the batches the uninterrupted run would have.
"""
from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np
import torch

from ..model import CIRNetwork, NetworkEstimator, get_config
from ..model.checkpoint import FORMAT, load_into, load_state_dict_compat, saved_config
from .data import AugmentConfig, InstanceSampler
from .schedule import learning_rate
from .step import Batch, TrainConfig, train_step

LOG_FIELDS = ("step", "lr", "loss", "pose_loss", "flow_loss", "init_mm", "init_deg", "final_mm", "final_deg",
              "grad_norm", "step_s")
CHECKPOINT = "last.pth"
LOG = "log.csv"


@dataclass
class TrainerConfig:
    dataset: str  # BOP dataset root
    out: str  # run folder: checkpoints and log.csv
    split: str = "train_pbr"
    obj_ids: list[int] | None = None
    network: str = "small"  # NetworkConfig preset
    crop_width: int | None = None  # override the preset's crop size
    crop_height: int | None = None
    rgb_only: bool = False
    steps: int = 1000
    batch_size: int = 4
    lr: float = 3e-4
    warmup_steps: int = 10000
    decay_every: int = 20000
    decay_factor: float = 0.5
    weight_decay: float = 1e-5
    clip_norm: float = 1.0
    checkpoint_every: int = 500
    seed: int = 0
    progress: bool = True
    step: TrainConfig = field(default_factory=TrainConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def validate(self) -> "TrainerConfig":
        for name in ("steps", "batch_size", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"TrainerConfig: {name} must be a positive int, got {v!r}")
        for name in ("warmup_steps", "decay_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"TrainerConfig: {name} must be an int >= 0, got {v!r}")
        for name in ("lr", "clip_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainerConfig: {name} must be > 0, got {getattr(self, name)!r}")
        if not getattr(self, "weight_decay") >= 0:
            raise ValueError(f"TrainerConfig: weight_decay must be >= 0, got {self.weight_decay!r}")
        if not 0 < self.decay_factor <= 1:
            raise ValueError(f"TrainerConfig: decay_factor must be in (0, 1], got {self.decay_factor!r}")
        self.step.validate()
        self.augment.validate()
        return self

    def to_json(self) -> str:
        return json.dumps(asdict(self))


class Trainer:
    """Build everything and check the inputs (dataset, split, objects, depth) before any step.

    ``resume``: a checkpoint written by a previous run; training continues at its step with its
    network, optimiser state and schedule.
    """

    def __init__(self, config: TrainerConfig, *, resume: str | os.PathLike | None = None):
        from ..data.bop import BopDataset
        from ..render import Renderer

        self.config = config.validate()
        dataset = BopDataset(config.dataset, config.split)  # FileNotFoundError names a missing split
        self.sampler = InstanceSampler(dataset, obj_ids=config.obj_ids, rgb_only=config.rgb_only,
                                       augment=config.augment)
        self.objects = dataset.load_objects(self.sampler.obj_ids)
        checkpoint = None
        if resume is not None:
            if not os.path.isfile(resume):
                raise FileNotFoundError(f"resume: no checkpoint at {os.fspath(resume)!r}")
            checkpoint = torch.load(resume, map_location="cpu", weights_only=True)
            if "optimizer" not in checkpoint or "step" not in checkpoint:
                raise ValueError(f"resume: {os.fspath(resume)!r} is not a training checkpoint (no optimiser state)")
            net_config = saved_config(checkpoint)
        else:
            overrides = {k: getattr(config, k) for k in ("crop_width", "crop_height") if getattr(config, k) is not None}
            net_config = get_config(config.network, rgb_only=config.rgb_only, **overrides)
        if net_config.rgb_only != config.rgb_only:
            raise ValueError(f"resume: the checkpoint's network has rgb_only={net_config.rgb_only}, "
                             f"the run asks rgb_only={config.rgb_only}")
        torch.manual_seed(config.seed)  # the initial weights follow the run's seed
        self.network = CIRNetwork(net_config)
        backend = config.step.backend
        self.estimator = NetworkEstimator(self.network, backend=backend)
        self.optimizer = torch.optim.AdamW(self.network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.step = 0
        if checkpoint is not None:
            load_into(self.network, load_state_dict_compat(checkpoint))
            self.optimizer.load_state_dict(checkpoint["optimizer"])
            self.step = int(checkpoint["step"])
        self.renderer = Renderer(dict(self.objects), net_config.crop_width, net_config.crop_height)
        os.makedirs(config.out, exist_ok=True)

    @property
    def checkpoint_path(self) -> str:
        return os.path.join(self.config.out, CHECKPOINT)

    def lr_at(self, step: int) -> float:
        c = self.config
        return learning_rate(step, lr=c.lr, warmup_steps=c.warmup_steps, decay_every=c.decay_every,
                             decay_factor=c.decay_factor)

    def batch_at(self, step: int) -> tuple[Batch, torch.Tensor, list]:
        rng = np.random.default_rng([self.config.seed, step])
        batch = Batch.collate(self.sampler.batch(rng, self.config.batch_size))
        points = torch.stack([torch.from_numpy(np.asarray(self.objects[i].points, dtype=np.float64))
                              for i in batch.obj_ids])
        return batch, points, [self.objects[i].symmetries for i in batch.obj_ids]

    def train_once(self, batch: Batch, points: torch.Tensor, symmetries: Sequence, lr: float) -> dict[str, float]:
        """One optimiser step on a given batch; returns its metrics (loss before the update)."""
        self.network.train()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        loss, metrics = train_step(self.estimator, batch, self.renderer, points, symmetries, self.config.step)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.network.parameters(), self.config.clip_norm)
        if torch.isfinite(grad_norm):
            self.optimizer.step()
        metrics.update(grad_norm=float(grad_norm), lr=lr)
        return metrics

    def save(self, path: str | None = None) -> str:
        path = path or self.checkpoint_path
        payload = {
            "format": FORMAT,
            "config": self.network.config.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in self.network.state_dict().items()},
            "meta": {"trainer": self.config.to_json()},
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
        }
        tmp = path + ".tmp"
        torch.save(payload, tmp)
        os.replace(tmp, path)
        return path

    def fit(self, steps: int | None = None) -> list[dict[str, float]]:
        """Train up to step ``steps`` (default: the config's), logging every step to log.csv."""
        from tqdm import tqdm

        end = self.config.steps if steps is None else steps
        log_path = os.path.join(self.config.out, LOG)
        new_log = not os.path.isfile(log_path) or self.step == 0
        rows = []
        with open(log_path, "w" if new_log else "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=LOG_FIELDS, extrasaction="ignore")
            if new_log:
                writer.writeheader()
            bar = tqdm(total=end, initial=self.step, disable=not self.config.progress, desc="train", unit="step")
            while self.step < end:
                start = time.perf_counter()
                torch.manual_seed(self.config.seed * 1_000_003 + self.step)
                batch, points, syms = self.batch_at(self.step)
                metrics = self.train_once(batch, points, syms, self.lr_at(self.step))
                metrics.update(step=self.step, step_s=time.perf_counter() - start)
                writer.writerow(metrics)
                fh.flush()
                rows.append(metrics)
                self.step += 1
                bar.update(1)
                bar.set_postfix(loss=f"{metrics['loss']:.4f}", step_s=f"{metrics['step_s']:.2f}")
                if self.step % self.config.checkpoint_every == 0 or self.step == end:
                    self.save()
            bar.close()
        return rows
