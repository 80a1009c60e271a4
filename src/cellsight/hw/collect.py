"""The rearrangement collection loop (the tube-rack paper's semi-automatic labelling): from a known rack state,
capture, move one random tube to a random empty slot, capture again, ... Every frame's labels follow from the
initial state and the moves made, so each frame folder gets a ``gt.json`` for free.

Dataset layout (``DATASET_DIR``)::

    collect.json        the run's settings (a rerun must match them; --steps may grow)
    initial_state.json  the state the run started from
    journal.jsonl       one JSON line per event, flushed and fsynced before the next action
    frames/000000/      capture before step 0: camera.json, rgb.png, depth.png, meta.json, gt.json
    frames/000001/      capture after step 0's move, ...

Journal events: ``move`` (step, src, dst, type) is written *before* the arm moves; ``picked`` after the pick,
``placed`` after the place. Resume: the state is the initial state plus every ``placed`` move. A ``move`` without
``placed`` is finished first: if it has ``picked`` or the arm reports a held tube, only the place is repeated; else
the pick is repeated from the source slot. A frame folder is written under a temporary name and renamed when
complete, so a crash mid-write leaves no half frame, and frame k is always captured with no move in flight.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import InputError, UsageError
from cellsight.core.files import write_atomic
from cellsight.core.frame import save_frame
from cellsight.core.rack import RackModel
from cellsight.hw.base import Arm, Camera, HardwareError, Slot
from cellsight.hw.state import RackState

GT_FORMAT = "cellsight-collect-gt/1"
_MOVE_STREAM = 17


@dataclass
class CollectResult:
    out: Path
    frames: int  # frame folders in the dataset
    steps_done: int
    captured_now: int  # frames captured by this call
    resumed: bool
    motion_s: list[float] = field(default_factory=list)  # per step completed by this call (arm's durations)


def choose_move(state: RackState, seed: int, step: int) -> tuple[Slot, Slot]:
    """A random occupied source and a random empty destination, seeded by (seed, step)."""
    occ, emp = state.occupied(), state.empty_slots()
    if not occ or not emp:
        raise UsageError("the rack state needs at least one tube and one empty slot to rearrange")
    rng = np.random.default_rng([seed, _MOVE_STREAM, step])
    return occ[int(rng.integers(len(occ)))], emp[int(rng.integers(len(emp)))]


class Journal:
    """Append-only JSON lines, each flushed and fsynced before returning. A torn last line (crash mid-write) is
    skipped on reading (its action had not started) and cut off the file before the next append, so that a run
    refused after reading leaves the journal as it found it."""

    def __init__(self, path: Path):
        self.path = path
        self._keep: bytes | None = None  # the journal less its torn last line, written back by the next append

    def read(self) -> list[dict[str, Any]]:
        """The events, each checked for its shape (InputError "<path>: line N ..." otherwise)."""
        if not self.path.exists():
            return []
        try:
            lines = self.path.read_bytes().split(b"\n")
        except OSError as e:
            raise InputError(f"{self.path}: cannot read ({e.strerror})") from None
        if lines and not lines[-1].strip():
            lines.pop()
        events = []
        for i, line in enumerate(lines):
            try:
                events.append(_check_event(json.loads(line.decode("utf-8")), i + 1, self.path))
            except (ValueError, RecursionError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
                if i != len(lines) - 1:
                    raise InputError(f"{self.path}: line {i + 1} is corrupt (only the last line may be torn)") from None
                self._keep = b"".join(x + b"\n" for x in lines[:-1])
        return events

    def append(self, event: dict[str, Any]) -> None:
        if self._keep is not None:  # drop the torn tail first
            write_atomic(self.path, self._keep)
            self._keep = None
        with open(self.path, "a") as f:
            f.write(json.dumps(event) + "\n")
            f.flush()
            os.fsync(f.fileno())


def _check_event(e: Any, line: int, path: Path) -> dict[str, Any]:
    """``e`` if it is an event object (a move has an integer step and src / dst slots [row, col])."""
    if not isinstance(e, dict) or not isinstance(e.get("event"), str):
        raise InputError(f"{path}: line {line} is not a journal event (an object with an 'event' name)")
    if e["event"] == "move":
        step = e.get("step")
        slots = [e.get(k) for k in ("src", "dst")]
        if isinstance(step, bool) or not isinstance(step, int) or not all(
                isinstance(s, list) and len(s) == 2 and all(isinstance(v, int) and not isinstance(v, bool)
                                                            and 0 <= v < 1 << 16 for v in s) for s in slots):
            raise InputError(f"{path}: line {line}: a move needs an integer step and src / dst slots [row, col]")
    return e


def replay(initial: RackState, events: list[dict[str, Any]], source: str = "journal.jsonl"
           ) -> tuple[RackState, int, dict[str, Any] | None]:
    """(state after every placed move, number of placed moves, the pending move event with a 'picked' flag).
    InputError "<source>: ..." when a move does not fit the rack or the state (events as ``Journal.read`` checks)."""
    state, done, pending = initial.copy(), 0, None
    rows, cols = initial.shape
    for e in events:
        if e["event"] == "move":
            if not all(0 <= e[k][0] < rows and 0 <= e[k][1] < cols for k in ("src", "dst")):
                raise InputError(f"{source}: move of step {e['step']} ({e['src']} -> {e['dst']}) leaves the "
                                 f"{rows}x{cols} rack")
            pending = dict(e, picked=False)
        elif e["event"] == "picked" and pending is not None:
            pending["picked"] = True
        elif e["event"] == "placed" and pending is not None:
            try:
                state = state.moved(tuple(pending["src"]), tuple(pending["dst"]))  # type: ignore[arg-type]
            except InputError as err:
                raise InputError(f"{source}: step {pending['step']} does not replay ({err})") from None
            done, pending = done + 1, None
    return state, done, pending


def _settings_match(old: dict[str, Any], new: dict[str, Any]) -> None:
    for k, v in new.items():
        if k != "steps" and old.get(k) != v:
            raise UsageError(f"the dataset was collected with {k} = {old.get(k)!r}, not {v!r}: rerun the same "
                             f"command to resume, or use a new --out")


def frame_dir(out: Path, index: int) -> Path:
    return out / "frames" / f"{index:06d}"


def write_labelled_frame(frame: Any, path: Path, gt: dict[str, Any]) -> Path:
    """Frame folder + gt.json, written under a temporary name and renamed into place (atomic on POSIX); the
    temporary folder is removed when that fails. ``path`` must not exist (an existing folder is refused)."""
    if path.exists():
        raise InputError(f"{path}: exists without gt.json (not a frame this run wrote completely); move it away "
                         "and rerun the same command to resume")
    tmp = path.with_name("." + path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        save_frame(frame, tmp)
        (tmp / "gt.json").write_text(json.dumps(gt, indent=1) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


@dataclass
class _Collection:
    """One call's loop state: the rack after the ``done`` moves placed so far, ``k`` the step in hand."""

    out: Path
    arm: Arm
    journal: Journal
    hook: Callable[[str, int], None]
    say: Callable[[str], None]
    res: CollectResult
    state: RackState
    done: int
    last_move: dict[str, Any] | None
    k: int


