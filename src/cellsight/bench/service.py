"""``cellsight bench service``: the vision server against the issue's targets, on a real ``cellsight serve`` process.

- latency: one occupancy request (an 848x480 simulated rack frame) vs the CLI's in-process time for the same work
  (load the frame folder, ``estimate_occupancy``, ``to_json``, the overlay): medians, and their ratio (target <= 1.2);
- concurrency: 20 clients at once, all answered;
- memory: the server's resident memory after a warm-up and after ``requests`` sequential requests (target: growth
  <= 50 MB);
- durability: the server is killed with SIGKILL while requests (and an active scan that writes the type library)
  are in flight; after a restart every result whose answer had arrived is there, and the library passes SQLite's
  integrity check.
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import InputError

BOUNDARY = "cellsight-bench-7d1f"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``cellsight serve`` in a child process on a free port of 127.0.0.1."""

    def __init__(self, data: Path, seed: int = 0):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        code = "from cellsight.cli.main import run; run()"
        self.proc = subprocess.Popen([sys.executable, "-c", code, "-q", "serve", "--port", str(self.port),
                                      "--data", str(data), "--seed", str(seed)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.time() + 120
        while True:
            try:
                if _request(self.url + "/healthz", timeout=2)[0] == 200:
                    return
            except OSError:
                pass
            if self.proc.poll() is not None or time.time() > deadline:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                self.stop()
                raise InputError(f"cellsight serve did not start: {' '.join(err.split())[-300:]}")
            time.sleep(0.1)

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()


def _request(url: str, body: bytes | None = None, ctype: str | None = None, timeout: float = 300
             ) -> tuple[int, bytes]:
    req = urllib.request.Request(url, data=body, method="POST" if body is not None else "GET",
                                 headers={"Content-Type": ctype} if ctype else {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def upload_body(frame: Path) -> tuple[bytes, str]:
    out = b""
    for field, name in (("rgb", "rgb.png"), ("depth", "depth.png"), ("camera", "camera.json")):
        out += (f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{field}"; filename="{name}"\r\n\r\n'
                ).encode() + (frame / name).read_bytes() + b"\r\n"
    return out + f"--{BOUNDARY}--\r\n".encode(), f"multipart/form-data; boundary={BOUNDARY}"


def in_process_ms(frame: Path, out_json: Path, runs: int) -> list[float]:
    """The CLI's work for ``tuberack occupancy FRAME --out occ.json`` in this process (imports and models warm): read
    the frame folder, estimate, write the JSON. (The server does more: it also stores the frame and an overlay.)"""
    from cellsight.cells.tuberack import estimate_occupancy
    from cellsight.core.files import write_atomic
    from cellsight.core.frame import load_frame
    from cellsight.core.rack import RackModel

    rack = RackModel.standard()
    out = []
    for k in range(runs + 1):
        t = time.perf_counter()
        f = load_frame(frame)
        res = estimate_occupancy(f, rack, "auto")
        write_atomic(out_json, json.dumps(res.to_json(), indent=1))
        if k:  # the first run warms caches, as the server's first request does
            out.append(1000 * (time.perf_counter() - t))
    return out


def _timed_posts(url: str, body: bytes, ctype: str, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        code, _ = _request(url, body, ctype)
        if code != 200:
            raise InputError(f"occupancy request answered {code}")
        out.append(1000 * (time.perf_counter() - t))
    return out


def durability(data: Path, body: bytes, ctype: str, seed: int, scans: tuple[bytes, bytes] = (b"{}", b"{}"),
               posts: int = 12, kill_after: int = 4) -> dict[str, Any]:
    """One scan fills the type library; then the server is killed with SIGKILL while ``posts`` occupancy requests
    and a second scan are in flight (after ``kill_after`` answers); after a restart, every answered result must be
    there and the library must pass SQLite's integrity check."""
    srv = Server(data, seed)
    code, raw = _request(srv.url + "/v1/tuberack/scan", scans[0], "application/json")
    if code != 200:
        srv.stop()
        raise InputError(f"the first scan answered {code}: {raw[:200]!r}")
    answered: list[str] = [json.loads(raw)["id"]]
    lock = threading.Lock()

    def post(_: int) -> None:
        try:
            code, raw = _request(srv.url + "/v1/tuberack/occupancy", body, ctype, timeout=60)
        except (OSError, http.client.HTTPException):  # killed mid-answer: not answered
            return
        if code == 200:
            with lock:
                answered.append(json.loads(raw)["id"])

    def scan() -> None:
        try:
            _request(srv.url + "/v1/tuberack/scan", scans[1], "application/json", timeout=120)
        except (OSError, http.client.HTTPException):
            pass

    threads = [threading.Thread(target=scan)] + [threading.Thread(target=post, args=(i,)) for i in range(posts)]
    for t in threads:
        t.start()
    deadline = time.time() + 120
    while len(answered) < 1 + kill_after and time.time() < deadline:
        time.sleep(0.05)
    srv.kill()
    for t in threads:
        t.join(130)
    srv = Server(data, seed)
    try:
        lost = [rid for rid in answered if _request(f"{srv.url}/v1/results/{rid}")[0] != 200]
        stored = len(json.loads(_request(srv.url + "/v1/results?limit=1000")[1])["results"])
        types = json.loads(_request(srv.url + "/v1/types")[1])["types"]
    finally:
        srv.stop()
    integrity = "no library"
    lib = data / "types.sqlite"
    if lib.exists():
        import sqlite3

        con = sqlite3.connect(lib)
        integrity = con.execute("PRAGMA integrity_check").fetchone()[0]
        con.close()
    return {"answered_before_kill": len(answered), "lost": len(lost), "stored_after_restart": stored,
            "library_integrity": integrity, "types_after_restart": len(types),
            "staging_left": len([p for p in (data / "results").iterdir() if p.name.startswith(".")])}


def kill_points(data: Path, body: bytes, ctype: str, seed: int, kills: int) -> dict[str, Any]:
    """``durability`` ``kills`` times on one data folder, each kill after a seeded random number of answers (1-8)."""
    rng = np.random.default_rng([seed, 77])
    rows = [durability(data, body, ctype, seed, posts=10, kill_after=int(rng.integers(1, 9))) for _ in range(kills)]
    return {"kills": kills, "answered_before_kill": sum(r["answered_before_kill"] for r in rows),
            "lost": sum(r["lost"] for r in rows), "stored_after_restart": rows[-1]["stored_after_restart"],
            "library_integrity": "ok" if all(r["library_integrity"] == "ok" for r in rows) else
            next(r["library_integrity"] for r in rows if r["library_integrity"] != "ok"),
            "types_after_restart": rows[-1]["types_after_restart"],
            "staging_left": sum(r["staging_left"] for r in rows)}


def run(out_dir: str | Path, seed: int = 0, requests: int = 200, timing_runs: int = 15, kills: int = 1
        ) -> dict[str, Any]:
    from cellsight.sim.scenes.tuberack import TubeRackConfig, write_tuberack_scan

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for scratch in ("data", "data_kill", "scan"):  # the bench's own folders: every run starts empty
        shutil.rmtree(out / scratch, ignore_errors=True)
    scan = write_tuberack_scan(out / "scan", seed, 0, TubeRackConfig(image_size=(848, 480)))
    frame = scan / "global"
    (scan / "gt.json").unlink()
    body, ctype = upload_body(frame)
    data = out / "data"
    srv = Server(data, seed)
    try:
        url = srv.url + "/v1/tuberack/occupancy"
        _timed_posts(url, body, ctype, 20)  # warm-up: caches, the thread pool, the allocator's arenas
        rss0 = srv.rss_mb()
        _timed_posts(url, body, ctype, requests)
        rss1 = srv.rss_mb()
        local, http = [], []
        for _ in range(timing_runs):  # interleaved, so that a load on the machine hits both alike
            local += in_process_ms(frame, out / "occupancy.json", 1)
            http += _timed_posts(url, body, ctype, 1)
        with ThreadPoolExecutor(20) as ex:
            t = time.perf_counter()
            codes = list(ex.map(lambda _: _request(url, body, ctype)[0], range(20)))
            concurrent_s = time.perf_counter() - t
    finally:
        srv.stop()
    dur = kill_points(out / "data_kill", body, ctype, seed, kills)
    s = {"seed": seed, "frame": "848x480 simulated rack (D405-like)",
         "in_process_ms": round(float(np.median(local)), 1), "request_ms": round(float(np.median(http)), 1),
         "ratio": round(float(np.median(http) / np.median(local)), 3), "target_ratio": 1.2,
         "concurrent_20": {"answered": codes.count(200), "wall_s": round(concurrent_s, 2)},
         "memory_mb": {"after_20_warmup": round(rss0, 1), f"after_{requests}_more": round(rss1, 1),
                       "growth": round(rss1 - rss0, 1), "target_growth": 50},
         "kill9": dur, "machine": f"{os.cpu_count()} CPUs", "date": time.strftime("%Y-%m-%d")}
    (out / "summary.json").write_text(json.dumps(s, indent=1) + "\n")
    return s
