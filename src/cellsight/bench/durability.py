"""``cellsight bench durability``: kill -9 at seeded random points of the journaled commands, then check that
nothing committed was lost and nothing half-written is visible.

- ``collect``: ``collect rearrange`` (simulated cell) is killed at a random time of its run; the frames then on disk
  must each be whole (gt.json, camera.json and a decodable depth.png), the journal readable (only its last line
  may be torn); the same command then resumes, and the finished dataset must equal an uninterrupted run's, byte
  for byte (every gt.json and depth.png).
- ``analyze``: a sequence of ``tuberack analyze`` runs grows one type library; one of them is killed at a random
  time; the library must pass SQLite's integrity check and hold that scan's observations all or not at all, the
  result JSON must be absent or whole; the killed command is rerun, and the library must then equal an
  uninterrupted sequence's (the same types, and every tube of every scan with the same type).

Each kill point is seeded (``--seed``); the summary lists them with what was on disk at the kill.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.errors import InputError, UsageError
from cellsight.core.files import write_atomic

COMMANDS = ("collect", "analyze")
_MAIN = "from cellsight.cli.main import run; run()"


def _argv(args: Sequence[str | Path]) -> list[str]:
    return [sys.executable, "-c", _MAIN, "-q", *map(str, args)]


def _run(args: Sequence[str | Path], timeout: float = 900) -> float:
    """Run a cellsight command to its end; its wall time. InputError with its stderr when it fails."""
    t = time.perf_counter()
    p = subprocess.run(_argv(args), capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise InputError(f"`cellsight {' '.join(map(str, args))}` failed (exit {p.returncode}): "
                         f"{' '.join(p.stderr.split())[-300:]}")
    return time.perf_counter() - t


def _kill_at(args: Sequence[str | Path], after_s: float, progress: Callable[[], int] | None = None,
             events: int = 0) -> bool:
    """Start a cellsight command and SIGKILL it ``after_s`` seconds later, counted from the moment ``progress()``
    first reaches ``events`` (from the start without ``progress``); True when it was killed (False: it had already
    finished)."""
    p = subprocess.Popen(_argv(args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if progress is not None:
            while progress() < events:
                if p.poll() is not None:
                    return False
                time.sleep(0.005)
        p.wait(timeout=after_s)
        return False
    except subprocess.TimeoutExpired:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        return True


def _startup_s() -> float:
    """Wall time of a command that only starts the CLI: kills before it would hit the interpreter's start-up."""
    return _run(["info", "--help"])


def _kill_times(rng: np.random.Generator, kills: int, wall_s: float, startup_s: float = 0.0) -> list[float]:
    """Seeded kill times spread over the working part of a run of ``wall_s`` seconds (from the CLI's start-up to
    98 % of the run)."""
    lo = min(startup_s, 0.5 * wall_s)
    return [float(t) for t in rng.uniform(lo, 0.98 * wall_s, kills)]


# --- collect ---------------------------------------------------------------------------------------------------

def _frames_on_disk(out: Path) -> tuple[list[str], list[str]]:
    """(visible frame folders, problems): each visible frame folder must be whole."""
    names, problems = [], []
    for d in sorted((out / "frames").glob("[0-9]*")) if (out / "frames").is_dir() else []:
        names.append(d.name)
        try:
            json.loads((d / "gt.json").read_text())
            json.loads((d / "camera.json").read_text())
        except (OSError, ValueError) as e:
            problems.append(f"{d.name}: {e.__class__.__name__}")
            continue
        if cv2.imread(str(d / "depth.png"), cv2.IMREAD_UNCHANGED) is None:
            problems.append(f"{d.name}: depth.png not decodable")
    return names, problems


def _journal_problems(path: Path) -> list[str]:
    """Lines of the journal that do not parse, except a torn last line."""
    if not path.is_file():
        return []
    lines = [x for x in path.read_bytes().split(b"\n") if x.strip()]
    bad = []
    for i, line in enumerate(lines[:-1]):
        try:
            json.loads(line)
        except ValueError:
            bad.append(f"journal line {i + 1} corrupt")
    return bad


def _dataset_bytes(out: Path) -> dict[str, bytes]:
    return {f"{d.name}/{f}": (d / f).read_bytes() for d in sorted((out / "frames").glob("[0-9]*"))
            for f in ("gt.json", "depth.png")}


