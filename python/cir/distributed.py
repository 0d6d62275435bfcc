"""Several processes on one job (``torchrun``): ranks, shards, and one results file from all of them.

``torchrun --nproc_per_node=K -m cir refine ...`` (or ``cir estimate``, or ``-m cir.train``)
starts K processes; each reads RANK / WORLD_SIZE / LOCAL_RANK from its environment.

For ``cir refine`` and ``cir estimate`` (:class:`ShardedResults`) each rank takes every K-th
image with work, in dataset order, and appends its finished images to its own
``OUT.rankR.partial``. When it has finished it writes ``OUT.rankR.status`` (what it did, or why
it failed). Rank 0 waits for every rank's status, then merges the partial files into ``OUT``
(rows verbatim, images in dataset order): the same file as one process writes, up to the
``time`` column. If a rank failed, rank 0 names it and its unfinished images and keeps every
partial file, so ``--resume`` (with any number of processes) finishes the job. The ranks meet
through files, not a process group: the output folder must be one all ranks see (as it must
be for rank 0 to merge), and a rank that takes days longer than another hits no timeout.
"""
from __future__ import annotations

import glob
import json
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, ContextManager, Iterable, Sequence

from .data.results import HEADER, PartialResults, read_results
from .io import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_PARTIAL, Interrupts, atomic_write, describe_error

ImageKey = tuple  # (scene_id, im_id)


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def label(self, command: str) -> str:
        """``command``, followed by ``(rank R)`` when there are several processes."""
        return command if not self.enabled else f"{command} (rank {self.rank})"


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"environment variable {name}={raw!r} is not an integer") from None


def from_environment() -> DistInfo:
    """Rank and world size as ``torchrun`` sets them (a single process otherwise)."""
    info = DistInfo(_env_int("RANK", 0), _env_int("WORLD_SIZE", 1), _env_int("LOCAL_RANK", 0))
    if info.world_size < 1 or not 0 <= info.rank < info.world_size:
        raise ValueError(f"distributed: RANK={info.rank} must be in [0, WORLD_SIZE={info.world_size})")
    return info


def shard(items: Sequence, info: DistInfo) -> list:
    """This rank's share of ``items``: every world_size-th, from its rank (deterministic)."""
    return list(items[info.rank::info.world_size]) if info.enabled else list(items)


def _run_token() -> str:
    # the same in every rank of one torchrun launch, different in the next launch
    keys = ("TORCHELASTIC_RUN_ID", "MASTER_ADDR", "MASTER_PORT", "TORCHELASTIC_RESTART_COUNT")
    return "|".join(os.environ.get(k, "") for k in keys)


def leftover_problem(path: str | os.PathLike, info: DistInfo, resume: bool) -> str | None:
    """Why this process must not start on ``path`` (an interrupted run's files, and no ``--resume``), or None.

    Each rank checks its own partial file (the others may be this run's, being written); rank 0
    also the single process's and those of ranks this run does not have.
    """
    if resume:
        return None
    path = os.fspath(path)
    mine = f"{path}.rank{info.rank}.partial" if info.enabled else f"{path}.partial"
    found = [mine] if os.path.exists(mine) else []
    if info.is_main:
        others = [f"{path}.partial"] if info.enabled and os.path.exists(f"{path}.partial") else []
        for p in glob.glob(glob.escape(path) + ".rank*.partial"):
            rank = p.rsplit(".rank", 1)[1].split(".")[0]
            if not rank.isdigit() or int(rank) >= info.world_size or not info.enabled:
                others.append(p)
        found += others
    if not found:
        return None
    return (f"{found[0]} holds the finished images of an interrupted run: continue it with --resume, "
            "or delete it to start again")


def rank_reporter(info: DistInfo, say: Callable[[str], None]) -> Callable[[str], None]:
    """``say``, with each message prefixed by this process's rank when there are several."""
    return say if not info.enabled else (lambda m: say(f"rank {info.rank}: {m}"))


