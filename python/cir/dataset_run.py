"""The dataset runner every dataset command shares (``cir refine``, ``cir estimate``).

A command names what one image means (:func:`run_images`'s ``process``); the runner does the rest,
the same way for every command:

* the images in dataset order, with a progress bar; an error in one image (its files, its
  metadata, the model) is reported and skips that image alone;
* each image's rows go to the partial results file as soon as they are ready, inside a block
  that Ctrl-C never cuts; ``--resume`` continues from it; under ``torchrun`` each rank takes its
  shard and rank 0 merges (:mod:`cir.distributed`);
* the run summary (images done, every skip reason, stalled objects) and the exit codes of
  :mod:`cir.io`.
"""
from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, ContextManager, Iterable, Sequence

from .distributed import (DistInfo, ImageKey, ShardedResults, from_environment, leftover_problem, rank_reporter,
                          run_sharded)
from .io import EXIT_FAILED, EXIT_OK, OutputPathError, RunSummary, check_output_file, describe_error


@dataclass
class DatasetRun:
    """What a dataset command did on this process's images."""

    estimates: list = field(default_factory=list)  # PoseEstimate, dataset order
    images: int = 0  # images done
    skipped: int = 0  # items (rows, detections) skipped, each reported
    skipped_images: int = 0  # images skipped whole
    timings: dict[str, float] = field(default_factory=dict)  # summed seconds per stage
    image_seconds: list = field(default_factory=list)  # wall seconds of each image done
    objects: int = 0  # poses written
    iterations: int = 0  # inner iterations run, summed over the objects (refinement)
    outputs: dict = field(default_factory=dict)  # (scene_id, im_id) -> the model's output, when kept
    summary: RunSummary = field(default_factory=RunSummary)  # images done, skip reasons, stalled objects
    report: Callable[[str], None] = field(default=lambda message: None, repr=False)

    def skip(self, message: str, items: int = 1) -> None:
        """Report ``message`` and count ``items`` skipped."""
        self.report(message)
        self.skipped += items
        self.summary.skip(message)

    def add_timings(self, timings: dict[str, float]) -> None:
        for k, v in timings.items():
            self.timings[k] = self.timings.get(k, 0.0) + v


def run_images(order: Iterable[ImageKey], process: Callable[[ImageKey, DatasetRun], list], *,
               items: Callable[[ImageKey], int], unit: str, report: Callable[[str], None], desc: str,
               progress: bool = True, sink: Callable[[list], None] | None = None,
               critical: Callable[[], ContextManager] = contextlib.nullcontext,
               run: DatasetRun | None = None) -> DatasetRun:
    """Run ``process(key, run)`` on each image of ``order`` and collect the rows it returns.

    ``process`` may skip some of its items with ``run.skip``; an exception from it skips the image
    (``items(key)`` of ``unit`` counted as skipped). ``sink`` gets each image's rows inside a
    ``critical()`` block. An image giving no rows counts as neither done nor skipped.
    """
    from tqdm import tqdm

    run = run or DatasetRun()
    run.report = report
    bar = tqdm(list(order), desc=desc, unit="img", disable=not progress, file=sys.stderr)
    for key in bar:
        start = time.perf_counter()
        try:
            rows = process(key, run)
        except Exception as err:  # one bad image never costs the others (Ctrl-C is not an Exception)
            n = items(key)
            run.skip(f"scene {key[0]} image {key[1]}: {describe_error(err)}; its {n} {unit}(s) skipped", n)
            run.skipped_images += 1
            continue
        if not rows:
            continue
        if sink is not None:
            with critical():
                sink(rows)
        elapsed = time.perf_counter() - start
        run.estimates.extend(rows)
        run.images += 1
        run.objects += len(rows)
        run.image_seconds.append(elapsed)
        run.summary.done += 1
        bar.set_postfix(objects=len(rows), s_per_img=f"{elapsed:.2f}")
    return run


def run_command(prog: str, *, out: str, resume: bool,
                prepare: Callable[[DistInfo, Callable[[str], None]], tuple[Sequence[ImageKey], Callable]],
                describe: Callable[[DatasetRun], str], check: Callable[[], str | None] | None = None,
                nothing_to_do_ok: bool = False, by_scene: bool = False) -> int:
    """A dataset command from its parsed arguments to its exit code.

    ``check()``: what is wrong with the options, before any work (None: nothing). ``prepare(info,
    say)`` loads the dataset and the model and returns the images with work (dataset order) and
    ``work(done, sink, critical, say) -> DatasetRun``; its OSError, RuntimeError, ValueError and
    KeyError are usage errors. ``describe(run)`` is the last line. ``nothing_to_do_ok``: a run
    whose input names no image exits 0 (otherwise 2, nothing done). ``by_scene``: scenes are the
    unit of work, of the shards and of ``--resume`` (tracking: a scene is one sequence).
    """
    def stderr(message: str) -> None:
        print(f"{prog}: {message}", file=sys.stderr)

    try:
        info = from_environment()
    except ValueError as err:
        stderr(f"error: {err}")
        return EXIT_FAILED
    say = rank_reporter(info, stderr)
    try:  # before any work: a bad --out fails in the first second, not after the last image
        check_output_file(out, "--out")
        problem = (check() if check else None) or leftover_problem(out, info, resume)
    except OutputPathError as err:
        problem = str(err)
    if problem:
        say(f"error: {problem}")
        return EXIT_FAILED
    try:
        images, work = prepare(info, say)
        results = ShardedResults(out, info, resume=resume)
    except (OSError, RuntimeError, ValueError, KeyError) as err:
        say(f"error: {describe_error(err)}")
        return EXIT_FAILED
    sharded = run_sharded(results, images, lambda done, sink, critical: work(done, sink, critical, say), say,
                          tally=lambda r: (r.summary.done + len(results.results.done), len(r.summary.skipped)),
                          by_scene=by_scene)
    if sharded.failed is not None:
        return sharded.exit_code(results, EXIT_FAILED)
    run = sharded.result
    run.summary.done += len(results.results.done)
    label = info.label(prog)
    run.summary.print(label)
    print(f"{label}: {describe(run)}" + sharded.outcome(results))
    own = EXIT_OK if nothing_to_do_ok and not images else run.summary.exit_code()
    return sharded.exit_code(results, own)


def dataset_order(dataset: Any, wanted: Iterable[ImageKey]) -> list[ImageKey]:
    """The images of ``wanted`` in the dataset's order (the shards and the merge use it)."""
    wanted = set(wanted)
    return [k for k in dataset.image_keys if k in wanted]


__all__ = ["DatasetRun", "run_images", "run_command", "dataset_order"]
