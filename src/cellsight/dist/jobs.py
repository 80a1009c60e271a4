"""``map_jobs``: one module-level function over a list of jobs, in this process, in a spawn process pool or as Ray
tasks, with the results in job order whatever ran them.

A job carries everything its result depends on (the run seed and the scene index), never which worker runs it or
when, so the three ways give the same results (and the same bytes for the files the jobs write).

>>> map_jobs(square, [1, 2, 3], ray="local", workers=2)   # a local Ray cluster of 2 CPUs, shut down after
[1, 4, 9]
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from cellsight.core.errors import CellsightError, InputError, UsageError

J = TypeVar("J")
R = TypeVar("R")

INSTALL_HINT = "install the dist extra: pip install 'cellsight[dist]'"
#: Ray tasks in flight per CPU of the cluster: enough to keep every worker busy, few enough that results (which may
#: be large arrays) do not pile up in the object store before the driver takes them.
_IN_FLIGHT_PER_CPU = 2
#: Seconds to wait for a TCP connection to a cluster address before saying it is unreachable.
CONNECT_TIMEOUT_S = 5.0


class JobError(CellsightError):
    """A job failed on the Ray cluster without an exception to re-raise (its worker died, it was cancelled)."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UsageError(f"--ray needs Ray, which is not installed; {INSTALL_HINT}") from None
    return ray


def _one_line(e: BaseException) -> str:
    lines = [s.strip() for s in str(e).splitlines() if s.strip()]
    return f"{e.__class__.__name__}: {lines[0] if lines else ''}"


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """InputError (one line) when ``address`` (``ray://host:port`` or ``host:port``) takes no TCP connection within
    ``timeout_s``: ray.init itself waits minutes for a GCS that is not there. ``auto`` and ``local`` pass."""
    import socket

    if address in ("auto", "local"):
        return
    hostport = address.removeprefix("ray://").rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UsageError(f"--ray: {address!r} is not local, auto, ray://HOST:PORT or HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        reason = "timed out" if isinstance(e, TimeoutError) else (e.strerror or e.__class__.__name__)
        raise InputError(f"could not connect to the Ray cluster at {address!r} ({reason}); is the head node up and "
                         f"the port open?") from None


@contextmanager
def ray_session(address: str, workers: int = 1) -> Iterator[Any]:
    """Connect to Ray for the duration of the block and yield the ``ray`` module. ``address`` is ``local`` (start a
    quiet local cluster of ``workers`` CPUs, shut down on exit), ``auto`` (the cluster this node belongs to) or a
    cluster address (``ray://head:10001``, ``host:6379``). Reuses a connection that is already open (and leaves it
    open). UsageError when Ray is missing or the address is empty; InputError (one line) when the connection fails."""
    if not address or not address.strip():
        raise UsageError("--ray needs 'local' or a cluster address (ray://host:10001 or auto)")
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    address = address.strip()
    local = address == "local"
    check_reachable(address)
    kw: dict[str, Any] = {"num_cpus": max(1, workers), "include_dashboard": False} if local else {"address": address}
    # Our package on the workers: installed on every node (docs/ray.md); a source checkout on a local cluster gets
    # PYTHONPATH from this process's environment, inherited by the raylet.
    try:
        ray.init(**kw, log_to_driver=False, configure_logging=False, logging_level="ERROR")
    except Exception as e:  # Ray raises ConnectionError, RuntimeError, ValueError... for a bad address
        where = "start a local Ray cluster" if local else f"connect to the Ray cluster at {address!r}"
        raise InputError(f"could not {where} ({_one_line(e)})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _ray_map(fn: Callable[[J], R], jobs: Sequence[J], address: str, workers: int,
             on_done: Callable[[int, R], None] | None) -> list[R]:
    with ray_session(address, workers) as ray:
        remote = ray.remote(fn).options(num_cpus=1, max_retries=0)
        cpus = max(1, int(ray.cluster_resources().get("CPU", workers)))
        limit = _IN_FLIGHT_PER_CPU * cpus
        results: list[Any] = [None] * len(jobs)
        pending: dict[Any, int] = {}
        nxt = 0
        while nxt < len(jobs) or pending:
            while nxt < len(jobs) and len(pending) < limit:
                pending[remote.remote(jobs[nxt])] = nxt
                nxt += 1
            ready, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ready[0])
            try:
                results[i] = ray.get(ready[0])
            except ray.exceptions.RayError as e:
                for ref in pending:
                    ray.cancel(ref, force=True)
                cause = getattr(e, "cause", None)
                if isinstance(cause, Exception):
                    raise cause from None  # as a local run raises it (CellsightErrors keep their exit code)
                raise JobError(f"job {i} failed on the Ray cluster ({_one_line(e)})") from None
            if on_done is not None:
                on_done(i, results[i])
        return results


def _pool_map(fn: Callable[[J], R], jobs: Sequence[J], workers: int,
              on_done: Callable[[int, R], None] | None) -> list[R]:
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    results: list[Any] = [None] * len(jobs)
    # 'spawn': Open3D's thread pool does not survive fork safely.
    with ProcessPoolExecutor(min(workers, os.cpu_count() or 1, len(jobs)), mp_context=get_context("spawn")) as ex:
        futures = {ex.submit(fn, j): i for i, j in enumerate(jobs)}
        for f in as_completed(futures):
            i = futures[f]
            results[i] = f.result()
            if on_done is not None:
                on_done(i, results[i])
    return results


def ticker(progress: Any, total: int, description: str) -> Any:
    """An ``on_done`` callback for ``map_jobs`` that advances a ``progress(items, total, description)`` iterator
    (the CLI's bar) once per finished job; None without ``progress``."""
    if progress is None or total == 0:
        return None
    bar = progress(iter(range(total)), total, description)
    next(bar, None)  # shows the bar at 0
    return lambda _i, _r: next(bar, None)


def map_jobs(fn: Callable[[J], R], jobs: Sequence[J], *, workers: int = 1, ray: str | None = None,
             on_done: Callable[[int, R], None] | None = None) -> list[R]:
    """``[fn(j) for j in jobs]``, in job order. ``ray=None``: in this process (``workers == 1``) or in ``workers``
    spawned processes; ``ray="local"`` or an address: as Ray tasks (a local cluster gets ``workers`` CPUs; a
    cluster uses all of its CPUs, one per task). ``fn`` must be a module-level function and jobs and results
    picklable. ``on_done(index, result)`` is called in this process as each job finishes (for progress bars).
    A job's exception propagates: as itself locally and for CellsightErrors from Ray, else as a one-line InputError
    naming the job."""
    if workers < 1:
        raise UsageError(f"workers must be >= 1, got {workers}")
    jobs = list(jobs)
    if ray is not None:
        return _ray_map(fn, jobs, ray, workers, on_done) if jobs else []
    if workers == 1 or len(jobs) <= 1:
        results = []
        for i, j in enumerate(jobs):
            results.append(fn(j))
            if on_done is not None:
                on_done(i, results[-1])
        return results
    return _pool_map(fn, jobs, workers, on_done)
