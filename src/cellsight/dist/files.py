"""Jobs that write a folder (a simulated scene), run where no shared file system is assumed: on a Ray worker the
job writes into a temporary folder there, and its files come back to this process, which writes them under the
job's own folder. The bytes are the job's own, so the tree is identical to a local run's.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cellsight.core.files import write_atomic
from cellsight.dist.jobs import map_jobs

#: Files one job may send back (a scene with local views of 50 tubes is ~60 MB); past this, use a shared folder.
MAX_SHIPPED_BYTES = 512 * 2**20


def write_in_temp(args: tuple[Callable[[tuple], Any], tuple]) -> dict[str, bytes]:
    """Run ``fn(job)`` with ``job[0]`` (its output folder) replaced by a temporary folder of the same name; return
    the files it wrote, relative to that folder, sorted by path."""
    from cellsight.core.errors import InputError

    fn, job = args
    with tempfile.TemporaryDirectory(prefix="cellsight-job-") as tmp:
        folder = Path(tmp) / Path(job[0]).name
        fn((folder, *job[1:]))
        files, total = {}, 0
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                files[p.relative_to(folder).as_posix()] = data = p.read_bytes()
                total += len(data)
                if total > MAX_SHIPPED_BYTES:
                    raise InputError(f"{job[0]}: the job wrote more than {MAX_SHIPPED_BYTES >> 20} MB to send back")
        return files


def write_files(folder: Path, files: dict[str, bytes]) -> None:
    """Write ``files`` (relative POSIX path -> bytes) under ``folder``, each atomically."""
    for rel, data in files.items():
        p = folder / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(p, data)


def map_folder_jobs(fn: Callable[[tuple], Any], jobs: Sequence[tuple], *, workers: int = 1, ray: str | None = None,
                    on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
    """``map_jobs`` for jobs whose first element is the folder they write. Without Ray the job writes there itself
    and its result is returned; with Ray it writes on the worker and the files are written here as each job
    finishes (the result is then the folder). ``fn`` must be a module-level function."""
    if ray is None:
        return map_jobs(fn, jobs, workers=workers, on_done=on_done)
    folders = [Path(j[0]) for j in jobs]

    def done(i: int, files: dict[str, bytes]) -> None:
        write_files(folders[i], files)
        if on_done is not None:
            on_done(i, folders[i])

    map_jobs(write_in_temp, [(fn, tuple(j)) for j in jobs], workers=workers, ray=ray, on_done=done)
    return folders
