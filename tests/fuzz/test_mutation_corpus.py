"""Issue #28 item 6: a deterministic mutation corpus over every loader and parser.

Valid seeds of each input kind are written to a temp folder, then mutated (seeded numpy RNG): truncated at random
offsets, bits and bytes flipped, chunks spliced or deleted, numbers in JSON/YAML/CSV replaced by NaN/Infinity/1e308,
negative, zero, strings, lists and objects, PNGs rewritten with the wrong dtype/channels/size, .npz files with wrong
arrays. Each mutated input goes through the library loader directly; the contract:

* the loader returns a valid object or raises a ``CellsightError`` (never ValueError, KeyError, cv2.error, ...);
* a refusal message is one non-empty line that names the input;
* a refused input is left exactly as it was (bytes of every file in its folder, no file added or removed).

``pytest tests/fuzz/test_mutation_corpus.py -s`` prints the counts per kind and outcome on one line.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import sqlite3
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import CellsightError
from cellsight.core.frame import RGBDFrame, load_frame, save_frame

SEED = 20240628
W, H = 64, 48
#: Mutated inputs per kind (the total must stay >= 5000: the issue's target).
N = {"frame": 700, "npz": 450, "rack": 300, "product": 300, "state": 300, "journal": 300, "poses": 300,
     "poses_csv": 150, "board": 250, "pairs_csv": 250, "handeye": 250, "cell": 300, "camera_info": 400,
     "autolab": 250, "photo": 350, "library": 300, "model": 150}
#: Values swapped into JSON / YAML / CSV fields.
BAD_VALUES: list[Any] = [math.nan, math.inf, -math.inf, 1e308, -1e308, 10**400, -1, 0, 2.7, -0.0, True, False, None,
                         "abc", "", "1e999", [], [1, 2], [[1, 2], [3]], {}, {"a": 1}, 2**63, -(2**63) - 1, 1e-320,
                         [math.nan] * 16, [[0] * 4] * 4, "\x00", "é" * 3]
BAD_CELLS = ["nan", "inf", "-inf", "1e308", "1e999", "-1", "0", "", "abc", "0x10", "1,5", "  ", "1e-400", "\x00"]


# ----------------------------------------------------------------------------------------------- byte mutations
def _truncate(rng: np.random.Generator, b: bytes) -> bytes:
    return b[: int(rng.integers(0, max(len(b), 1)))]


def _flip_bits(rng: np.random.Generator, b: bytes) -> bytes:
    if not b:
        return b
    a = bytearray(b)
    for _ in range(int(rng.integers(1, 9))):
        i = int(rng.integers(len(a)))
        a[i] ^= 1 << int(rng.integers(8))
    return bytes(a)


def _random_bytes(rng: np.random.Generator, b: bytes) -> bytes:
    if not b:
        return b
    a = bytearray(b)
    for i in rng.integers(0, len(a), int(rng.integers(1, 17))):
        a[int(i)] = int(rng.integers(256))
    return bytes(a)


def _splice(rng: np.random.Generator, b: bytes) -> bytes:
    if len(b) < 2:
        return b + b
    i, j = sorted(int(x) for x in rng.integers(0, len(b), 2))
    k = int(rng.integers(0, len(b)))
    return b[:k] + b[i:j] + b[k:]


def _delete(rng: np.random.Generator, b: bytes) -> bytes:
    if len(b) < 2:
        return b""
    i = int(rng.integers(0, len(b) - 1))
    return b[:i] + b[i + int(rng.integers(1, max(2, len(b) // 8))):]


def _garbage(rng: np.random.Generator, b: bytes) -> bytes:
    g = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    return b + g if rng.random() < 0.5 else g + b


BYTE_MUTATORS = (_truncate, _flip_bits, _random_bytes, _splice, _delete, _garbage)


def mutate_bytes(rng: np.random.Generator, b: bytes) -> tuple[bytes, str]:
    m = BYTE_MUTATORS[int(rng.integers(len(BYTE_MUTATORS)))]
    return m(rng, b), m.__name__.strip("_")


# ------------------------------------------------------------------------------------------- value mutations
def _paths(tree: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += _paths(v, prefix + (i,))
    return out


def _deep(n: int) -> Any:
    v: Any = 1
    for _ in range(n):
        v = [v]
    return v


def mutate_tree(rng: np.random.Generator, tree: Any) -> Any:
    """A copy of a parsed JSON/YAML document with one node replaced, deleted or extended."""
    tree = json.loads(json.dumps(tree))
    paths = _paths(tree)
    path = paths[int(rng.integers(len(paths)))]
    op = rng.random()
    if op < 0.75:
        new = BAD_VALUES[int(rng.integers(len(BAD_VALUES)))] if rng.random() < 0.95 else _deep(1500)
    if not path:
        return new if op < 0.75 else [tree]
    parent = tree
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    if op < 0.75:
        parent[key] = new
    elif op < 0.9:
        del parent[key]
    elif isinstance(parent, dict):
        parent[f"extra_{int(rng.integers(100))}"] = BAD_VALUES[int(rng.integers(len(BAD_VALUES)))]
    else:
        parent.append(parent[key])
    return tree


def dump_json(tree: Any) -> bytes:
    try:
        return json.dumps(tree).encode()
    except (RecursionError, ValueError):
        return b"[" * 3000


def dump_yaml(tree: Any) -> bytes:
    try:
        return yaml.safe_dump(tree, sort_keys=False).encode()
    except (RecursionError, yaml.YAMLError):
        return b"[" * 3000


def mutate_doc(rng: np.random.Generator, text: bytes, fmt: str) -> tuple[bytes, str]:
    """Half byte mutations, half structural ones (a field swapped for a bad value)."""
    if rng.random() < 0.45:
        return mutate_bytes(rng, text)
    tree = json.loads(text) if fmt == "json" else yaml.safe_load(text)
    new = mutate_tree(rng, tree)
    return (dump_json(new) if fmt == "json" else dump_yaml(new)), "value"


def mutate_csv(rng: np.random.Generator, text: bytes) -> tuple[bytes, str]:
    if rng.random() < 0.4:
        return mutate_bytes(rng, text)
    rows = list(csv.reader(io.StringIO(text.decode())))
    r, c = int(rng.integers(len(rows))), int(rng.integers(len(rows[0])))
    op = rng.random()
    if op < 0.7 and c < len(rows[r]):
        rows[r][c] = BAD_CELLS[int(rng.integers(len(BAD_CELLS)))]
    elif op < 0.85:
        rows[r] = rows[r][:c]
    else:
        rows[r] = rows[r] + ["1"] * int(rng.integers(1, 4))
    out = io.StringIO()
    csv.writer(out).writerows(rows)
    return out.getvalue().encode(), "cell"


# ------------------------------------------------------------------------------------------- the contract
@dataclass
class Tally:
    counts: Counter
    failures: list[str]

    def record(self, kind: str, how: str, watch: Path, call: Callable[[], Any], names: tuple[str, ...]) -> None:
        before = _snapshot(watch)
        try:
            call()
        except CellsightError as e:
            self.counts[(kind, "refused")] += 1
            msg = str(e)
            if not msg or "\n" in msg or "\r" in msg:
                self.failures.append(f"{kind}/{how}: message not one line: {msg!r}")
            elif not any(n in msg for n in names):
                self.failures.append(f"{kind}/{how}: message names no input ({'/'.join(names)}): {msg!r}")
            if _snapshot(watch) != before:
                self.failures.append(f"{kind}/{how}: refused input was modified on disk ({msg})")
        except Exception as e:  # noqa: BLE001 - the whole point: any other exception is a bug
            self.counts[(kind, "crash")] += 1
            self.failures.append(f"{kind}/{how}: {e.__class__.__name__}: {str(e)[:150]} (at {_where(e)})")
        else:
            self.counts[(kind, "ok")] += 1


def _where(e: BaseException) -> str:
    tb = traceback.extract_tb(e.__traceback__)
    ours = [f for f in tb if "/cellsight/" in f.filename] or tb
    return f"{Path(ours[-1].filename).name}:{ours[-1].lineno}" if ours else "?"


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}


def _write_all(folder: Path, files: dict[str, bytes]) -> None:
    """``folder`` holding exactly ``files`` (reused between inputs: removing and making folders costs more than the
    parsers)."""
    folder.mkdir(parents=True, exist_ok=True)
    for f in folder.iterdir():
        if f.name not in files:
            shutil.rmtree(f) if f.is_dir() else f.unlink()
    for name, data in files.items():
        (folder / name).write_bytes(data)


# ---------------------------------------------------------------------------------------------------- seeds
def _seed_frame(tmp: Path) -> RGBDFrame:
    rng = np.random.default_rng(0)
    K = CameraIntrinsics(W, H, 60.0, 61.0, W / 2 - 0.5, H / 2 - 0.5, (0.01, -0.02, 0.0, 0.0, 0.001))
    depth = rng.uniform(0.4, 1.2, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = np.nan
    T = np.eye(4)
    T[:3, 3] = (0.1, -0.2, 1.0)
    return RGBDFrame(K, rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth, T, {"scene": 1, "tags": ["a"]})


def _png(img: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def _wrong_pngs(rng: np.random.Generator) -> list[bytes]:
    """Images that are valid PNG/JPEG files of the wrong kind for rgb.png or depth.png."""
    u8 = rng.integers(0, 256, (H, W), dtype=np.uint8)
    u16 = rng.integers(300, 1500, (H, W), dtype=np.uint16)
    return [_png(u8), _png(np.dstack([u16] * 3)), _png(np.dstack([u8] * 3)), _png(np.dstack([u8] * 4)),
            _png(u16), _png(u16[:1, :1]), _png(u8[:1, :1]), _png(u16[: H // 2]), _png(np.zeros((H, W), np.uint16)),
            _png(np.dstack([u8] * 3), ".jpg"), _png(u16.T.copy()), b"", _png(np.full((H, W), 65535, np.uint16)),
            _png(np.dstack([u16] * 4))]


def _rack_yaml() -> dict[str, Any]:
    return {"name": "rack_2x3", "rows": 2, "cols": 3, "pitch_mm": [20.0, 20.0], "slot_diameter_mm": 14.0,
            "top_height_mm": 60.0, "size_mm": [70.0, 50.0, 65.0], "base_height_mm": 3.0}


def _state_json() -> dict[str, Any]:
    return {"format": "cellsight-rack-state/1", "rack": "rack_2x3", "occupancy": [[1, 0, 1], [0, 1, 0]],
            "types": [["red", None, None], [None, "blue", None]]}


def _product_yaml() -> dict[str, Any]:
    return {"name": "camshaft_medium", "kind": "camshaft", "length_mm": [600, 700], "diameter_mm": [42, 45],
            "lobes": 8, "head_diameter_mm": 64,
            "tolerances": {"radius_rel": 0.25, "length_mm": 40, "straightness_mm": 4.0, "min_inlier_share": 0.6,
                           "max_tilt_deg": 15, "min_arc_share": 0.7, "min_points": 150}}


def _poses() -> list[Any]:
    rng = np.random.default_rng(1)
    out: list[Any] = []
    for i in range(4):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        xyz = rng.uniform(-0.5, 0.5, 3).round(4).tolist()
        if i % 2:
            from cellsight.core.transforms import from_xyz_quat

            out.append(np.round(from_xyz_quat(xyz, q), 12).tolist())
        else:
            out.append({"xyz": xyz, "quat_xyzw": q.round(12).tolist()})
    return out


def _cell_yaml() -> dict[str, Any]:
    return {"xarm": {"ip": "192.168.1.185", "speed_mm_s": 100, "accel_mm_s2": 500, "gripper": "lite6",
                     "z_min_mm": 10},
            "realsense": {"serial": None, "width": 848, "height": 480, "fps": 30, "preset": "High Accuracy"},
            "handeye": "T.json", "rack_pose_mm_deg": [300, 0, 0, 0, 0, 0],
            "capture_pose_mm_deg": [300, -60, 330, 180, 0, 0], "grasp_above_top_mm": 45,
            "approach_above_top_mm": 150}


def _intrinsics_docs() -> list[tuple[str, bytes]]:
    from cellsight.io.camera_info import intrinsics_to_dict

    K = CameraIntrinsics(W, H, 60.0, 61.0, 31.5, 23.5, (0.01, -0.02, 0.0, 0.0, 0.001))
    out = [("cam.yaml", dump_yaml(intrinsics_to_dict(K, "ros")))]
    out += [(f"{fmt}.json", dump_json(intrinsics_to_dict(K, fmt)))
            for fmt in ("ros1_msg", "ros2_msg", "open3d", "realsense", "camera_json")]
    return out


# ------------------------------------------------------------------------------------------- corpus per kind
def _frame_corpus(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    seed_dir = save_frame(_seed_frame(tmp), tmp / "seed_frame")
    seed = {f.name: f.read_bytes() for f in seed_dir.iterdir()}
    wrong = _wrong_pngs(rng)
    work = tmp / "frame"
    for _ in range(N["frame"]):
        files = dict(seed)
        name = list(seed)[int(rng.integers(len(seed)))]
        if name.endswith(".json"):
            files[name], how = mutate_doc(rng, seed[name], "json")
        elif rng.random() < 0.35:
            files[name], how = wrong[int(rng.integers(len(wrong)))], "wrong_image"
        else:
            files[name], how = mutate_bytes(rng, seed[name])
        if rng.random() < 0.08:
            files.pop(list(files)[int(rng.integers(len(files)))])
            how += "+missing"
        _write_all(work, files)
        check_depth = bool(rng.random() < 0.8)
        tally.record("frame", f"{name}/{how}", work, lambda c=check_depth: load_frame(work, check_depth=c),
                     ("frame", "camera.json", "rgb.png", "depth.png", "meta.json"))


def _npz_variants(rng: np.random.Generator, frame: RGBDFrame) -> dict[str, Any]:
    """The arrays of a .npz frame with one field wrong (dtype, shape, value) or missing."""
    cam = {**frame.intrinsics.to_dict(), "depth_scale": 0.001, "T_world_camera": frame.T_world_camera.tolist()}
    depth_u16 = np.nan_to_num(frame.depth_m * 1000).astype(np.uint16)
    arrays: dict[str, Any] = {"rgb": frame.rgb, "depth": depth_u16, "camera": json.dumps(cam), "meta": "{}"}
    op = int(rng.integers(9))
    if op == 0:
        arrays["camera"] = dump_json(mutate_tree(rng, cam)).decode()
    elif op == 1:
        scalar = [math.nan, math.inf, 1e308, -1, 0, 2.7, True, 7, -1e308, 0.5][int(rng.integers(10))]
        arrays[list(arrays)[int(rng.integers(4))]] = np.asarray(scalar)
    elif op == 2:
        dtype = [np.float32, np.int64, np.uint8, np.bool_, np.complex64][int(rng.integers(5))]
        arrays["depth"] = depth_u16.astype(dtype)
    elif op == 3:
        arrays["rgb"] = [frame.rgb[..., 0], frame.rgb[:1, :1], frame.rgb.astype(np.uint16), frame.rgb[None],
                         np.zeros((0, 0, 3), np.uint8), frame.rgb[..., :2]][int(rng.integers(6))]
    elif op == 4:
        del arrays["camera"]
        arrays.update({k: np.asarray(v) for k, v in cam.items() if k in ("width", "height", "depth_scale")})
        arrays["K"] = [frame.intrinsics.matrix, np.full((3, 3), np.nan), np.eye(4), np.array(["a"] * 9),
                       frame.intrinsics.matrix * -1][int(rng.integers(5))]
    elif op == 5:
        arrays["depth_m"] = [frame.depth_m.astype(np.float64) * 1e300, np.full((H, W), np.inf), frame.depth_m[0],
                             depth_u16, np.full((H, W), np.nan)][int(rng.integers(5))]
    elif op == 6:
        arrays.pop(list(arrays)[int(rng.integers(4))])
    elif op == 7:
        arrays["meta"] = [b"\xff\xfe", "[" * 5000, "{\"a\": NaN}", np.arange(3)][int(rng.integers(4))]
    else:
        arrays["camera"] = [np.arange(3), np.array([b"{}"]), "", "[]", json.dumps({**cam, "width": W * 2})][
            int(rng.integers(5))]
    return arrays


def _npz_corpus(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    frame = _seed_frame(tmp)
    seed = save_frame(frame, tmp / "seed.npz").read_bytes()
    work = tmp / "npz"
    p = work / "frame.npz"
    for _ in range(N["npz"]):
        if rng.random() < 0.5:
            data, how = mutate_bytes(rng, seed)
            _write_all(work, {"frame.npz": data})
        else:
            _write_all(work, {})
            arrays = _npz_variants(rng, frame)
            how = "arrays:" + ",".join(sorted(arrays))
            (np.savez_compressed if rng.random() < 0.5 else np.savez)(p, **arrays)
        tally.record("npz", how, work, lambda: load_frame(p), ("frame.npz",))


def _doc_corpus(tmp: Path, tally: Tally, rng: np.random.Generator, kind: str, name: str, seed: bytes, fmt: str,
                load: Callable[[Path], Any], extra: dict[str, bytes] | None = None) -> None:
    """Mutations of one text document ``name`` (json / yaml / csv), loaded by ``load(path)``."""
    work = tmp / kind
    p = work / name
    for _ in range(N[kind]):
        data, how = mutate_csv(rng, seed) if fmt == "csv" else mutate_doc(rng, seed, fmt)
        _write_all(work, {**(extra or {}), name: data})
        tally.record(kind, how, work, lambda: load(p), (name,))


def _config_corpora(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    from cellsight.calib.board import CharucoSpec
    from cellsight.calib.handeye import load_poses
    from cellsight.calib.points import read_pairs_csv
    from cellsight.cells.depalletize.product import load_product
    from cellsight.core.rack import RackModel
    from cellsight.hw.state import load_state

    rack = RackModel.from_dict(_rack_yaml())

    def state(p: Path) -> None:
        load_state(p, rack if rng.random() < 0.6 else None)

    _doc_corpus(tmp, tally, rng, "rack", "rack.yaml", dump_yaml(_rack_yaml()), "yaml", RackModel.from_yaml)
    _doc_corpus(tmp, tally, rng, "product", "product.yaml", dump_yaml(_product_yaml()), "yaml", load_product)
    _doc_corpus(tmp, tally, rng, "state", "state.json", dump_json(_state_json()), "json", state)
    _doc_corpus(tmp, tally, rng, "poses", "poses.json", dump_json({"poses": _poses()}), "json", load_poses)
    pose_rows = "x,y,z,qx,qy,qz,qw\n0.1,0.2,0.3,0,0,0,1\n0.2,0.1,0.3,0.7071068,0,0,0.7071068\n"
    _doc_corpus(tmp, tally, rng, "poses_csv", "poses.csv", pose_rows.encode(), "csv", load_poses)
    board = {"squares_x": 7, "squares_y": 5, "square_length_m": 0.04, "marker_length_m": 0.03,
             "dictionary": "DICT_5X5_100"}
    _doc_corpus(tmp, tally, rng, "board", "board.yaml", dump_yaml(board), "yaml", CharucoSpec.from_yaml)
    pairs = "camera_x,camera_y,camera_z,robot_x,robot_y,robot_z\n" + "".join(
        f"{i * 0.1:.3f},{i * 0.05:.3f},0.8,{0.3 + i * 0.1:.3f},{i * 0.05:.3f},0.1\n" for i in range(5))
    _doc_corpus(tmp, tally, rng, "pairs_csv", "pairs.csv", pairs.encode(), "csv", read_pairs_csv)


def _calib_corpora(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    from cellsight.calib.points import load_handeye
    from cellsight.core.rack import RackModel
    from cellsight.hw.cell import CellConfig
    from cellsight.io.autolab import load_intr, load_tf
    from cellsight.io.camera_info import load_intrinsics

    T = np.eye(4)
    T[:3, 3] = (0.4, 0.0, 0.5)
    T_json = dump_json({"T_robot_camera": T.tolist(), "method": "umeyama", "rmse_mm": 0.4})
    _doc_corpus(tmp, tally, rng, "handeye", "T.json", T_json, "json", load_handeye)
    rack = RackModel.from_dict(_rack_yaml())

    def cell(p: Path) -> None:
        c = CellConfig.from_yaml(p)
        c.section("xarm")
        c.placement(rack)
        c.pose("capture_pose_mm_deg")

    T_cam = dump_json({"T_gripper_camera": np.eye(4).tolist()})
    _doc_corpus(tmp, tally, rng, "cell", "cell.yaml", dump_yaml(_cell_yaml()), "yaml", cell, {"T.json": T_cam})
    docs = _intrinsics_docs()
    per = N["camera_info"] // len(docs)
    saved = N["camera_info"]
    for name, seed in docs:
        N["camera_info"] = per
        _doc_corpus(tmp, tally, rng, "camera_info", name, seed, "yaml" if name.endswith("yaml") else "json",
                    load_intrinsics)
    N["camera_info"] = saved
    intr = dump_json({"_frame": "phoxi", "_fx": 60.0, "_fy": 61.0, "_cx": 31.5, "_cy": 23.5, "_skew": 0.0,
                      "_width": W, "_height": H, "_K": 0})
    tf = b"phoxi\nworld\n0.1 0.2 0.9\n1 0 0\n0 -1 0\n0 0 -1\n"
    work = tmp / "autolab"
    for i in range(N["autolab"]):
        if i % 2:
            data, how = mutate_doc(rng, intr, "json")
            name, load = "cam.intr", load_intr
        else:
            data, how = mutate_bytes(rng, tf) if rng.random() < 0.5 else _mutate_tf(rng, tf)
            name, load = "cam.tf", load_tf
        _write_all(work, {name: data})
        tally.record("autolab", f"{name}/{how}", work, lambda: load(work / name), (name,))  # noqa: B023


def _mutate_tf(rng: np.random.Generator, tf: bytes) -> tuple[bytes, str]:
    words = tf.decode().split("\n")
    i = int(rng.integers(2, 6))
    parts = words[i].split()
    parts[int(rng.integers(len(parts)))] = BAD_CELLS[int(rng.integers(len(BAD_CELLS)))]
    words[i] = " ".join(parts)
    return "\n".join(words).encode(), "word"


def _journal_corpus(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    from cellsight.hw.collect import Journal, replay
    from cellsight.hw.state import RackState

    initial = RackState.from_json(_state_json())
    events = [{"event": "move", "step": 0, "src": [0, 0], "dst": [0, 1], "type": "red"},
              {"event": "picked", "step": 0}, {"event": "placed", "step": 0, "motion_s": 1.2},
              {"event": "move", "step": 1, "src": [1, 1], "dst": [1, 0], "type": None}, {"event": "picked", "step": 1}]
    seed = "".join(json.dumps(e) + "\n" for e in events).encode()
    work = tmp / "journal"
    p = work / "journal.jsonl"

    def read_replay() -> None:
        replay(initial, Journal(p).read())

    for _ in range(N["journal"]):
        if rng.random() < 0.5:
            data, how = mutate_bytes(rng, seed)
        else:
            evs = mutate_tree(rng, events)
            lines = [dump_json(e).decode() for e in evs] if isinstance(evs, list) else [dump_json(evs).decode()]
            data, how = ("\n".join(lines) + "\n").encode(), "value"
        _write_all(work, {"journal.jsonl": data})
        tally.record("journal", how, work, read_replay, ("journal.jsonl",))


def _photo_corpus(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    from cellsight.cells.disassembly.photo import read_photo

    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    seeds = {".png": _png(img), ".jpg": _png(img, ".jpg")}
    wrong = _wrong_pngs(rng)
    work = tmp / "photo"
    for i in range(N["photo"]):
        ext = (".png", ".jpg")[i % 2]
        if rng.random() < 0.2:
            data, how = wrong[int(rng.integers(len(wrong)))], "wrong_image"
        else:
            data, how = mutate_bytes(rng, seeds[ext])
        name = f"photo{ext}"
        _write_all(work, {name: data})
        tally.record("photo", f"{ext}/{how}", work, lambda: read_photo(work / name), (name,))  # noqa: B023


#: SQL-level damage to a copy of a valid library (each one statement or script).
LIBRARY_DAMAGE = [
    "UPDATE types SET prototype = 'abc'", "UPDATE types SET prototype = X'0001'",
    "UPDATE types SET n_obs = 'many'", "UPDATE types SET spread = 'wide'", "UPDATE types SET name = X'FF00'",
    "UPDATE observations SET feature = X'010203'", "UPDATE observations SET feature = 7",
    "UPDATE meta SET value = '99' WHERE key = 'schema_version'",
    "UPDATE meta SET value = 'x' WHERE key = 'schema_version'",
    "DELETE FROM meta", "DROP TABLE observations", "CREATE TABLE invoices(id INTEGER)", "PRAGMA application_id = 1234",
    "UPDATE meta SET value = 'cap-v0' WHERE key = 'features'", "PRAGMA user_version = 7",
    "UPDATE types SET created_at = 5", "UPDATE types SET id = -id", "UPDATE types SET dim = 'x'",
]


def _library_seed(tmp: Path) -> bytes:
    from cellsight.recognize.library import Observation, TypeLibrary

    p = tmp / "seed_library.sqlite"
    rng = np.random.default_rng(3)
    with TypeLibrary(p) as lib:
        lib.check_features("cap-v2")
        lib.record_scan("s0", [Observation(r, c, rng.normal(size=8).astype(np.float32), None, group=r)
                               for r in range(2) for c in range(2)])
        ids = [t.id for t in lib.types()]
        lib.record_scan("s1", [Observation(0, c, rng.normal(size=8).astype(np.float32), ids[0]) for c in range(3)])
        lib.name(ids[0], "red")
    return p.read_bytes()


def _library_corpus(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    from cellsight.recognize.library import TypeLibrary, inspect_library

    seed = _library_seed(tmp)
    work = tmp / "library"
    p = work / "types.sqlite"

    def load() -> None:
        inspect_library(p)
        with TypeLibrary(p, create=False) as lib:
            for t in lib.types():
                lib.observations(t.id)

    for i in range(N["library"]):
        _write_all(work, {"types.sqlite": seed})
        r = rng.random()
        if r < 0.55:
            data, how = mutate_bytes(rng, seed)
            p.write_bytes(data)
        elif r < 0.9:
            how = LIBRARY_DAMAGE[i % len(LIBRARY_DAMAGE)]
            with sqlite3.connect(p) as conn:
                conn.execute(how)
            conn.close()
        else:
            p.unlink()
            with sqlite3.connect(p) as conn:
                conn.execute("CREATE TABLE types(id INTEGER, name TEXT, extra BLOB)")
                conn.execute("INSERT INTO types VALUES (1, 'x', X'00')")
            conn.close()
            how = "foreign"
        tally.record("library", how, work, load, ("types.sqlite",))


def _model_corpus(tmp: Path, tally: Tally, rng: np.random.Generator) -> None:
    from cellsight.cells.disassembly.parts import MODELS_DIR, load_parts_model
    from cellsight.models.runtime import OnnxModel

    src = MODELS_DIR / "parts_rgb"
    meta = (src / "masknet.json").read_bytes()
    small_onnx = (MODELS_DIR / "occupancy" / "occupancy_cnn.onnx").read_bytes()
    work = tmp / "model"
    for i in range(N["model"]):
        if i % 5 == 4:  # a corrupt model file on its own
            data, how = mutate_bytes(rng, small_onnx[: 1 << 16] if rng.random() < 0.5 else small_onnx)
            _write_all(work, {"model.onnx": data})
            tally.record("model", f"onnx/{how}", work, lambda: OnnxModel(work / "model.onnx"), ("model.onnx",))
            continue
        data, how = mutate_doc(rng, meta, "json")
        onnx = small_onnx[: int(rng.integers(0, 4096))] if rng.random() < 0.7 else b"\x08\x07garbage"
        _write_all(work, {"masknet.json": data, "masknet.onnx": onnx})
        tally.record("model", f"json/{how}", work, lambda: load_parts_model(work), ("model", "masknet"))


CORPORA = (_frame_corpus, _npz_corpus, _config_corpora, _calib_corpora, _journal_corpus, _photo_corpus,
           _library_corpus, _model_corpus)


def test_mutation_corpus(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """>= 5000 mutated inputs, 0 exceptions outside the CellsightError hierarchy, refusals one line, naming the
    input, and nothing on disk changed by a refusal."""
    tally = Tally(Counter(), [])
    rng = np.random.default_rng(SEED)
    t0 = time.perf_counter()
    times = {}
    for corpus in CORPORA:
        t1 = time.perf_counter()
        corpus(tmp_path, tally, rng)
        times[corpus.__name__.strip("_")] = round(time.perf_counter() - t1, 1)
    elapsed = time.perf_counter() - t0
    total = sum(tally.counts.values())
    kinds = sorted({k for k, _ in tally.counts})
    per_kind = " ".join(f"{k}={tally.counts[(k, 'ok')]}/{tally.counts[(k, 'refused')]}" for k in kinds)
    with capsys.disabled():
        print(f"\nfuzz corpus: {total} mutated inputs in {elapsed:.1f} s, ok/refused per kind: {per_kind}; "
              f"crashes {sum(v for (_, o), v in tally.counts.items() if o == 'crash')}, "
              f"contract failures {len(tally.failures)}; seconds {times}")
    shown = "\n".join(sorted(set(tally.failures))[:60])
    assert not tally.failures, f"{len(tally.failures)} contract failures:\n{shown}"
    assert total >= 5000


def _refused(call: Callable[[], Any]) -> bool:
    try:
        call()
    except CellsightError:
        return True
    return False


def test_cli_exit_codes_on_mutated_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A handful of mutated inputs the loaders refuse, through the real CLI in-process: exit 2 or 3 (never 1, the
    internal error), exactly one line on stderr, the input unchanged."""
    from cellsight.calib.points import read_pairs_csv
    from cellsight.cli.main import main
    from cellsight.recognize.library import inspect_library

    rng = np.random.default_rng(SEED + 1)
    seed_dir = save_frame(_seed_frame(tmp_path), tmp_path / "seed_frame")
    frame_seed = {f.name: f.read_bytes() for f in seed_dir.iterdir()}
    npz_seed = save_frame(_seed_frame(tmp_path), tmp_path / "seed.npz").read_bytes()
    lib_seed = _library_seed(tmp_path)
    pairs_seed = ("camera_x,camera_y,camera_z,robot_x,robot_y,robot_z\n" + "".join(
        f"{i * 0.1:.3f},{i * 0.05:.3f},0.8,{0.3 + i * 0.1:.3f},{i * 0.05:.3f},0.1\n" for i in range(5))).encode()
    cases = []
    for i in range(60):
        kind = ("frame", "npz", "pairs", "library")[i % 4]
        work = tmp_path / f"cli{i}"
        if kind == "frame":
            name = ("camera.json", "depth.png", "rgb.png")[int(rng.integers(3))]
            data = mutate_doc(rng, frame_seed[name], "json")[0] if name.endswith("json") else \
                mutate_bytes(rng, frame_seed[name])[0]
            _write_all(work, {**frame_seed, name: data})
            target, argv = work, ["info", str(work)]
        elif kind == "npz":
            _write_all(work, {"f.npz": mutate_bytes(rng, npz_seed)[0]})
            target, argv = work / "f.npz", ["info", str(work / "f.npz")]
        elif kind == "pairs":
            _write_all(work, {"pairs.csv": mutate_csv(rng, pairs_seed)[0]})
            target = work / "pairs.csv"
            argv = ["calibrate", "points", str(target), "--out", str(tmp_path / f"T{i}.json")]
        else:
            _write_all(work, {"types.sqlite": mutate_bytes(rng, lib_seed)[0]})
            target, argv = work / "types.sqlite", ["types", "check", "--library", str(work / "types.sqlite")]
        loader = {"frame": lambda t=target: load_frame(t), "npz": lambda t=target: load_frame(t),
                  "pairs": lambda t=target: read_pairs_csv(t), "library": lambda t=target: inspect_library(t)}[kind]
        if _refused(loader):
            cases.append((kind, work, argv))
    capsys.readouterr()
    assert len({k for k, _, _ in cases}) == 4 and len(cases) >= 20
    for kind, work, argv in cases:
        before = _snapshot(work)
        rc = main(argv)
        out, err = capsys.readouterr()
        assert rc in (2, 3), (kind, argv, rc, err)
        assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), (kind, err)
        assert _snapshot(work) == before, (kind, "input modified")
