"""What every ``cir`` command shares about its outputs and its end: atomic writes, output paths checked
before any work, Ctrl-C that keeps finished work, the end-of-run summary and the exit codes.

Exit codes, the same in every command:

- ``EXIT_OK`` (0): everything done;
- ``EXIT_PARTIAL`` (1): finished, some items skipped (each reported);
- ``EXIT_FAILED`` (2): nothing done, or a usage / input error;
- ``EXIT_INTERRUPTED`` (130): stopped by SIGINT / SIGTERM, finished work kept.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from typing import IO, Callable, Iterator

EXIT_OK, EXIT_PARTIAL, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 2, 130
# what every command says to --device cuda on a machine without CUDA
NO_CUDA = ("device='cuda' but this torch build sees no CUDA GPU (torch.cuda.is_available() is False); "
           "use device='cpu'")


class OutputPathError(ValueError):
    """An output path that cannot be written; the message names it and why."""


def _first_existing(path: str) -> str:
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def _check_writable(folder: str, what: str) -> None:
    # try it: permission bits say nothing for root or on a read-only file system
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        raise OutputPathError(f"{what} is not writable ({err.strerror or err})") from None


def _check_parent(path: str, option: str) -> None:
    """The folder ``path`` would go into exists or can be made, and is writable."""
    parent = os.path.dirname(path) or "."
    existing = _first_existing(parent)
    if not os.path.isdir(existing):
        raise OutputPathError(f"{option} {path}: {existing} is a file, not a folder")
    _check_writable(existing, f"{option} {path}: folder {existing}")


def check_output_file(path: str | os.PathLike, option: str = "--out") -> str:
    """Raise :class:`OutputPathError` unless a file can be written at ``path``; returns it as ``str``."""
    path = os.path.abspath(os.fspath(path))
    if os.path.isdir(path):
        raise OutputPathError(f"{option} {path}: is a folder; give a file name")
    _check_parent(path, option)
    return path


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> str:
    """Raise :class:`OutputPathError` unless ``path`` is, or can be made, a writable folder."""
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise OutputPathError(f"{option} {path}: is a file, not a folder")
        _check_writable(path, f"{option} {path}: folder")
        return path
    _check_parent(path, option)
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """A temporary path next to ``path`` (same extension, for writers that look at it) that replaces
    ``path`` when the block ends without an exception; on an exception it is removed and ``path`` is
    left as it was."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    name = os.path.basename(path)
    stem, ext = os.path.splitext(name)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{stem}.", suffix=f".tmp{ext}")
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **open_kwargs) -> Iterator[IO]:
    """``open(path, mode)`` that writes a temporary file and moves it over ``path`` only when complete."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **open_kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def save_figure(fig, path: str | os.PathLike, **savefig_kwargs) -> None:
    """``fig.savefig(path)``, atomically; the format comes from ``path``'s extension (PNG without one)."""
    ext = os.path.splitext(os.fspath(path))[1].lstrip(".").lower() or "png"  # the temporary name can't tell
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=ext, **savefig_kwargs)


def describe_error(err: BaseException) -> str:
    """One line for an exception: its message (a KeyError's without the quotes), the type when unexpected."""
    if isinstance(err, KeyError) and err.args:
        return str(err.args[0])
    text = str(err) or type(err).__name__
    if isinstance(err, (OSError, ValueError, KeyError)):
        return text
    return f"{type(err).__name__}: {text}"


class Interrupts:
    """SIGINT and SIGTERM raise ``KeyboardInterrupt``, but never inside a ``critical()`` block (an
    append to a partial file): there the interrupt waits until the block is done."""

    def __init__(self) -> None:
        self._depth = 0
        self._pending = False
        self._old: dict[int, object] = {}

    def __enter__(self) -> "Interrupts":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    @property
    def pending(self) -> bool:
        """An interrupt arrived during a critical block and waits for its end (a loop may stop early)."""
        return self._pending

    def _handle(self, signum, frame) -> None:
        if self._depth and not self._pending:
            self._pending = True
        else:  # outside a critical block, or a second signal: stop now
            self._pending = False
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if not self._depth and self._pending:
            self._pending = False
            raise KeyboardInterrupt


@dataclass
class RunSummary:
    """What a command did: items done, items skipped with their reasons, and objects whose solver stalled."""

    unit: str = "image"  # what ``done`` counts
    done: int = 0
    skipped: list[str] = field(default_factory=list)  # one reason each
    stalled: list[str] | None = None  # where an object's solver stalled; None: the refiner does not say

    def skip(self, reason: str) -> None:
        self.skipped.append(reason)

    def exit_code(self) -> int:
        if not self.done:
            return EXIT_FAILED
        return EXIT_PARTIAL if self.skipped else EXIT_OK

    def lines(self, limit: int = 10) -> list[str]:
        """The summary: a count line, then the first ``limit`` skip reasons and stalled objects."""
        stalled = "" if self.stalled is None else f", {len(self.stalled)} object(s) whose solver stalled"
        out = [f"{self.done} {self.unit}(s) done, {len(self.skipped)} skipped{stalled}"]
        for title, items in (("skipped", self.skipped), ("solver stalled", self.stalled or [])):
            for item in items[:limit]:
                out.append(f"  {title}: {item}")
            if len(items) > limit:
                out.append(f"  ... and {len(items) - limit} more {title}")
        return out

    def print(self, prog: str, stream: Callable[[str], None] | None = None) -> None:
        write = stream or (lambda s: print(s, file=sys.stderr))
        for line in self.lines():
            write(f"{prog}: {line}")
