"""``cir train``: train the CIR network on a BOP-format dataset (real or from ``cir synth``).

Several processes: ``torchrun --nproc_per_node=K -m cir.train DATASET --out DIR ...``.
"""
from __future__ import annotations

import argparse
import os
import sys

from ..io import (EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_PARTIAL, Interrupts, OutputPathError, RunSummary,
                  check_output_dir, describe_error)
from ..model import PRESETS
from .step import BACKENDS


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", nargs="+",
                        help="BOP dataset root (camera.json, models/, the split folders); several with disjoint "
                             "object ids are trained on as one mix")
    parser.add_argument("--dataset-weights", type=float, nargs="+", default=None, metavar="W",
                        help="with several datasets: each one's share of the samples (default: in proportion to "
                             "their instances)")
    parser.add_argument("--out", required=True, help="run folder: last.pth (with optimiser state) and log.csv")
    parser.add_argument("--split", default="train_pbr", help="split folder to train on (default: train_pbr)")
    parser.add_argument("--obj-ids", type=int, nargs="+", default=None, help="objects to train on (default: all)")
    parser.add_argument("--network", default="small", choices=PRESETS, help="network preset")
    parser.add_argument("--crop", type=int, nargs=2, metavar=("WIDTH", "HEIGHT"), default=None,
                        help="crop size override (multiples of 4)")
    parser.add_argument("--rgb", action="store_true", help="train the RGB network (no depth needed)")
    parser.add_argument("--init-from", default=None, metavar="WEIGHTS",
                        help="start from these weights (a cir network file or checkpoint; e.g. the RGB network "
                             "from an RGB-D one: new inputs start at zero, new layers fresh)")
    parser.add_argument("--init-modules", nargs="+", default=None, metavar="MODULE",
                        help="with --init-from: take only these modules (e.g. fnet cnet, the encoders), from a "
                             "network of other widths; the rest starts fresh")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=3e-4, help="peak learning rate")
    parser.add_argument("--warmup", type=int, default=10000, help="linear warm-up steps")
    parser.add_argument("--decay-every", type=int, default=20000, help="halve the learning rate every N steps")
    parser.add_argument("--weight-decay", type=float, default=1e-5)
    parser.add_argument("--clip", type=float, default=10.0, help="gradient-norm clip")
    parser.add_argument("--checkpoint-every", type=int, default=500)
    parser.add_argument("--noise-scale", type=float, default=1.0, metavar="S",
                        help="curriculum: each sample's perturbation is the paper's times a factor drawn in [1, S] "
                             "(default 1: the paper's alone)")
    parser.add_argument("--noise-ramp", type=int, default=0, metavar="STEPS",
                        help="S grows linearly from 1 over the first STEPS steps (default 0: from the start)")
    parser.add_argument("--num-views", type=int, default=1)
    parser.add_argument("--inner-loops", type=int, default=10)
    parser.add_argument("--solver-steps", type=int, default=3)
    parser.add_argument("--backend", default="auto", choices=BACKENDS, help="BD-PnP backend (auto: native on CPU)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", choices=("auto", "cpu", "cuda"),
                        help="where the network trains (cuda: one GPU per torchrun process, NCCL; auto: cuda when "
                             "available). Rendering and BD-PnP run on the CPU")
    parser.add_argument("--resume", nargs="?", const="", default=None, metavar="CHECKPOINT",
                        help="continue a run (default checkpoint: OUT/last.pth)")
    parser.add_argument("--val-dataset", default=None,
                        help="held-out BOP dataset: validation AR (cir.eval) every --val-every steps, in OUT/val.csv")
    parser.add_argument("--val-split", default="test")
    parser.add_argument("--val-every", type=int, default=500)
    parser.add_argument("--val-loops", type=int, nargs=2, default=(2, 10), metavar=("OUTER", "INNER"),
                        help="refinement loops of the validation (default 2 10)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads per process (0: torch's default)")
    parser.add_argument("--no-tensorboard", action="store_true", help="CSV logs only, even with tensorboard installed")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    import torch

    from .data import describe_bad_image
    from .step import TrainConfig
    from .trainer import CHECKPOINT, Trainer, TrainerConfig
    from .validate import ValidationConfig

    if args.threads < 0:
        print(f"cir train: error: --threads must be >= 0, got {args.threads}", file=sys.stderr)
        return EXIT_FAILED
    try:
        check_output_dir(args.out, "--out")
    except OutputPathError as err:
        print(f"cir train: error: {err}", file=sys.stderr)
        return EXIT_FAILED
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        validation = None
        if args.val_dataset:
            validation = ValidationConfig(dataset=args.val_dataset, split=args.val_split, every=args.val_every,
                                          outer_loops=args.val_loops[0], inner_loops=args.val_loops[1])
        config = TrainerConfig(
            dataset=args.dataset[0] if len(args.dataset) == 1 else args.dataset, dataset_weights=args.dataset_weights,
            out=args.out, split=args.split, obj_ids=args.obj_ids, network=args.network,
            crop_width=args.crop[0] if args.crop else None, crop_height=args.crop[1] if args.crop else None,
            rgb_only=args.rgb, init_from=args.init_from, init_modules=args.init_modules,
            steps=args.steps, batch_size=args.batch_size, lr=args.lr,
            warmup_steps=args.warmup,
            decay_every=args.decay_every, weight_decay=args.weight_decay, clip_norm=args.clip,
            checkpoint_every=args.checkpoint_every, noise_scale=args.noise_scale, noise_ramp_steps=args.noise_ramp,
            seed=args.seed, device=args.device, progress=not args.no_progress,
            tensorboard=not args.no_tensorboard, validation=validation,
            step=TrainConfig(num_views=args.num_views, inner_loops=args.inner_loops,
                             solver_steps=args.solver_steps, backend=args.backend),
        )
        resume = None
        if args.resume is not None:
            resume = args.resume or os.path.join(args.out, CHECKPOINT)
        trainer = Trainer(config, resume=resume)
    except (ValueError, OSError, KeyError) as err:
        print(f"cir train: error: {describe_error(err)}", file=sys.stderr)
        return EXIT_FAILED
    main = trainer.dist.is_main
    try:
        code = _fit(trainer)
    except (ValueError, OSError) as err:  # e.g. no training image can be loaded
        print(f"cir train: error: {describe_error(err)}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        trainer.close()
    bad = trainer.sampler.bad_images
    if main:
        summary = RunSummary(unit="step", done=trainer.step,
                             skipped=[describe_bad_image(key, why) for key, why in bad.items()])
        if bad:
            print(f"cir train: {len(bad)} training image(s) could not be loaded and were skipped:", file=sys.stderr)
            summary.print("cir train")
        print(f"cir train: step {trainer.step}, checkpoint {trainer.checkpoint_path}")
    if code == EXIT_INTERRUPTED:
        return code
    return EXIT_PARTIAL if bad else EXIT_OK


def _fit(trainer) -> int:
    """Train; a Ctrl-C (or SIGTERM) ends the run between two steps with a checkpoint of the last one."""
    clean = False  # stopped between two steps (a second signal stops at once, maybe mid-step)
    with Interrupts() as interrupts:
        try:
            with interrupts.critical():  # a signal only asks the loop to stop after the current step
                trainer.fit(stop=lambda: interrupts.pending)
                clean = interrupts.pending
        except KeyboardInterrupt:
            saved = clean and trainer.dist.is_main and trainer.step > 0
            if saved:
                trainer.save()
            state = f"checkpoint of step {trainer.step}" if saved else "the last checkpoint"
            print(f"cir train: interrupted at step {trainer.step}; {state} is in {trainer.checkpoint_path}; "
                  "continue with --resume", file=sys.stderr)
            return EXIT_INTERRUPTED
    return EXIT_OK