def _check_dataset(out: Path, settings: dict[str, Any]) -> bool:
    """Check a dataset folder without writing to it: a resumed run's settings match and its frames are whole, or
    the folder is new or empty; resumed?"""
    cfg_path = out / "collect.json"
    resumed = cfg_path.exists()
    if resumed:
        _settings_match(json.loads(cfg_path.read_text()), settings)
        for d in sorted((out / "frames").glob("[0-9]*")):  # refused before anything is written or moved
            if not (d / "gt.json").exists():
                raise InputError(f"{d}: exists without gt.json (not a frame this run wrote completely); move it "
                                 "away and rerun the same command to resume")
    elif out.exists() and any(out.iterdir()):
        raise UsageError(f"{out} is not empty and holds no collection run (collect.json); use a new --out")
    return resumed


def _start_dataset(out: Path, rack: RackModel, initial: RackState, settings: dict[str, Any], resumed: bool) -> None:
    """Write collect.json (a resumed run's steps may have grown) and, on a new run, the folder and its initial
    state; drop half-written frames. Called only once every check has passed."""
    if not resumed:
        (out / "frames").mkdir(parents=True, exist_ok=True)
        write_atomic(out / "initial_state.json", json.dumps(initial.to_json(rack.name), indent=1) + "\n")
    write_atomic(out / "collect.json", json.dumps(settings, indent=1) + "\n")
    for stale in (out / "frames").glob(".*.tmp"):
        shutil.rmtree(stale)


