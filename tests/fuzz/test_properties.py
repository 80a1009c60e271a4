"""Issue #28 item 6: property-based tests (hypothesis) of every loader and parser.

Each loader gets documents whose fields hold values of the wrong type, NaN / infinities, huge, negative and zero
numbers, wrong shapes and nesting. The contract: it returns a valid object or raises a ``CellsightError`` with a
one-line message naming the file. Runs are derandomized so CI is deterministic.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import CellsightError

EXAMPLES = 60
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# Numbers a file may hold: finite, NaN, infinities, beyond float range, at the edges of int64.
numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**70), 2**70),
    st.sampled_from([0, -1, 1, 2.7, -0.0, 1e308, -1e308, 1e-320, 10**400, 2**63, -(2**63) - 1, 65536, 16385]),
)
scalars = st.one_of(numbers, st.booleans(), st.none(), st.text(max_size=8))
# Any JSON-like value: scalars, lists (wrong shapes), objects.
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                       st.dictionaries(st.text(max_size=5), inner, max_size=4)),
                      max_leaves=12)
# A field that is usually a number (the common mistake) and sometimes anything at all.
fields = st.one_of(numbers, numbers, values)


def _vectors(n: int) -> st.SearchStrategy[Any]:
    """Mostly n numbers; sometimes another length or any value."""
    return st.one_of(st.lists(numbers, min_size=n, max_size=n), st.lists(numbers, max_size=n + 2), values)


def _matrix(n: int) -> st.SearchStrategy[Any]:
    return st.one_of(st.lists(_vectors(n), min_size=n, max_size=n), values)


def _dump(doc: Any, fmt: str) -> str:
    if fmt == "yaml":
        return yaml.safe_dump(doc, sort_keys=False)
    return json.dumps(doc)  # NaN / Infinity are written as json's extensions, which json.loads reads back


def check(call: Any, path: Path) -> Any:
    """The contract: a result, or a CellsightError whose message is one non-empty line naming ``path``."""
    try:
        return call()
    except CellsightError as e:
        msg = str(e)
        assert msg and "\n" not in msg and "\r" not in msg, repr(msg)
        assert path.name in msg or path.parent.name in msg, f"{msg!r} does not name {path}"
        return None


def _write(tmp: Path, name: str, doc: Any, fmt: str) -> Path:
    p = tmp / name
    p.write_text(_dump(doc, fmt))
    return p


@pytest.fixture
def tmp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("props")


# ------------------------------------------------------------------------------------------ camera and frames
camera_docs = st.fixed_dictionaries(
    {"width": fields, "height": fields, "fx": fields, "fy": fields, "cx": fields, "cy": fields},
    optional={"depth_scale": fields, "distortion": _vectors(5), "T_world_camera": _matrix(4)})


@SETTINGS
@given(doc=camera_docs)
def test_camera_from_dict(doc: dict[str, Any]) -> None:
    try:
        K = CameraIntrinsics.from_dict(doc, "cam.json")
    except CellsightError as e:
        assert "cam.json" in str(e) and "\n" not in str(e)
        return
    assert 0 < K.width <= 16384 and math.isfinite(K.fx) and K.fx > 0


@SETTINGS
@given(doc=camera_docs, meta=values)
def test_frame_folder(tmp: Path, doc: dict[str, Any], meta: Any) -> None:
    from cellsight.core.frame import load_frame

    d = tmp / "frame"
    d.mkdir(exist_ok=True)
    _write(d, "camera.json", doc, "json")
    _write(d, "meta.json", meta, "json")
    h, w = 6, 8
    import cv2

    cv2.imwrite(str(d / "depth.png"), np.full((h, w), 800, np.uint16))
    f = check(lambda: load_frame(d), d / "camera.json")
    if f is not None:
        assert f.depth_m.shape == (f.intrinsics.height, f.intrinsics.width) == (h, w)
        assert isinstance(f.meta, dict)


_dtypes = st.sampled_from(["uint8", "uint16", "float32", "float64", "int64", "bool", "complex64", "<U3"])
_shapes = st.lists(st.integers(0, 6), min_size=0, max_size=4).map(tuple)


@SETTINGS
@given(rgb=st.tuples(_dtypes, _shapes), depth=st.tuples(_dtypes, _shapes), cam=camera_docs,
       as_json=st.booleans(), name=st.sampled_from(["depth", "depth_m"]))
def test_npz(tmp: Path, rgb: tuple, depth: tuple, cam: dict[str, Any], as_json: bool, name: str) -> None:
    from cellsight.core.frame import load_frame

    arrays: dict[str, Any] = {"rgb": np.ones(rgb[1], rgb[0]), name: np.full(depth[1], 1, depth[0])}
    if as_json:
        arrays["camera"] = json.dumps(cam)
    else:
        for k, v in cam.items():
            try:
                arrays[k] = np.asarray(v)
            except (ValueError, OverflowError):  # ragged / beyond int64: not something np.savez can write
                pass
    p = tmp / "f.npz"
    try:
        np.savez(p, **arrays)
    except (ValueError, TypeError, OverflowError):  # object arrays numpy refuses to save without pickle
        return
    check(lambda: load_frame(p), p)


# --------------------------------------------------------------------------------------------- configuration
@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries(
    {"rows": fields, "cols": fields, "pitch_mm": _vectors(2), "slot_diameter_mm": fields, "top_height_mm": fields,
     "size_mm": _vectors(3)}, optional={"name": values, "base_height_mm": fields}), values))
def test_rack_yaml(tmp: Path, doc: Any) -> None:
    from cellsight.core.rack import RackModel

    p = _write(tmp, "rack.yaml", doc, "yaml")
    r = check(lambda: RackModel.from_yaml(p), p)
    assert r is None or 1 <= r.rows * r.cols <= 64 * 64


@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries(
    {"length_mm": st.one_of(fields, _vectors(2)), "diameter_mm": st.one_of(fields, _vectors(2))},
    optional={"name": values, "lobes": fields, "head_diameter_mm": fields,
              "tolerances": st.one_of(st.dictionaries(st.sampled_from(
                  ["radius_rel", "length_mm", "straightness_mm", "min_points", "max_tilt_deg", "bogus"]), fields),
                  values)}), values))
def test_product_yaml(tmp: Path, doc: Any) -> None:
    from cellsight.cells.depalletize.product import load_product

    p = _write(tmp, "product.yaml", doc, "yaml")
    check(lambda: load_product(p), p)


@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries(
    {"squares_x": fields, "squares_y": fields, "square_length_m": fields, "marker_length_m": fields},
    optional={"dictionary": st.one_of(st.sampled_from(["DICT_4X4_50", "DICT_5X5_100", "DICT_X"]), values)}),
    values))
def test_board_yaml(tmp: Path, doc: Any) -> None:
    from cellsight.calib.board import CharucoSpec

    p = _write(tmp, "board.yaml", doc, "yaml")
    check(lambda: CharucoSpec.from_yaml(p), p)


_grid = st.one_of(st.lists(st.lists(st.one_of(st.sampled_from([0, 1]), scalars), min_size=3, max_size=3),
                           min_size=2, max_size=2), values)


@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries({"occupancy": _grid}, optional={
    "format": st.one_of(st.just("cellsight-rack-state/1"), values), "rack": values, "types": _grid}), values),
    with_rack=st.booleans())
def test_state_json(tmp: Path, doc: Any, with_rack: bool) -> None:
    from cellsight.core.rack import RackModel
    from cellsight.hw.state import load_state

    rack = RackModel.from_dict({"name": "r", "rows": 2, "cols": 3, "pitch_mm": [20, 20], "slot_diameter_mm": 14,
                                "top_height_mm": 60, "size_mm": [70, 50, 65]})
    p = _write(tmp, "state.json", doc, "json")
    s = check(lambda: load_state(p, rack if with_rack else None), p)
    assert s is None or s.occupancy.dtype == bool and s.types.shape == s.occupancy.shape


_events = st.lists(st.one_of(st.fixed_dictionaries(
    {"event": st.sampled_from(["move", "picked", "placed"]), "step": fields},
    optional={"src": _vectors(2), "dst": _vectors(2)}), values), max_size=5)


@SETTINGS
@given(events=_events)
def test_journal(tmp: Path, events: list[Any]) -> None:
    from cellsight.hw.collect import Journal, replay
    from cellsight.hw.state import RackState

    initial = RackState(np.array([[1, 0, 1], [0, 1, 0]], bool), np.full((2, 3), None, object))
    p = tmp / "journal.jsonl"
    p.write_text("".join(json.dumps(e) + "\n" for e in events))
    before = p.read_bytes()
    check(lambda: replay(initial, Journal(p).read(), str(p)), p)
    assert p.read_bytes() == before  # reading never rewrites the journal


@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries({}, optional={
    "xarm": values, "rack_pose_mm_deg": _vectors(6), "capture_pose_mm_deg": _vectors(6),
    "grasp_above_top_mm": fields, "approach_above_top_mm": fields, "handeye": values}), values))
def test_cell_yaml(tmp: Path, doc: Any) -> None:
    from cellsight.core.rack import RackModel
    from cellsight.hw.cell import CellConfig

    rack = RackModel.standard()
    p = _write(tmp, "cell.yaml", doc, "yaml")

    def load() -> None:
        c = CellConfig.from_yaml(p)
        c.placement(rack)
        c.pose("capture_pose_mm_deg")

    check(load, p)


# ----------------------------------------------------------------------------------------------- calibration
_pose = st.one_of(_matrix(4), st.fixed_dictionaries({"xyz": _vectors(3), "quat_xyzw": _vectors(4)}), values)


@SETTINGS
@given(doc=st.one_of(st.lists(_pose, max_size=4), st.fixed_dictionaries({"poses": st.lists(_pose, max_size=4)}),
                     values))
def test_handeye_poses(tmp: Path, doc: Any) -> None:
    from cellsight.calib.handeye import load_poses

    p = _write(tmp, "poses.json", doc, "json")
    check(lambda: load_poses(p), p)


@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries({"T_robot_camera": _matrix(4)}, optional={
    "method": st.one_of(st.sampled_from(["pinv", "umeyama", "kabsch"]), values)}), values))
def test_handeye_T_json(tmp: Path, doc: Any) -> None:
    from cellsight.calib.points import load_handeye

    p = _write(tmp, "T.json", doc, "json")
    T = check(lambda: load_handeye(p), p)
    assert T is None or T.shape == (4, 4) and np.all(np.isfinite(T))


_cells = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.sampled_from(["", "nan", "1e999", "abc", " ", "0x1", "1,5"]), st.text(max_size=4))


@SETTINGS
@given(header=st.lists(st.sampled_from(["camera_x", "camera_y", "camera_z", "robot_x", "robot_y", "robot_z", "id",
                                        "x", "y", "z", "qx", "qy", "qz", "qw"]), min_size=1, max_size=8),
       rows=st.lists(st.lists(_cells, max_size=9), max_size=6), kind=st.sampled_from(["pairs", "poses"]))
def test_csv(tmp: Path, header: list[str], rows: list[list[str]], kind: str) -> None:
    import csv

    from cellsight.calib.handeye import load_poses
    from cellsight.calib.points import read_pairs_csv

    p = tmp / f"{kind}.csv"
    with p.open("w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    check(lambda: read_pairs_csv(p) if kind == "pairs" else load_poses(p), p)


# --------------------------------------------------------------------------------------------- other formats
@SETTINGS
@given(fmt=st.sampled_from(["ros", "ros1_msg", "ros2_msg", "open3d", "realsense"]), mutate=st.dictionaries(
    st.sampled_from(["width", "height", "image_width", "image_height", "K", "k", "D", "d", "fx", "ppx", "ppy",
                     "coeffs", "intrinsic_matrix", "camera_matrix", "distortion_coefficients"]), values, max_size=3))
def test_camera_info(tmp: Path, fmt: str, mutate: dict[str, Any]) -> None:
    from cellsight.io.camera_info import intrinsics_to_dict, load_intrinsics

    doc = {**intrinsics_to_dict(CameraIntrinsics(64, 48, 60.0, 61.0, 31.5, 23.5), fmt), **mutate}
    p = _write(tmp, "cam.yaml" if fmt == "ros" else "cam.json", doc, "yaml" if fmt == "ros" else "json")
    check(lambda: load_intrinsics(p), p)


@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries({k: fields for k in ("_width", "_height", "_fx", "_fy", "_cx", "_cy")}),
                     values),
       tf=st.lists(st.lists(_cells, max_size=4).map(" ".join), max_size=7))
def test_autolab(tmp: Path, doc: Any, tf: list[str]) -> None:
    from cellsight.io.autolab import load_intr, load_tf

    p = _write(tmp, "cam.intr", doc, "json")
    check(lambda: load_intr(p), p)
    q = tmp / "cam.tf"
    q.write_text("\n".join(["a", "b", *tf]))
    check(lambda: load_tf(q), q)


@SETTINGS
@given(doc=st.one_of(st.fixed_dictionaries({"config": st.dictionaries(st.sampled_from(
    ["input_size", "patch", "dim", "heads", "depth", "taps", "proto_stride", "class_names", "modalities",
     "dan_levels"]), values, max_size=3)}, optional={"decode": st.dictionaries(
         st.sampled_from(["conf", "iou_nms", "max_det", "pre_nms", "other"]), fields, max_size=2)}), values))
def test_model_json(tmp: Path, doc: Any) -> None:
    from cellsight.segment.masknet.infer import load_model_config

    d = tmp / "model"
    d.mkdir(exist_ok=True)
    p = _write(d, "masknet.json", doc, "json")
    check(lambda: load_model_config(d), p)
