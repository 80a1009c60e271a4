"""Helpers shared by CLI commands: console output, outputs written atomically and checked first, progress bars."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from cellsight.cli import state
from cellsight.core.errors import InputError, UsageError
from cellsight.core.files import write_atomic, write_image

T = TypeVar("T")
console = Console(highlight=False, soft_wrap=True)


def say(msg: str) -> None:
    """Human summary line on stdout (suppressed by --quiet)."""
    if not state.QUIET:
        console.print(msg)


def _cannot(path: Path | str, e: OSError) -> InputError:
    return InputError(f"{path}: cannot write ({e.strerror or e.__class__.__name__})")


def _parent(p: Path) -> None:
    if p.is_dir():
        raise UsageError(f"{p}: is a folder; give a file name")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cannot(p, e) from None


def write_bytes(path: str | Path, data: bytes | str) -> Path:
    """Write an output file atomically (temp file in its folder, renamed over it); UsageError when ``path`` is a
    folder, InputError when it cannot be written (read-only, a file where a folder should be). No temp file stays."""
    p = Path(path)
    _parent(p)
    try:
        return write_atomic(p, data)
    except OSError as e:
        raise _cannot(p, e) from None


def write_text(path: str | Path, text: str) -> Path:
    """A text output (UTF-8), written as ``write_bytes`` writes."""
    return write_bytes(path, text)


def write_json(data: Any, path: str | Path | None) -> None:
    """Write a result as JSON (``--out FILE.json``), atomically; nothing when ``path`` is None."""
    if path is not None:
        write_bytes(path, json.dumps(data, indent=1) + "\n")


def write_png(path: str | Path, img: Any, params: Sequence[int] = ()) -> Path:
    """Write an image (BGR, as OpenCV draws it) as ``cv2.imwrite`` would (same bytes), atomically; errors as
    ``write_bytes`` gives them."""
    p = Path(path)
    _parent(p)
    try:
        return write_image(p, img, params)
    except OSError as e:
        raise _cannot(p, e) from None


def _key(p: Path) -> Path:
    return p.expanduser().resolve()


def _check_location(path: Path) -> None:
    """InputError (exit 3) when ``path``'s nearest existing ancestor is a file or not writable."""
    a = path.expanduser().absolute().parent
    while not a.exists() and a != a.parent:
        a = a.parent
    if not a.is_dir():
        raise InputError(f"{path}: cannot write ({a} is a file, not a folder)")
    if not os.access(a, os.W_OK | os.X_OK):
        raise InputError(f"{path}: cannot write ({a} is read-only)")


def check_outputs(outputs: dict[str, Path | None], inputs: Iterable[Path | None] = (),
                  folders: dict[str, Path | None] | None = None) -> None:
    """Before anything is written: UsageError (exit 2) when two outputs of one command are the same path, an output
    is one of its inputs (``--out T.png`` beside a residual plot T.png, or the input itself), or an output file is
    an existing folder; InputError (exit 3) when an output's location cannot be written (read-only, a file where a
    folder should be). ``outputs`` maps what is written (for the message) to where; ``folders`` likewise for
    output folders (an existing folder is fine there, a file is not)."""
    seen: dict[Path, str] = {}
    ins = {_key(p): p for p in inputs if p is not None}
    everything = [(w, p, False) for w, p in outputs.items()] + [(w, p, True) for w, p in (folders or {}).items()]
    for what, path, is_folder in everything:
        if path is None:
            continue
        k = _key(path)
        if k in ins:
            raise UsageError(f"{path}: the {what} would overwrite the input {ins[k]}; choose another output path")
        if k in seen:
            raise UsageError(f"{path}: both the {seen[k]} and the {what} would be written there; "
                             "choose another output path")
        seen[k] = what
        if not is_folder and path.is_dir():
            raise UsageError(f"{path}: the {what} would replace a folder; give a file name")
    for _, path, is_folder in everything:
        if path is None:
            continue
        if is_folder and path.exists() and not path.is_dir():
            raise InputError(f"{path}: exists and is not a folder")
        _check_location(path / "x" if is_folder and path.is_dir() else path)


def output_dir(path: Path, what: str = "output folder", inputs: Iterable[Path | None] = ()) -> Path:
    """``check_outputs`` for one output folder, then create it (InputError when that fails)."""
    check_outputs({}, inputs, {what: path})
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cannot(path, e) from None
    return path


@contextmanager
def output_errors(*outputs: Path | None) -> Iterator[None]:
    """OSError escaping the library while it writes (a read-only folder, a full disk, a file where a folder should
    be) becomes a one-line InputError naming the path, "cannot write" when it lies under one of ``outputs``."""
    try:
        yield
    except BrokenPipeError:  # stdout closed: main reports that itself
        raise
    except OSError as e:
        name = e.filename if e.filename is not None else next((p for p in outputs if p is not None), "output")
        k = _key(Path(name))
        under = any(p is not None and (k == _key(p) or _key(p) in k.parents) for p in outputs)
        if under:
            raise _cannot(name, e) from None
        raise InputError(f"{name}: {e.strerror or e.__class__.__name__}") from None


def progress(items: Iterable[T], total: int, description: str) -> Iterator[T]:
    """Iterate with a rich progress bar on stderr (hidden with --quiet, and when stderr is not a terminal: a log or
    a pipe gets no bar, and no blank line before an error)."""
    if state.QUIET or not sys.stderr.isatty():
        yield from items
        return
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=Console(stderr=True), transient=True,
    ) as bar:
        task = bar.add_task(description, total=total)
        for item in items:
            yield item
            bar.advance(task)


def run_jobs(fn: Callable[[Any], Any], jobs: list[Any], workers: int, description: str,
             ray: str | None = None, folders: bool = False) -> list[Any]:
    """Run ``fn(job)`` for every job with a progress bar and return the results in job order: in this process, in
    ``workers`` spawned processes, or as Ray tasks when ``ray`` is ``local`` or a cluster address (``--ray``; see
    ``cellsight.dist.jobs.map_jobs``). ``folders``: each job's first element is the folder it writes; with Ray the
    files are written here (``cellsight.dist.files``), so no shared file system is needed. ``fn`` must be a
    module-level function."""
    from cellsight.dist.files import map_folder_jobs
    from cellsight.dist.jobs import map_jobs

    def run(on_done: Callable[[int, Any], None] | None) -> list[Any]:
        if folders:
            return map_folder_jobs(fn, jobs, workers=workers, ray=ray, on_done=on_done)
        return map_jobs(fn, jobs, workers=workers, ray=ray, on_done=on_done)

    n = len(jobs)
    if state.QUIET or n == 0:
        return run(None)
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=Console(stderr=True), transient=True,
    ) as bar:
        task = bar.add_task(description, total=n)
        return run(lambda _i, _r: bar.advance(task))


def rerun_option() -> Any:
    """The ``--rerun FILE.rrd`` option of the cell commands and loops (docs/rerun.md)."""
    import typer

    return typer.Option(None, "--rerun", help="Write a rerun recording (.rrd) here (docs/rerun.md).")


def rerun_spawn_option() -> Any:
    """The ``--rerun-spawn`` option beside ``--rerun``."""
    import typer

    return typer.Option(False, "--rerun-spawn", help="Open the recording in a rerun viewer, when one can be started.")