def last_placed_move(events: list[dict[str, Any]], done: int) -> dict[str, Any] | None:
    """{"src", "dst"} of the last of the ``done`` placed moves in the journal (None before the first)."""
    placed = [e for e in events if e["event"] == "move" and e["step"] < done]
    return {"src": placed[-1]["src"], "dst": placed[-1]["dst"]} if placed else None


def _arm_call(arm: Arm, step: int, what: str, fn: Callable[[], float]) -> float:
    """``fn()`` (an arm motion, returning its duration); on any failure the arm is stopped first."""
    try:
        return fn()
    except HardwareError as e:
        arm.stop()
        raise HardwareError(f"step {step}: {what} failed ({e}); arm stopped. The journal keeps the move: check the "
                            f"cell, then rerun the same command to resume") from None
    except Exception as e:  # an SDK exception the adapter did not wrap: still stop first
        arm.stop()
        raise HardwareError(f"step {step}: {what} failed ({e.__class__.__name__}: {e}); arm stopped. Rerun the "
                            f"same command to resume") from None
    except BaseException:  # Ctrl-C or a kill: halt the arm, then let it through
        arm.stop()
        raise


def _do_move(run: _Collection, move: dict[str, Any]) -> None:
    """Finish the journaled ``move`` of step ``run.k``: pick (unless done or the gripper holds it), place."""
    arm, k = run.arm, run.k
    src, dst = tuple(move["src"]), tuple(move["dst"])
    t = 0.0
    if not move.get("picked"):
        held = arm.holding()
        if held:
            run.say(f"step {k}: the gripper holds the tube from {src}; placing it in {dst}")
        else:
            t += _arm_call(arm, k, f"pick at {src}", lambda: arm.pick(src))  # type: ignore[arg-type]
            run.journal.append({"event": "picked", "step": k})
            run.hook("picked", k)
    t += _arm_call(arm, k, f"place at {dst}", lambda: arm.place(dst))  # type: ignore[arg-type]
    run.journal.append({"event": "placed", "step": k, "motion_s": round(t, 3)})
    run.hook("placed", k)
    run.state = run.state.moved(src, dst)  # type: ignore[arg-type]
    run.done += 1
    run.res.motion_s.append(t)
    run.last_move = {"src": list(src), "dst": list(dst)}


def frame_gt(state: RackState, rack: RackModel, step: int, last_move: dict[str, Any] | None) -> dict[str, Any]:
    """The gt.json of the frame captured before step ``step``'s move, the rack being in ``state``."""
    gt = {"format": GT_FORMAT, "step": step, "rack": rack.name, "rows": rack.rows, "cols": rack.cols,
          "occupancy": state.occupancy.astype(int).tolist(), "source": "rearrangement journal",
          "moved_in_previous_step": last_move}
    if any(t is not None for t in state.types.ravel()):
        gt["types"] = state.to_json()["types"]
    return gt


