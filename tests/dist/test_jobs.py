"""map_jobs: in order, the same results here, in processes and on Ray; errors as one line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cellsight.core.errors import InputError, UsageError
from cellsight.dist.jobs import check_reachable, map_jobs, ray_session, ticker


def draw(job: tuple[int, int]) -> list[float]:
    seed, i = job
    return np.random.default_rng([seed, i]).random(3).tolist()


def fail_on_two(i: int) -> int:
    if i == 2:
        raise InputError(f"scene {i}: bad\nsecond line")
    return i


def crash_on_one(i: int) -> int:
    if i == 1:
        raise ValueError("not ours")
    return i


JOBS = [(7, i) for i in range(6)]


def test_local_runs_in_order():
    done = []
    assert map_jobs(draw, JOBS, on_done=lambda i, r: done.append(i)) == [draw(j) for j in JOBS]
    assert done == list(range(6))
    assert map_jobs(draw, []) == []


def test_processes_give_the_same_results():
    assert map_jobs(draw, JOBS, workers=2) == [draw(j) for j in JOBS]


def test_ray_gives_the_same_results_in_job_order(ray_local):
    done = []
    assert map_jobs(draw, JOBS, workers=2, ray="local", on_done=lambda i, r: done.append(i)) == \
        [draw(j) for j in JOBS]
    assert sorted(done) == list(range(6))
    assert ray_local.is_initialized()  # an open connection is reused and left open
    assert map_jobs(draw, [], ray="local") == []


def test_ray_job_error_keeps_its_class(ray_local):
    with pytest.raises(InputError, match="scene 2: bad"):
        map_jobs(fail_on_two, list(range(4)), ray="local")
    with pytest.raises(ValueError, match="^not ours$"):
        map_jobs(crash_on_one, list(range(3)), ray="local")
    with pytest.raises(InputError, match="scene 2"):
        map_jobs(fail_on_two, list(range(4)), workers=2)


def test_ticker_advances_once_per_job():
    seen = []

    def progress(items, total, description):
        for x in items:
            yield x
            seen.append(x)

    tick = ticker(progress, 3, "d")
    map_jobs(draw, JOBS[:3], on_done=tick)
    assert seen == [0, 1, 2] and ticker(None, 3, "d") is None


def test_bad_workers_and_addresses():
    with pytest.raises(UsageError):
        map_jobs(draw, JOBS, workers=0)
    with pytest.raises(UsageError, match="not local, auto"):
        check_reachable("bogus")
    with pytest.raises(InputError, match="could not connect to the Ray cluster at '127.0.0.1:1'"):
        check_reachable("127.0.0.1:1", timeout_s=2)
    with pytest.raises(UsageError, match="needs 'local' or a cluster address"):
        with ray_session(" "):
            pass


def test_ray_missing_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(UsageError) as e:
        map_jobs(draw, JOBS, ray="local")
    msg = str(e.value)
    assert "\n" not in msg and "pip install 'cellsight[dist]'" in msg


def _cli(*argv: str) -> subprocess.CompletedProcess:
    code = "import sys; from cellsight.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=60)


def test_cli_bad_address_is_one_line(tmp_path):
    r = _cli("sim", "tuberack", "--n", "1", "--sensor", "ideal", "--out", str(tmp_path / "o"), "--ray", "127.0.0.1:1")
    assert r.returncode == 3, r.stderr
    lines = [s for s in r.stderr.splitlines() if s.strip()]
    assert len(lines) == 1 and "could not connect to the Ray cluster at '127.0.0.1:1'" in lines[0]


def test_cli_ray_missing_is_one_line(tmp_path):
    code = ("import sys; sys.modules['ray'] = None; from cellsight.cli.main import main; "
            "sys.exit(main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, "sim", "tuberack", "--n", "1", "--sensor", "ideal", "--out",
                        str(tmp_path / "o"), "--ray", "local"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = [s for s in r.stderr.splitlines() if s.strip()]
    assert len(lines) == 1 and "pip install 'cellsight[dist]'" in lines[0]
