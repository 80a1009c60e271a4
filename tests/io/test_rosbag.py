"""``io/rosbag.py``: bags written here with rosbags' own writers (ROS 2 MCAP / sqlite3, ROS 1) read back to exact
frames; every encoding, row padding, byte order, pairing, topic detection. The bag helpers are shared with
tests/cli/test_import_rosbag.py."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from cellsight.core.errors import InputError  # noqa: E402
from cellsight.io.rosbag import detect_topics, open_rgbd_bag, pair_stamps, read_rgbd_bag  # noqa: E402

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
H, W = 6, 8
K = (30.5, 31.25, 3.75, 2.5)  # fx, fy, cx, cy
D = (0.1, -0.2, 0.001, 0.002, 0.05)
T0 = 1_700_000_000 * 10**9 + 123_456_789  # ns
FRAME_NS = 33_000_000
RGB_T, INFO_T = "/camera/color/image_raw", "/camera/color/camera_info"
DEPTH_T = "/camera/aligned_depth_to_color/image_raw"

# --- bag writing (message specs are plain tuples so one list can be written as ROS 1 or ROS 2) -------------------


def img(topic: str, ns: int, pixels: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False) -> tuple:
    """A sensor_msgs/Image spec; ``pad`` bytes of 0xAB after each row (so step > width * bpp)."""
    px = pixels.astype(pixels.dtype.newbyteorder(">" if bigendian else "<"))
    h, w = px.shape[:2]
    rows = px.reshape(h, -1).view(np.uint8).reshape(h, -1)
    rows = np.hstack([rows, np.full((h, pad), 0xAB, np.uint8)])
    return ("image", topic, ns, {"height": h, "width": w, "encoding": encoding, "is_bigendian": int(bigendian),
                                 "step": rows.shape[1], "data": rows.ravel()})


def comp(topic: str, ns: int, fmt: str, data: bytes) -> tuple:
    return ("compressed", topic, ns, {"format": fmt, "data": np.frombuffer(data, np.uint8).copy()})


def info(topic: str, ns: int, w: int = W, h: int = H, k: tuple = K, d: tuple = D, model: str = "plumb_bob") -> tuple:
    fx, fy, cx, cy = k
    return ("info", topic, ns, {"width": w, "height": h, "model": model, "d": np.array(d, float),
                                "k": np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], float)})


def _build(store: Any, ros1: bool, spec: tuple) -> tuple[str, Any]:
    kind, _, ns, f = spec
    T, Hdr = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    stamp = T(sec=ns // 10**9, nanosec=ns % 10**9)
    header = Hdr(seq=0, stamp=stamp, frame_id="camera") if ros1 else Hdr(stamp=stamp, frame_id="camera")
    if kind == "image":
        return "sensor_msgs/msg/Image", store.types["sensor_msgs/msg/Image"](header=header, **f)
    if kind == "compressed":
        return "sensor_msgs/msg/CompressedImage", store.types["sensor_msgs/msg/CompressedImage"](header=header, **f)
    roi = store.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    mats = {"D": f["d"], "K": f["k"], "R": np.eye(3).ravel(), "P": np.zeros(12)}
    if not ros1:
        mats = {k.lower(): v for k, v in mats.items()}
    msg = store.types["sensor_msgs/msg/CameraInfo"](header=header, height=f["height"], width=f["width"],
                                                     distortion_model=f["model"], binning_x=0, binning_y=0, roi=roi,
                                                     **mats)
    return "sensor_msgs/msg/CameraInfo", msg


def write_bag(path: Path, specs: list[tuple], storage: str = "mcap") -> Path:
    """Write ``specs`` as a ROS 2 bag folder (storage 'mcap' / 'sqlite3') or a ROS 1 .bag ('ros1'); bag time =
    header stamp + 1 ms."""
    ros1 = storage == "ros1"
    store = ROS1 if ros1 else ROS2
    if ros1:
        writer: Any = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    conns: dict[str, Any] = {}
    with writer:
        for spec in specs:
            msgtype, msg = _build(store, ros1, spec)
            if spec[1] not in conns:
                conns[spec[1]] = writer.add_connection(spec[1], msgtype, typestore=store)
            data = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
            writer.write(conns[spec[1]], spec[2] + 1_000_000, data)
    return path


def scene(n: int = 3, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """``n`` random rgb (H, W, 3) uint8 and depth (H, W) uint16 mm images, some depth pixels 0."""
    rng = np.random.default_rng(seed)
    rgbs = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    depths = []
    for _ in range(n):
        d = rng.integers(300, 2000, (H, W)).astype(np.uint16)
        d[rng.random((H, W)) < 0.2] = 0
        depths.append(d)
    return rgbs, depths


def realsense_specs(n: int = 3, depth_offset_ns: int = 1_000_000, seed: int = 0) -> tuple[list[tuple], Any]:
    """A realsense-ros-style recording: rgb8 colour, 16UC1 aligned depth, CameraInfo with distortion."""
    rgbs, depths = scene(n, seed)
    specs = []
    for i in range(n):
        t = T0 + i * FRAME_NS
        specs += [img(RGB_T, t, rgbs[i], "rgb8"), img(DEPTH_T, t + depth_offset_ns, depths[i], "16UC1"),
                  info(INFO_T, t)]
    return specs, (rgbs, depths)


def expected_depth(mm: np.ndarray) -> np.ndarray:
    """What the frame format holds for mm depth: float32 metres as load_frame computes them, NaN for 0."""
    d = mm.astype(np.float32) * np.float32(0.001)
    d[mm == 0] = np.nan
    return d


# --- tests -----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_realsense_bag_exact(tmp_path, storage):
    specs, (rgbs, depths) = realsense_specs()
    bag = write_bag(tmp_path / ("rec.bag" if storage == "ros1" else "rec"), specs, storage)
    frames = list(read_rgbd_bag(bag))
    assert len(frames) == 3
    for i, (frame, meta) in enumerate(frames):
        Kf = frame.intrinsics
        assert (Kf.width, Kf.height, Kf.fx, Kf.fy, Kf.cx, Kf.cy) == (W, H, *K)
        assert Kf.distortion == D
        np.testing.assert_array_equal(frame.rgb, rgbs[i])
        assert frame.depth_m.dtype == np.float32
        np.testing.assert_array_equal(frame.depth_m, expected_depth(depths[i]))
        t = T0 + i * FRAME_NS
        assert meta["stamp"] == {"sec": t // 10**9, "nanosec": t % 10**9, "seconds": t / 1e9}
        assert meta["depth_stamp"]["nanosec"] == (t + 1_000_000) % 10**9
        assert meta["dt_ms"] == 1.0 and meta["index"] == i and frame.meta is meta
        assert meta["topics"] == {"rgb": RGB_T, "depth": DEPTH_T, "info": INFO_T}


@pytest.mark.parametrize("storage,suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_single_storage_file(tmp_path, storage, suffix):
    specs, (rgbs, _) = realsense_specs(2)
    bag = write_bag(tmp_path / "rec", specs, storage)
    (file,) = bag.glob(f"*{suffix}")
    frames = list(read_rgbd_bag(file))
    assert len(frames) == 2
    np.testing.assert_array_equal(frames[1][0].rgb, rgbs[1])


def one_frame(tmp_path: Path, colour: tuple, depth: tuple, **kw: Any) -> Any:
    write_bag(tmp_path / "b", [colour, depth, info(INFO_T, T0)])
    (frame, _), = list(read_rgbd_bag(tmp_path / "b", **kw))
    return frame


def test_bgr8_mono8_and_row_padding(tmp_path):
    rgbs, depths = scene(1)
    f = one_frame(tmp_path / "bgr", img(RGB_T, T0, rgbs[0][..., ::-1], "bgr8", pad=5),
                  img(DEPTH_T, T0, depths[0], "16UC1", pad=3))
    np.testing.assert_array_equal(f.rgb, rgbs[0])
    np.testing.assert_array_equal(f.depth_m, expected_depth(depths[0]))
    grey = rgbs[0][..., 1]
    f = one_frame(tmp_path / "mono", img(RGB_T, T0, grey, "mono8", pad=1), img(DEPTH_T, T0, depths[0], "16UC1"))
    np.testing.assert_array_equal(f.rgb, np.stack([grey] * 3, axis=2))


def test_big_endian_16uc1_and_32fc1(tmp_path):
    rgbs, depths = scene(1)
    f = one_frame(tmp_path / "be", img(RGB_T, T0, rgbs[0], "rgb8"),
                  img(DEPTH_T, T0, depths[0], "16UC1", bigendian=True))
    np.testing.assert_array_equal(f.depth_m, expected_depth(depths[0]))
    metres = np.full((H, W), 1.25, np.float32)
    metres[0, :5] = [np.nan, np.inf, 0.0, -1.0, 70.0]  # none of these is a measurement
    metres[1, 0] = 0.4321
    for be in (False, True):
        f = one_frame(tmp_path / f"f{be}", img(RGB_T, T0, rgbs[0], "rgb8"),
                      img(DEPTH_T, T0, metres, "32FC1", pad=4, bigendian=be))
        want = metres.copy()
        want[0, :5] = np.nan
        np.testing.assert_array_equal(f.depth_m, want)


def test_compressed_png_exact_and_jpeg_close(tmp_path):
    rgbs, depths = scene(1)
    png = cv2.imencode(".png", cv2.cvtColor(rgbs[0], cv2.COLOR_RGB2BGR))[1].tobytes()
    depth_png = cv2.imencode(".png", depths[0])[1].tobytes()
    f = one_frame(tmp_path / "png", comp(RGB_T, T0, "png", png), comp(DEPTH_T, T0, "16UC1; png compressed", depth_png))
    np.testing.assert_array_equal(f.rgb, rgbs[0])
    np.testing.assert_array_equal(f.depth_m, expected_depth(depths[0]))
    # compressedDepth: a 12-byte ConfigHeader before the PNG
    f = one_frame(tmp_path / "cd", comp(RGB_T, T0, "png", png),
                  comp(DEPTH_T, T0, "16UC1; compressedDepth png", bytes(12) + depth_png))
    np.testing.assert_array_equal(f.depth_m, expected_depth(depths[0]))
    yy, xx = np.mgrid[0:H, 0:W]
    smooth = np.stack([xx * 4 + 100, yy * 5 + 80, np.full_like(xx, 128)], axis=2).astype(np.uint8)
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    f = one_frame(tmp_path / "jpg", comp(RGB_T, T0, "rgb8; jpeg compressed bgr8", jpeg),
                  img(DEPTH_T, T0, depths[0], "16UC1"))
    err = np.abs(f.rgb.astype(int) - smooth)
    assert err.mean() < 3 and err.max() <= 8


def test_pair_stamps_nearest_once_in_order():
    ms = 1_000_000
    # colours 0 and 1 both reach depth 0: the nearer (colour 1) gets it, colour 0 stays unpaired
    assert pair_stamps([0, 8 * ms, 40 * ms], [10 * ms, 41 * ms], 20 * ms) == [(1, 0), (2, 1)]
    assert pair_stamps([30 * ms, 0], [1 * ms, 29 * ms], 5 * ms) == [(1, 0), (0, 1)]
    assert pair_stamps([0], [21 * ms], 20 * ms) == []
    assert pair_stamps([], [0], 20 * ms) == []


def test_pairing_offsets_every_and_skips(tmp_path):
    specs, _ = realsense_specs(3, depth_offset_ns=5_000_000)
    imp = open_rgbd_bag(write_bag(tmp_path / "a", specs))
    assert len(imp) == 3 and [p.dt_ms for p in imp.pairs] == [5.0] * 3
    specs, _ = realsense_specs(3, depth_offset_ns=17_000_000)  # 16 ms before the next colour frame: nearest wins
    imp = open_rgbd_bag(write_bag(tmp_path / "b", specs))
    assert len(imp) == 2 and imp.skipped == {"rgb": 1, "depth": 1, "every": 0}
    specs, _ = realsense_specs(5)
    imp = open_rgbd_bag(write_bag(tmp_path / "c", specs), every=2)
    assert [p.rgb_index for p in imp.pairs] == [0, 2, 4] and imp.skipped["every"] == 2
    assert [m["index"] for _, m in imp.frames()] == [0, 1, 2]


def test_info_topic_by_namespace_and_errors(tmp_path):
    specs, _ = realsense_specs(1)
    specs.append(info("/camera/depth/camera_info", T0, k=(10.0, 10.0, 4.0, 3.0)))
    bag = write_bag(tmp_path / "two_infos", specs)
    assert detect_topics(bag).info == INFO_T
    assert open_rgbd_bag(bag).intrinsics.fx == K[0]
    specs, _ = realsense_specs(1)
    specs.append(info("/other/camera_info", T0))
    specs = [(*s[:1], "/cam/info", *s[2:]) if s[1] == INFO_T else s for s in specs]
    with pytest.raises(InputError, match="several CameraInfo topics.*--info-topic"):
        detect_topics(write_bag(tmp_path / "ambiguous", specs))
    assert detect_topics(tmp_path / "ambiguous", info_topic="/other/camera_info").info == "/other/camera_info"


def test_camera_info_without_distortion_and_unsupported_model(tmp_path):
    rgbs, depths = scene(1)
    base = [img(RGB_T, T0, rgbs[0], "rgb8"), img(DEPTH_T, T0, depths[0], "16UC1")]
    write_bag(tmp_path / "a", [*base, info(INFO_T, T0, d=(0.0,) * 5)])
    assert open_rgbd_bag(tmp_path / "a").intrinsics.distortion is None
    write_bag(tmp_path / "b", [*base, info(INFO_T, T0, d=(0.1, 0.0, 0.0, 0.0), model="equidistant")])
    with pytest.raises(InputError, match="equidistant"):
        open_rgbd_bag(tmp_path / "b")
    uncalibrated = info(INFO_T, T0)
    uncalibrated[3]["k"] = np.zeros(9)
    write_bag(tmp_path / "c", [*base, uncalibrated])
    with pytest.raises(InputError, match="not calibrated"):
        open_rgbd_bag(tmp_path / "c")


def test_missing_extra_and_unknown_depth_encoding(tmp_path, monkeypatch):
    specs, _ = realsense_specs(1)
    bag = write_bag(tmp_path / "b", specs)
    rgbs, _ = scene(1)
    write_bag(tmp_path / "u", [img(RGB_T, T0, rgbs[0], "rgb8"), img(DEPTH_T, T0, rgbs[0][..., 0], "8UC1"),
                               info(INFO_T, T0)])
    with pytest.raises(InputError, match="unknown depth encoding '8UC1'"):
        open_rgbd_bag(tmp_path / "u", depth_topic=DEPTH_T)
    monkeypatch.setitem(__import__("sys").modules, "rosbags.highlevel", None)  # as if rosbags were not installed
    with pytest.raises(InputError, match=r"pip install 'cellsight\[ros\]'"):
        open_rgbd_bag(bag)
