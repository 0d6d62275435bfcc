"""The training run: sampler, network, AdamW, schedule, clipping, checkpoints, logs, validation, progress.

Every step draws its batch from ``np.random.default_rng([seed, step])`` (with
the rank appended under ``torchrun``), so a resumed run sees exactly the
batches the uninterrupted run would have. Under ``torchrun`` each rank trains
on its own shard through DistributedDataParallel; rank 0 alone writes the
checkpoint, the logs and validates.
"""
from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from ..model import CIRNetwork, NetworkEstimator, get_config
from ..model.checkpoint import (FORMAT, load_into, load_state_dict_compat, read_weights_file, saved_config,
                                warm_start)
from . import distributed
from .data import AugmentConfig, InstanceSampler, MixedSampler
from .schedule import learning_rate
from .step import Batch, TrainConfig, train_step
from .validate import FIELDS as VAL_FIELDS, ValidationConfig, Validator

LOG_FIELDS = ("step", "lr", "loss", "pose_loss", "flow_loss", "init_mm", "init_deg", "final_mm", "final_deg",
              "grad_norm", "step_s")
CHECKPOINT = "last.pth"
LOG = "log.csv"
VAL_LOG = "val.csv"
TENSORBOARD = "tensorboard"


@dataclass
class TrainerConfig:
    dataset: str | list[str]  # BOP dataset root, or several with disjoint object ids (a mix)
    out: str  # run folder: checkpoints and log.csv
    split: str = "train_pbr"
    obj_ids: list[int] | None = None
    network: str = "small"  # NetworkConfig preset
    crop_width: int | None = None  # override the preset's crop size
    crop_height: int | None = None
    rgb_only: bool = False
    init_from: str | None = None  # weights to start from (e.g. the RGB network from an RGB-D one); not with resume
    init_modules: list[str] | None = None  # with init_from: only these modules (e.g. the encoders), any widths
    steps: int = 1000
    batch_size: int = 4
    lr: float = 3e-4
    warmup_steps: int = 10000
    decay_every: int = 20000
    decay_factor: float = 0.5
    weight_decay: float = 1e-5
    clip_norm: float = 10.0  # the authors' (their loss has the same scale)
    checkpoint_every: int = 500
    noise_scale: float = 1.0  # curriculum: perturbations up to this multiple of the paper's ...
    noise_ramp_steps: int = 0  # ... reached linearly over these steps (0: from the start)
    seed: int = 0
    device: str = "cpu"  # "cpu", "cuda" (under torchrun: GPU LOCAL_RANK, NCCL) or "auto"
    progress: bool = True
    tensorboard: bool = True  # also log to OUT/tensorboard when the tensorboard package is installed
    step: TrainConfig = field(default_factory=TrainConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    validation: ValidationConfig | None = None
    dataset_weights: list[float] | None = None  # a mix: each dataset's share of the samples (default: by instances)

    @property
    def datasets(self) -> list[str]:
        return [self.dataset] if isinstance(self.dataset, (str, os.PathLike)) else list(self.dataset)

    def validate(self) -> "TrainerConfig":
        roots = self.datasets
        if not roots:
            raise ValueError("TrainerConfig: dataset names no dataset")
        if len({os.path.abspath(r) for r in roots}) != len(roots):
            raise ValueError(f"TrainerConfig: dataset names a dataset twice: {roots}")
        if self.dataset_weights is not None:
            w = list(self.dataset_weights)
            if len(w) != len(roots) or not all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in w):
                raise ValueError(f"TrainerConfig: dataset_weights must be {len(roots)} positive numbers, one per "
                                 f"dataset, got {w}")
        for name in ("steps", "batch_size", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"TrainerConfig: {name} must be a positive int, got {v!r}")
        if not 1.0 <= self.noise_scale <= 10.0:
            raise ValueError(f"TrainerConfig: noise_scale must be in [1, 10] (a multiple of the paper's "
                             f"perturbation), got {self.noise_scale!r}")
        for name in ("warmup_steps", "decay_every", "noise_ramp_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"TrainerConfig: {name} must be an int >= 0, got {v!r}")
        for name in ("lr", "clip_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainerConfig: {name} must be > 0, got {getattr(self, name)!r}")
        if not getattr(self, "weight_decay") >= 0:
            raise ValueError(f"TrainerConfig: weight_decay must be >= 0, got {self.weight_decay!r}")
        if self.device not in distributed.DEVICES:
            raise ValueError(f"TrainerConfig: device must be one of {distributed.DEVICES}, got {self.device!r}")
        if not 0 < self.decay_factor <= 1:
            raise ValueError(f"TrainerConfig: decay_factor must be in (0, 1], got {self.decay_factor!r}")
        if self.init_modules is not None:
            if self.init_from is None:
                raise ValueError("TrainerConfig: init_modules chooses what init_from copies; give init_from too")
            if not self.init_modules or not all(isinstance(m, str) for m in self.init_modules):
                raise ValueError(f"TrainerConfig: init_modules must be module names, got {self.init_modules!r}")
        self._check_crop()
        self.step.validate()
        self.augment.validate()
        if self.validation is not None:
            self.validation.validate()
        return self

    def _check_crop(self) -> None:
        """An override of the crop size must fit the network (CorrPyramid would fail on the first step)."""
        if self.crop_width is None and self.crop_height is None:
            return
        overrides = {k: getattr(self, k) for k in ("crop_width", "crop_height") if getattr(self, k) is not None}
        net = get_config(self.network, rgb_only=self.rgb_only, **overrides)  # multiples of 4 checked here
        low = net.min_crop_side
        if net.crop_width < low or net.crop_height < low:
            raise ValueError(f"TrainerConfig: crop {net.crop_width}x{net.crop_height} is too small for the "
                             f"{self.network!r} network: its {net.corr_levels}-level correlation pyramid needs "
                             f"at least {low}x{low} (width and height >= {low})")

    def to_json(self) -> str:
        return json.dumps(asdict(self))


class TrainStep(torch.nn.Module):
    """The network and the unrolled training step as one ``forward``, the unit DistributedDataParallel wraps."""

    def __init__(self, network: CIRNetwork, backend: str, step: TrainConfig):
        super().__init__()
        self.network = network
        self.estimator = NetworkEstimator(network, backend=backend)
        self.step_config = step

    def forward(self, batch: Batch, renderer, points: torch.Tensor, symmetries: Sequence):
        return train_step(self.estimator, batch, renderer, points, symmetries, self.step_config)


class Trainer:
    """Build everything and check the inputs (dataset, split, objects, depth) before any step.

    ``resume``: a checkpoint written by a previous run; training continues at its step with its
    network, optimiser state and schedule. ``dist_info``: rank and world size (default: from the
    environment ``torchrun`` sets; one process otherwise).
    """

    def __init__(self, config: TrainerConfig, *, resume: str | os.PathLike | None = None,
                 dist_info: distributed.DistInfo | None = None):
        from ..data.bop import BopDataset
        from ..render import Renderer

        self.config = config.validate()
        self.dist = dist_info or distributed.from_environment()
        self.device = distributed.resolve_device(config.device, self.dist)
        roots = config.datasets
        datasets = [BopDataset(root, config.split) for root in roots]  # FileNotFoundError names a missing split
        wanted = None if config.obj_ids is None else set(config.obj_ids)
        if wanted is not None and len(datasets) > 1:
            unknown = sorted(wanted - set().union(*(d.obj_ids for d in datasets)))
            if unknown:
                raise ValueError(f"obj_ids: unknown object(s) {unknown}; no dataset of {roots} has them")
        samplers, weights, self.objects = [], [], {}
        for i, dataset in enumerate(datasets):
            ids = config.obj_ids if wanted is None or len(datasets) == 1 else sorted(wanted & set(dataset.obj_ids))
            if ids == []:
                continue  # obj_ids: a dataset of the mix without any of them is left out
            sampler = InstanceSampler(dataset, obj_ids=ids, rgb_only=config.rgb_only, augment=config.augment)
            sampler.items = distributed.shard(sampler.items, self.dist)
            samplers.append(sampler)
            weights.append(None if config.dataset_weights is None else config.dataset_weights[i])
        # one dataset draws exactly as before; a mix checks its object ids are disjoint
        self.sampler = samplers[0] if len(samplers) == 1 else MixedSampler(
            samplers, None if config.dataset_weights is None else weights)
        for sampler in samplers:
            self.objects.update(sampler.dataset.load_objects(sampler.obj_ids))
        self.validator = None
        if config.validation is not None and self.dist.is_main:
            self.validator = Validator(config.validation, rgb_only=config.rgb_only)
        checkpoint = None
        if resume is not None and config.init_from is not None:
            raise ValueError("init_from starts a new run from other weights; a resumed run continues its own: "
                             "give one of them")
        if config.init_from is not None and not os.path.isfile(config.init_from):
            raise FileNotFoundError(f"init_from: no weights file at {config.init_from!r}")
        if resume is not None:
            if not os.path.isfile(resume):
                raise FileNotFoundError(f"resume: no checkpoint at {os.fspath(resume)!r}")
            checkpoint = read_weights_file(resume)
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
        self.network = CIRNetwork(net_config).to(self.device)  # the network only: rendering and BD-PnP stay on the CPU
        step_module = TrainStep(self.network, config.step.backend, config.step)
        self.estimator = step_module.estimator
        self.optimizer = torch.optim.AdamW(self.network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.step = 0
        if checkpoint is not None:
            load_into(self.network, load_state_dict_compat(checkpoint))
            self.optimizer.load_state_dict(checkpoint["optimizer"])
            self.step = int(checkpoint["step"])
        self.warm_start: dict[str, list[str]] | None = None
        if config.init_from is not None:
            # before DDP's broadcast from rank 0
            self.warm_start = warm_start(self.network, config.init_from, modules=config.init_modules)
            if self.dist.is_main:
                r = self.warm_start
                print(f"cir train: initialised from {config.init_from}: {len(r['copied'])} tensors copied, "
                      f"{len(r['widened'])} widened, {len(r['reshaped'])} reshaped (fresh), {len(r['kept'])} new, "
                      f"{len(r['ignored'])} ignored", flush=True)
        self.renderer = Renderer(dict(self.objects), net_config.crop_width, net_config.crop_height)
        self.model: torch.nn.Module = step_module
        if self.dist.enabled:
            distributed.init(self.dist, self.device)
            # the broadcast from rank 0 at wrap time makes every rank start from the same weights
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        if self.dist.is_main:
            os.makedirs(config.out, exist_ok=True)
        distributed.barrier(self.dist)

    @property
    def checkpoint_path(self) -> str:
        return os.path.join(self.config.out, CHECKPOINT)

    def lr_at(self, step: int) -> float:
        c = self.config
        return learning_rate(step, lr=c.lr, warmup_steps=c.warmup_steps, decay_every=c.decay_every,
                             decay_factor=c.decay_factor)

    def noise_scale_at(self, step: int) -> float:
        """The largest perturbation multiple drawn at ``step``: 1 (the paper's) growing to ``noise_scale``."""
        c = self.config
        ramp = 1.0 if c.noise_ramp_steps == 0 else min(1.0, step / c.noise_ramp_steps)
        return 1.0 + (c.noise_scale - 1.0) * ramp

    def batch_at(self, step: int) -> tuple[Batch, torch.Tensor, list]:
        key = [self.config.seed, step] + ([self.dist.rank] if self.dist.enabled else [])
        rng = np.random.default_rng(key)
        return self.inputs(self.sampler.batch(rng, self.config.batch_size, self.noise_scale_at(step)))

    def inputs(self, samples: Sequence) -> tuple[Batch, torch.Tensor, list]:
        """(batch, model points, symmetries) of a list of samples, as ``gradients`` takes them."""
        batch = Batch.collate(samples)
        points = torch.stack([torch.from_numpy(np.asarray(self.objects[i].points, dtype=np.float64))
                              for i in batch.obj_ids])
        return batch, points, [self.objects[i].symmetries for i in batch.obj_ids]

    def gradients(self, batch: Batch, points: torch.Tensor, symmetries: Sequence) -> dict[str, float]:
        """Forward and backward on ``batch``: leaves the (rank-averaged) gradients in the network."""
        self.network.train()
        self.optimizer.zero_grad(set_to_none=True)
        loss, metrics = self.model(batch, self.renderer, points, symmetries)
        loss.backward()
        return metrics

    def train_once(self, batch: Batch, points: torch.Tensor, symmetries: Sequence, lr: float) -> dict[str, float]:
        """One optimiser step on a given batch; returns its metrics (loss before the update)."""
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        metrics = self.gradients(batch, points, symmetries)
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

    def close(self) -> None:
        """Leave the process group (torchrun runs); the trainer stays usable as a single process.

        The DistributedDataParallel wrapper goes first: freeing it after the group
        is destroyed can hang (seen with gloo).
        """
        if not self.dist.enabled:
            return
        import gc

        import torch.distributed as dist

        distributed.barrier(self.dist)
        self.model = self.model.module
        gc.collect()
        if dist.is_initialized():
            dist.destroy_process_group()
        self.dist = distributed.DistInfo()

    def validate_now(self) -> dict[str, float] | None:
        """Validation AR of the current network (rank 0 with a validation set; None otherwise)."""
        if self.validator is None:
            return None
        row = self.validator(self.network, backend=self.config.step.backend)
        row["step"] = self.step
        return row

    def _tensorboard(self):
        if not (self.config.tensorboard and self.dist.is_main):
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: CSV only
            return None
        return SummaryWriter(os.path.join(self.config.out, TENSORBOARD))

    def fit(self, steps: int | None = None, stop: Callable[[], bool] | None = None) -> list[dict[str, float]]:
        """Train up to step ``steps`` (default: the config's), logging every step to log.csv
        (validation to val.csv) on rank 0. ``stop``: asked before each step; True ends the run
        there (a Ctrl-C between steps), without a checkpoint: :meth:`save` one."""
        from contextlib import ExitStack

        from tqdm import tqdm

        end = self.config.steps if steps is None else steps
        main = self.dist.is_main
        rows = []
        with ExitStack() as stack:
            log = val_log = None
            if main:
                log = _CsvLog(stack, os.path.join(self.config.out, LOG), LOG_FIELDS, fresh=self.step == 0,
                              resume_step=self.step)
                if self.validator is not None:
                    val_log = _CsvLog(stack, os.path.join(self.config.out, VAL_LOG), VAL_FIELDS, fresh=self.step == 0,
                                      resume_step=self.step + 1)
            board = self._tensorboard()
            if board is not None:
                stack.callback(board.close)
            bar = stack.enter_context(tqdm(total=end, initial=self.step, disable=not (self.config.progress and main),
                                           desc="train", unit="step"))
            every = self.config.validation.every if self.config.validation is not None else 0
            while self.step < end and not (stop is not None and stop()):
                start = time.perf_counter()
                torch.manual_seed(self.config.seed * 1_000_003 + self.step)
                batch, points, syms = self.batch_at(self.step)
                metrics = self.train_once(batch, points, syms, self.lr_at(self.step))
                metrics.update(step=self.step, step_s=time.perf_counter() - start)
                metrics = distributed.average_metrics(metrics, self.dist)
                metrics["step"] = self.step
                rows.append(metrics)
                self.step += 1
                if main:
                    log.write(metrics)
                    if board is not None:
                        for k in LOG_FIELDS[1:]:
                            board.add_scalar(f"train/{k}", metrics[k], metrics["step"])
                    bar.update(1)
                    bar.set_postfix(loss=f"{metrics['loss']:.4f}", step_s=f"{metrics['step_s']:.2f}")
                    if self.step % self.config.checkpoint_every == 0 or self.step == end:
                        self.save()
                if every and (self.step % every == 0 or self.step == end):
                    val = self.validate_now()
                    if val is not None:
                        val_log.write(val)
                        if board is not None:
                            for k in VAL_FIELDS[1:]:
                                board.add_scalar(f"val/{k}", val[k], val["step"])
                        bar.write(f"step {val['step']}: validation AR {val['ar']:.3f} (init {val['ar_init']:.3f})")
                    distributed.barrier(self.dist)
        return rows


class _CsvLog:
    """Append rows to a CSV file (a new file with its header when ``fresh`` or absent).

    ``resume_step``: rows logged at or after this step by an interrupted run (after its last
    checkpoint) are dropped, so a resumed run leaves one row per step.
    """

    def __init__(self, stack, path: str, fields: Sequence[str], *, fresh: bool, resume_step: int | None = None):
        new = fresh or not os.path.isfile(path)
        if not new and resume_step is not None:
            with open(path, newline="") as fh:
                kept = [r for r in csv.DictReader(fh) if int(float(r["step"])) < resume_step]
            with open(path, "w", newline="") as fh:
                writer = csv.DictWriter(fh, fieldnames=list(fields), extrasaction="ignore")
                writer.writeheader()
                writer.writerows(kept)
        self._fh = stack.enter_context(open(path, "w" if new else "a", newline=""))
        self._writer = csv.DictWriter(self._fh, fieldnames=list(fields), extrasaction="ignore")
        if new:
            self._writer.writeheader()

    def write(self, row: dict) -> None:
        self._writer.writerow(row)
        self._fh.flush()
