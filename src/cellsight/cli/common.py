"""Helpers shared by CLI commands: console output, JSON results, progress bars."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from cellsight.cli import state
from cellsight.core.errors import InputError, UsageError

T = TypeVar("T")
console = Console(highlight=False, soft_wrap=True)


def say(msg: str) -> None:
    """Human summary line on stdout (suppressed by --quiet)."""
    if not state.QUIET:
        console.print(msg)


def write_json(data: Any, path: str | Path | None) -> None:
    """Write a result as JSON (``--out FILE.json``)."""
    if path is None:
        return
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(data, indent=1) + "\n")
    except OSError as e:
        raise InputError(f"{p}: cannot write ({e.strerror})") from None


def check_outputs(outputs: dict[str, Path | None], inputs: Iterable[Path | None] = ()) -> None:
    """UsageError when two outputs of one command are the same file, or an output is one of its inputs: the second
    write would replace the first's content (``--out T.png`` beside a residual plot T.png), or the input itself.
    ``outputs`` maps what is written (for the message) to where."""
    def key(p: Path) -> Path:
        return p.expanduser().resolve()

    seen: dict[Path, str] = {}
    ins = {key(p): p for p in inputs if p is not None}
    for what, path in outputs.items():
        if path is None:
            continue
        k = key(path)
        if k in ins:
            raise UsageError(f"{path}: the {what} would overwrite the input {ins[k]}; choose another output path")
        if k in seen:
            raise UsageError(f"{path}: both the {seen[k]} and the {what} would be written there; "
                             "choose another output path")
        seen[k] = what


def write_png(path: Path, img: Any) -> None:
    """Write an image (BGR, as OpenCV draws it); InputError when it cannot be written."""
    import cv2

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror})") from None
    if not cv2.imwrite(str(path), img):
        raise InputError(f"{path}: could not write PNG")


def progress(items: Iterable[T], total: int, description: str) -> Iterator[T]:
    """Iterate with a rich progress bar on stderr (hidden with --quiet)."""
    if state.QUIET:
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


def run_jobs(fn: Callable[[Any], Any], jobs: list[Any], workers: int, description: str) -> None:
    """Run ``fn(job)`` for every job with a progress bar, in ``workers`` processes when more than one ('spawn':
    Open3D's thread pool does not survive fork safely). ``fn`` must be a module-level function."""
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    n = len(jobs)
    if workers == 1 or n <= 1:
        for _ in progress((fn(j) for j in jobs), n, description):
            pass
        return
    with ProcessPoolExecutor(min(workers, os.cpu_count() or 1, n), mp_context=get_context("spawn")) as ex:
        for f in progress(as_completed([ex.submit(fn, j) for j in jobs]), n, description):
            f.result()