class ShardedResults:
    """The results of ``cir refine`` / ``cir estimate`` written by one process or by every rank.

    Args:
        path: the results CSV to write (``--out``).
        info: this process's rank (:func:`from_environment`).
        resume: keep the finished images of an earlier run (any number of ranks) and skip them.
        poll: seconds between rank 0's looks at the other ranks' status files.
    """

    def __init__(self, path: str | os.PathLike, info: DistInfo | None = None, *, resume: bool = False,
                 poll: float = 0.5):
        self.path = os.fspath(path)
        self.info = info or DistInfo()
        self.poll = poll
        self.token = _run_token()
        own = self.path if not self.info.enabled else f"{self.path}.rank{self.info.rank}"
        if os.path.exists(self.status_path(self.info.rank)):
            os.remove(self.status_path(self.info.rank))
        self.results = PartialResults(own, resume=resume)
        self.done: set[ImageKey] = set(self.results.done)
        self.kept = len(self.results.kept)
        self.others_done = self.others_skipped = 0  # the other ranks' counts (rank 0, after finish)
        if resume:  # what other processes of earlier runs finished counts as done too
            for other in self.partial_files():
                if other != self.results.partial:
                    self.done |= {(e.scene_id, e.im_id) for e in read_results(other, allow_empty=True)}

    def status_path(self, rank: int) -> str:
        return f"{self.path}.rank{rank}.status"

    def partial_files(self) -> list[str]:
        """Every partial file of this output: the single process's and each rank's."""
        files = [self.path + ".partial"] if os.path.exists(self.path + ".partial") else []
        ranked = glob.glob(glob.escape(self.path) + ".rank*.partial")
        return files + sorted(ranked, key=lambda p: int(p.rsplit(".rank", 1)[1].split(".")[0]))

    def skip_others(self, images: Iterable[ImageKey], by_scene: bool = False) -> set[ImageKey]:
        """The images this process leaves alone: done already, or another rank's (``images`` in dataset order).

        ``by_scene``: the unit is a scene (a tracked sequence): it is done when any of its images is,
        and each rank takes whole scenes."""
        images = list(images)
        if not by_scene:
            todo = [k for k in images if k not in self.done]
            mine = set(shard(todo, self.info))
            return self.done | (set(todo) - mine)
        done_scenes = {k[0] for k in self.done}
        todo = [s for s in dict.fromkeys(k[0] for k in images) if s not in done_scenes]
        mine = set(shard(todo, self.info))
        return self.done | {k for k in images if k[0] not in mine}

    def append(self, estimates: list) -> None:
        self.results.append(estimates)

    def close(self) -> None:
        self.results.close()

    def finish(self, images: Sequence[ImageKey], *, ok: bool = True, message: str = "",
               report: Callable[[str], None] = print, done: int = 0, skipped: int = 0) -> bool:
        """Close this process's file; rank 0 (or the only process) writes ``path`` from every rank's.

        ``images``: every image with work, in dataset order (the merge's row order). ``ok`` /
        ``message``: whether this rank got through its shard, and if not why; ``done`` / ``skipped``:
        how much it did and skipped, which rank 0 adds up (``others_done``, ``others_skipped``).
        Returns True when ``path`` was written (always False on ranks other than 0).
        """
        self.close()
        if not self.info.enabled:
            if not ok:
                return False
            others = [p for p in self.partial_files() if p != self.results.partial]
            if not others:
                os.replace(self.results.partial, self.path)
                return True
            return self._merge(images, report)
        with atomic_write(self.status_path(self.info.rank)) as f:
            json.dump({"token": self.token, "ok": bool(ok), "message": message, "partial": self.results.partial,
                       "done": int(done), "skipped": int(skipped)}, f)
        if not self.info.is_main:
            return False
        statuses = self._wait()
        others = [s for r, s in statuses.items() if r != self.info.rank]
        self.others_done = sum(int(s.get("done", 0)) for s in others)
        self.others_skipped = sum(int(s.get("skipped", 0)) for s in others)
        failed = {r: s for r, s in statuses.items() if not s["ok"]}
        if failed:
            finished = set()
            for p in self.partial_files():
                finished |= {(e.scene_id, e.im_id) for e in read_results(p, allow_empty=True)}
            missing = [k for k in images if k not in finished]
            for r, s in sorted(failed.items()):
                report(f"rank {r} failed: {s['message'] or 'no reason given'}")
            report(f"{len(missing)} image(s) not finished (first: "
                   + ", ".join(f"scene {k[0]} image {k[1]}" for k in missing[:5])
                   + f"); every finished image is kept in {', '.join(self.partial_files())}: "
                   "run the same command with --resume to finish them")
            return False
        written = self._merge(images, report)
        for r in range(self.info.world_size):
            if os.path.exists(self.status_path(r)):
                os.remove(self.status_path(r))
        return written

    def _wait(self) -> dict[int, dict]:
        statuses: dict[int, dict] = {}
        while len(statuses) < self.info.world_size:
            for r in range(self.info.world_size):
                if r in statuses or not os.path.exists(self.status_path(r)):
                    continue
                try:
                    with open(self.status_path(r)) as f:
                        s = json.load(f)
                except (OSError, ValueError):
                    continue  # being written
                if s.get("token") == self.token:
                    statuses[r] = s
            if len(statuses) < self.info.world_size:
                time.sleep(self.poll)
        return statuses

    def _merge(self, images: Sequence[ImageKey], report: Callable[[str], None]) -> bool:
        """``path`` from every partial file's rows (verbatim), images in dataset order, then the partials go."""
        files = self.partial_files()
        rows: dict[ImageKey, list[str]] = {}
        for p in files:
            with open(p) as f:
                lines = f.read().splitlines()[1:]
            own: dict[ImageKey, list[str]] = {}
            for line in lines:
                if not line.strip():
                    continue
                scene, im = line.split(",", 2)[:2]
                own.setdefault((int(scene), int(im)), []).append(line)
            for key, ls in own.items():
                rows.setdefault(key, ls)  # an image finished twice (a resumed run) keeps its first rows
        order = list(images) + sorted(set(rows) - set(images))
        with atomic_write(self.path) as f:
            f.write("\n".join([HEADER] + [line for k in order for line in rows.get(k, [])]) + "\n")
        for p in files:
            os.remove(p)
        return True