def _left_temp(out: Path) -> list[str]:
    return [str(p.relative_to(out)) for p in out.rglob("*") if p.name.endswith(".tmp")]


def _collect_progress(out: Path) -> int:
    """Journal lines plus frame folders written so far: a count that only grows during a collect run."""
    try:
        lines = (out / "journal.jsonl").read_bytes().count(b"\n")
    except OSError:
        lines = 0
    frames = out / "frames"
    return lines + (sum(1 for _ in frames.glob("[0-9]*")) if frames.is_dir() else 0)


def _timeline(args: Sequence[str | Path], progress: Callable[[], int]) -> tuple[float, list[float]]:
    """Run a command to its end, polling ``progress()``: (wall time, the time each count was first reached)."""
    p = subprocess.Popen(_argv(args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0, seen = time.perf_counter(), []
    while True:
        done = p.poll() is not None
        n = progress()
        seen += [time.perf_counter() - t0] * max(n - len(seen), 0)
        if done:
            break
        time.sleep(0.002)
    if p.returncode != 0:
        err = p.stderr.read().decode(errors="replace") if p.stderr else ""
        raise InputError(f"`cellsight {' '.join(map(str, args))}` failed (exit {p.returncode}): "
                         f"{' '.join(err.split())[-300:]}")
    return time.perf_counter() - t0, seen


def collect_kills(out: Path, kills: int, seed: int, steps: int, log: Callable[[str], None]) -> dict[str, Any]:
    """Each kill point: a seeded event of the run (a journal line or a frame appearing) and a seeded delay after it,
    up to the time the reference run took to its next event (or its end), so the points spread over the run
    whatever the load."""
    state = out / "state.json"
    _run(["collect", "random-state", "--tubes", "8", "--seed", seed, "--out", state])
    args = ["collect", "rearrange", "--initial", state, "--steps", steps, "--depth-only", "--seed", seed]
    wall, times = _timeline([*args, "--out", out / "reference"], functools.partial(_collect_progress,
                                                                                 out / "reference"))
    ref = _dataset_bytes(out / "reference")
    n_events = len(times)
    rng = np.random.default_rng([seed, 9])
    rows = []
    for k in range(kills):
        event = int(rng.integers(n_events))
        nxt = times[event + 1] if event + 1 < n_events else wall
        delay = float(rng.uniform(0, max(nxt - times[event], 0.005)))
        ds = out / f"kill_{k:02d}"
        killed = _kill_at([*args, "--out", ds], delay, functools.partial(_collect_progress, ds), event)
        frames, problems = _frames_on_disk(ds)
        problems += _journal_problems(ds / "journal.jsonl")
        _run([*args, "--out", ds])  # the same command resumes
        same = _dataset_bytes(ds) == ref
        left = _left_temp(ds)
        rows.append({"after_event": event, "delay_s": round(delay, 3), "killed": killed, "frames_at_kill": len(frames),
                     "half_written": problems, "same_as_uninterrupted": same, "temp_files_left": left})
        log(f"collect kill {k + 1}/{kills} {delay:.2f} s after event {event} of {n_events}: {len(frames)} frames on "
            f"disk, {'whole' if not problems else problems}; resumed {'identical' if same else 'DIFFERENT'}")
    return {"reference_s": round(wall, 1), "steps": steps, "frames": len(ref) // 2, "events": n_events,
            "points": rows}


# --- analyze ---------------------------------------------------------------------------------------------------

def library_state(path: Path) -> dict[str, Any]:
    """The library's content that matters: its types (id, name) and each observation's type."""
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        integrity = con.execute("PRAGMA integrity_check").fetchone()[0]
        types = sorted(con.execute("SELECT id, name FROM types").fetchall())
        obs = sorted(con.execute("SELECT scan_id, row, col, type_id FROM observations").fetchall())
    finally:
        con.close()
    return {"integrity": integrity, "types": [list(t) for t in types], "observations": [list(o) for o in obs]}


def _scan_counts(state: dict[str, Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for scan_id, *_ in state["observations"]:
        out[scan_id] = out.get(scan_id, 0) + 1
    return out


def analyze_kills(out: Path, kills: int, seed: int, scans: int, log: Callable[[str], None]) -> dict[str, Any]:
    _run(["sim", "tuberack", "--n", scans, "--seed", seed, "--tubes", "10:16", "--types", "2:3", "--sensor",
          "ideal", "--out", out / "scans"])
    folders = sorted((out / "scans").glob("scene_*"))

    def analyze(i: int, lib: Path, res: Path) -> list[str | Path]:
        return ["tuberack", "analyze", folders[i], "--library", lib, "--scan-id", f"scan{i}", "--out", res]

    ref_lib, walls, ref_states = out / "reference" / "library.sqlite", [], []
    ref_lib.parent.mkdir(parents=True, exist_ok=True)
    for i in range(len(folders)):
        walls.append(_run(analyze(i, ref_lib, out / "reference" / f"result{i}.json")))
        ref_states.append(library_state(ref_lib))
    rng = np.random.default_rng([seed, 11])
    rows, startup = [], _startup_s()
    for k in range(kills):
        i = int(rng.integers(len(folders)))
        t = _kill_times(rng, 1, walls[i], startup)[0]
        d = out / f"kill_{k:02d}"
        d.mkdir(parents=True, exist_ok=True)
        lib = d / "library.sqlite"
        for j in range(i):
            _run(analyze(j, lib, d / f"result{j}.json"))
        killed = _kill_at(analyze(i, lib, d / f"result{i}.json"), t)
        problems = []
        n_at_kill = None
        if lib.exists():
            st = library_state(lib)
            if st["integrity"] != "ok":
                problems.append(f"integrity_check: {st['integrity']}")
            n_at_kill = _scan_counts(st).get(f"scan{i}", 0)
            if n_at_kill not in (0, _scan_counts(ref_states[i]).get(f"scan{i}", 0)):
                problems.append(f"scan{i}: {n_at_kill} observations (partial)")
        res = d / f"result{i}.json"
        if res.exists():
            try:
                json.loads(res.read_text())
            except ValueError:
                problems.append(f"{res.name}: half-written")
        _run(analyze(i, lib, res))  # the same command again
        same = library_state(lib) == ref_states[i]
        rows.append({"scan": i, "kill_s": round(t, 2), "killed": killed, "observations_at_kill": n_at_kill,
                     "half_written": problems, "same_as_uninterrupted": same, "temp_files_left": _left_temp(d)})
        log(f"analyze kill {k + 1}/{kills} in scan {i} at {t:.1f} s: "
            f"{'whole' if not problems else problems}; rerun {'identical' if same else 'DIFFERENT'}")
    return {"reference_s": [round(w, 1) for w in walls], "scans": len(folders),
            "types": len(ref_states[-1]["types"]), "points": rows}


def run(out_dir: str | Path, commands: Sequence[str] = COMMANDS, kills: int = 20, seed: int = 0, steps: int = 4,
        scans: int = 3, log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """kill -9 ``kills`` times into each of ``commands`` (collect | analyze); writes and returns the summary."""
    bad = [c for c in commands if c not in COMMANDS]
    if bad or not commands:
        raise UsageError(f"--command must be among {', '.join(COMMANDS)}, got {', '.join(bad) or 'none'}")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise UsageError(f"{out} is not empty; durability runs need a fresh folder (they kill into it)")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    s: dict[str, Any] = {"seed": seed, "kills": kills, "date": time.strftime("%Y-%m-%d"),
                         "machine": f"{os.cpu_count()} CPUs"}
    if "collect" in commands:
        s["collect"] = collect_kills(out / "collect", kills, seed, steps, log)
    if "analyze" in commands:
        s["analyze"] = analyze_kills(out / "analyze", kills, seed, scans, log)
    for c in commands:
        pts = s[c]["points"]
        s[c]["killed"] = sum(p["killed"] for p in pts)
        s[c]["half_written"] = sum(bool(p["half_written"]) for p in pts)
        s[c]["different_after_rerun"] = sum(not p["same_as_uninterrupted"] for p in pts)
        s[c]["temp_files_left"] = sum(bool(p["temp_files_left"]) for p in pts)
    s["wall_s"] = round(time.perf_counter() - t0, 1)
    write_atomic(out / "summary.json", json.dumps(s, indent=1) + "\n")
    return s