def _capture_frame(run: _Collection, camera: Camera, rack: RackModel, capture_pose: np.ndarray | None) -> None:
    """Frame ``run.k`` with its labels, unless the dataset has it already."""
    fdir = frame_dir(run.out, run.k)
    if (fdir / "gt.json").exists():
        return
    if capture_pose is not None:
        _arm_call(run.arm, run.k, "move to the capture pose", lambda: run.arm.move_to(capture_pose))
    frame = camera.capture()
    write_labelled_frame(frame, fdir, frame_gt(run.state, rack, run.k, run.last_move))
    run.res.captured_now += 1


def collect_rearrange(camera: Camera, arm: Arm, rack: RackModel, initial: RackState, steps: int, out: str | Path,
                      seed: int = 0, capture_pose: np.ndarray | None = None, settings: dict[str, Any] | None = None,
                      log: Callable[[str], None] | None = None, after_journal: Callable[[str, int], None] | None = None
                      ) -> CollectResult:
    """Run (or resume) a collection of ``steps`` moves into ``out``: ``steps + 1`` labelled frames.

    ``capture_pose``: T_base_tcp the arm moves to before each capture (None: the camera is not on the arm).
    ``settings``: what identifies the run (checked on resume). ``after_journal(event, step)``: test hook called
    right after each journal write. Arm failures stop the arm and raise HardwareError with the step."""
    out = Path(out)
    if initial.shape != rack.shape:
        raise InputError(f"initial state is {initial.shape[0]}x{initial.shape[1]}, rack is {rack.rows}x{rack.cols}")
    settings = {"seed": seed, "rack": rack.to_dict(), "initial": initial.to_json(rack.name), **(settings or {}),
                "steps": steps}
    journal = Journal(out / "journal.jsonl")
    resumed = _check_dataset(out, settings)
    events = journal.read() if resumed else []
    state, done, pending = replay(initial, events, str(journal.path))
    if pending is not None and not (frame_dir(out, done) / "gt.json").exists():
        raise InputError(f"{out}: move {done} is journaled but frame {done} is missing; the dataset is inconsistent")
    _start_dataset(out, rack, initial, settings, resumed)  # every check passed: only now is anything written
    run = _Collection(out, arm, journal, after_journal or (lambda event, step: None), log or (lambda msg: None),
                      CollectResult(out, 0, done, 0, resumed), state, done, last_placed_move(events, done), done)
    if pending is not None:
        run.say(f"resuming the move of step {run.k} ({tuple(pending['src'])} -> {tuple(pending['dst'])})")
        _do_move(run, pending)
        run.k = run.done
    elif resumed:
        run.say(f"resuming at step {run.k} of {steps}")
    while True:
        _capture_frame(run, camera, rack, capture_pose)
        if run.k >= steps:
            break
        src, dst = choose_move(run.state, seed, run.k)
        move = {"event": "move", "step": run.k, "src": list(src), "dst": list(dst), "type": run.state.types[src]}
        journal.append(move)
        run.hook("move", run.k)
        _do_move(run, move)
        run.k = run.done
    run.res.steps_done = run.done
    run.res.frames = sum(1 for _ in (out / "frames").glob("[0-9]*"))
    return run.res


def dataset_frames(root: str | Path) -> list[tuple[Path, dict[str, Any]]]:
    """Every labelled frame folder (``gt.json`` beside ``camera.json``) under ``root``, sorted by path."""
    root = Path(root)
    if not root.exists():
        raise InputError(f"{root}: no such dataset folder")
    out = []
    for gt_path in sorted(root.rglob("gt.json")):
        d = gt_path.parent
        if d.name.startswith(".") or not (d / "camera.json").is_file():
            continue
        try:
            gt = json.loads(gt_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"{gt_path}: not valid JSON") from None
        if not isinstance(gt, dict) or "occupancy" not in gt:
            raise InputError(f"{gt_path}: no occupancy grid")
        out.append((d, gt))
    return out