@dataclass
class ShardedRun:
    """What :func:`run_sharded` did: the work's result, whether ``OUT`` was written, and how to exit."""

    result: Any = None  # the work's return value (None when it did not finish)
    written: bool = False  # OUT written (rank 0, or the only process)
    failed: int | None = None  # the exit code when the run stopped early (interrupted, an error); else None
    reported: bool = False  # a failed rank wrote its status, so rank 0 reports it and does not wait for it
    done: int = 0  # what this process did and skipped, as the command's tally counted them
    skipped: int = 0

    def exit_code(self, out: ShardedResults, own: int) -> int:
        """The process's exit code. ``own``: the one its work alone earns (one process: that is it).

        Under torchrun a rank other than 0 exits 0 once its status is written: a nonzero exit makes
        torchrun stop every other rank, so one rank's skipped image (or empty shard) would cost rank 0
        its work. The status carries the rank's outcome, and rank 0 exits for the whole job: 2 when
        ``OUT`` was not written or nothing was done anywhere, 1 when any rank skipped something.
        """
        if self.failed is not None:  # a rank whose status is missing exits nonzero: rank 0 would wait for it
            quiet = out.info.enabled and not out.info.is_main and self.reported and self.failed != EXIT_INTERRUPTED
            return EXIT_OK if quiet else self.failed
        if not out.info.enabled:
            return own
        if not out.info.is_main:
            return EXIT_OK
        if not self.written or not self.done + out.others_done:
            return EXIT_FAILED
        return EXIT_PARTIAL if self.skipped or out.others_skipped else EXIT_OK

    def outcome(self, out: ShardedResults) -> str:
        """The end of the command's last line: what became of ``OUT``."""
        if self.written:
            return f"; wrote {out.path}"
        return "" if out.info.enabled and not out.info.is_main else f"; {out.path} not written"


def run_sharded(out: ShardedResults, images: Sequence[ImageKey],
                work: Callable[[set, Callable[[list], None], Callable[[], ContextManager]], Any],
                say: Callable[[str], None],
                tally: Callable[[Any], tuple[int, int]] = lambda result: (0, 0), by_scene: bool = False) -> ShardedRun:
    """Run one command's work on this process's shard of ``images`` and write ``out``.

    ``work(done, sink, critical)`` processes every image not in ``done`` (``by_scene``: whole scenes,
    see :meth:`ShardedResults.skip_others`), hands each image's rows
    to ``sink`` inside a ``critical()`` block (so Ctrl-C never cuts a row in half) and returns
    its result; ``tally(result)`` says how much it did and skipped (for rank 0's exit code).
    Ctrl-C keeps the finished images for ``--resume``; an error (OSError, RuntimeError,
    ValueError, KeyError) is reported, marks this rank failed and keeps them too.
    """
    if out.kept:
        say(f"resuming {out.results.partial}: {len(out.results.done)} image(s) already done, {out.kept} pose(s)")
    try:
        with Interrupts() as interrupts:
            result = work(out.skip_others(images, by_scene), out.append, interrupts.critical)
    except KeyboardInterrupt:
        out.close()
        say(f"interrupted: the finished images are in {out.results.partial} (a valid results CSV); "
            "continue with the same command and --resume")
        return ShardedRun(failed=EXIT_INTERRUPTED)
    except (OSError, RuntimeError, ValueError, KeyError) as err:  # e.g. --targets-only without the targets file
        say(f"error: {describe_error(err)}; the finished images are in {out.results.partial}")
        out.finish(images, ok=False, message=describe_error(err), report=say)
        return ShardedRun(failed=EXIT_FAILED, reported=True)
    try:
        done, skipped = tally(result)
        written = out.finish(images, report=say, done=done, skipped=skipped)
    except OSError as err:
        say(f"error: could not write {out.path} ({err.strerror or err}); the results are in "
            f"{', '.join(out.partial_files())}")
        return ShardedRun(result, failed=EXIT_FAILED)
    return ShardedRun(result, written, done=done, skipped=skipped)
