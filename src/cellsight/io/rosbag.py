"""ROS bags -> RGB-D frames: ROS 2 (a folder with metadata.yaml, or one .mcap / .db3 file) and ROS 1 (.bag), read
with ``rosbags`` (pure Python, extra ``ros``; no ROS install).

A bag recorded from realsense-ros (``/camera/color/image_raw``, ``/camera/aligned_depth_to_color/image_raw``,
``/camera/color/camera_info``) becomes one RGBDFrame per colour/depth pair. Pairs are matched by header stamp within
``max_dt_ms``: nearest first, each message used at most once, returned in colour-stamp order. The intrinsics come
from the first CameraInfo message. Reading is two passes: the first reads stamps, sizes and the CameraInfo (every
input error is raised there, before a frame exists), the second decodes only the paired images.

>>> bag = open_rgbd_bag("run1")              # doctest: +SKIP
>>> for frame, meta in bag.frames(): ...     # doctest: +SKIP
"""

from __future__ import annotations

import bisect
import io
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.camera import MAX_IMAGE_SIDE, CameraIntrinsics
from cellsight.core.errors import CellsightError, InputError, UsageError
from cellsight.core.frame import DEFAULT_DEPTH_SCALE, MAX_PIXELS, RGBDFrame
from cellsight.io.camera_info import from_camera_info_msg

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = (IMAGE, COMPRESSED)
#: Raw colour encodings (lower case) -> channels per pixel.
COLOUR_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
#: Raw depth encodings (lower case) -> pixel dtype: 16UC1 (and mono16, the same layout) in mm, 32FC1 in metres.
DEPTH_ENCODINGS = {"16uc1": "u2", "mono16": "u2", "32fc1": "f4"}
#: depth.png units: 1 mm, 16UC1's own unit, so 16UC1 depth is written exactly.
DEPTH_SCALE = DEFAULT_DEPTH_SCALE
#: 32FC1 depths beyond what depth.png can hold at DEPTH_SCALE are no measurement (a far-away stereo outlier).
MAX_DEPTH_M = 65535 * DEPTH_SCALE
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
#: Candidate partners looked at on each side of a colour stamp (bounds the work when many stamps coincide).
PAIR_NEIGHBOURS = 4
INSTALL_HINT = "install the ros extra: pip install 'cellsight[ros]'"


@dataclass(frozen=True)
class BagTopics:
    """The colour image, depth image and CameraInfo topics an import reads."""

    rgb: str
    depth: str
    info: str


@dataclass(frozen=True)
class Pair:
    """A colour/depth pair: each message's index on its topic (bag order) and header stamp (ns)."""

    rgb_index: int
    depth_index: int
    rgb_ns: int
    depth_ns: int

    @property
    def dt_ms(self) -> float:
        """Depth stamp minus colour stamp, milliseconds."""
        return (self.depth_ns - self.rgb_ns) / 1e6


# --- opening the bag: every error of the library on a bad file becomes one InputError line -----------------------


def _bag_path(path: str | Path) -> Path:
    p = Path(path)
    what = "a ROS 2 bag folder with metadata.yaml, or a .mcap, .db3 or .bag file"
    if not p.exists():
        raise InputError(f"{p}: no such bag ({what})")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise InputError(f"{p}: not a ROS 2 bag folder (no metadata.yaml); expected {what}")
    if p.is_file() and p.suffix not in BAG_SUFFIXES:
        raise InputError(f"{p}: not a bag; expected {what}")
    return p


@contextmanager
def _bag_errors(path: Path) -> Iterator[None]:
    """A corrupt or truncated bag makes ``rosbags`` (and the sqlite3 / mcap / struct code below it) raise almost any
    exception class; around calls into it only, each becomes InputError "<bag>: not a readable bag (...)"."""
    try:
        yield
    except CellsightError:
        raise
    except Exception as e:
        detail = " ".join(str(e).split())[:200]
        why = f"{e.__class__.__name__}: {detail}" if detail else e.__class__.__name__
        raise InputError(f"{path}: not a readable bag ({why})") from None


@contextmanager
def _open_bag(path: Path) -> Iterator[Any]:
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError(f"reading ROS bags needs the rosbags package; {INSTALL_HINT}") from None
    # Bags normally embed their message definitions; the typestore is for those that do not.
    store = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    with _bag_errors(path):
        reader = AnyReader([path], default_typestore=store)
        reader.open()
    try:
        yield reader
    finally:
        with suppress(Exception):
            reader.close()


def _messages(reader: Any, connections: list[Any], path: Path) -> Iterator[tuple[Any, int]]:
    """(connection, raw bytes) in bag order; errors of the reader as ``_bag_errors``."""
    it = reader.messages(connections=connections)
    try:
        while True:
            with _bag_errors(path):
                try:
                    con, _, raw = next(it)
                except StopIteration:
                    return
            yield con, raw
    finally:
        it.close()


def _deserialize(reader: Any, con: Any, raw: Any, path: Path) -> Any:
    with _bag_errors(path):
        return reader.deserialize(raw, con.msgtype)


def _first(reader: Any, connections: list[Any], path: Path) -> Any | None:
    """The first message on ``connections``, deserialized, or None when there is none."""
    gen = _messages(reader, connections, path)
    try:
        item = next(gen, None)
    finally:
        gen.close()
    return None if item is None else _deserialize(reader, item[0], item[1], path)


# --- topics ----------------------------------------------------------------------------------------------------------


def image_kind(msg: Any, msgtype: str) -> str | None:
    """'rgb', 'depth' or None (an encoding we do not read) for an Image / CompressedImage message."""
    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        return "depth" if any(s in fmt for s in ("16uc1", "32fc1", "mono16", "compresseddepth")) else "rgb"
    enc = str(msg.encoding).strip().lower()
    return "rgb" if enc in COLOUR_ENCODINGS else "depth" if enc in DEPTH_ENCODINGS else None


def _label(msg: Any, msgtype: str) -> str:
    return f"CompressedImage {msg.format}" if msgtype == COMPRESSED else str(msg.encoding)


def _candidates(reader: Any, path: Path) -> tuple[dict[str, list[str]], dict[str, str]]:
    """Topics of each kind ('rgb', 'depth', 'info'), sorted, and a label (encoding) per image topic."""
    cands: dict[str, list[str]] = {"rgb": [], "depth": [], "info": []}
    labels: dict[str, str] = {}
    for name, info in sorted(reader.topics.items()):
        if info.msgtype == CAMERA_INFO:
            cands["info"].append(name)
        elif info.msgtype in IMAGE_TYPES:
            msg = _first(reader, info.connections, path)
            if msg is None:
                continue
            labels[name] = _label(msg, info.msgtype)
            kind = image_kind(msg, info.msgtype)
            if kind is not None:
                cands[kind].append(name)
    return cands, labels


def _given(reader: Any, topic: str, option: str, types: tuple[str, ...], path: Path) -> str:
    info = reader.topics.get(topic)
    if info is None:
        raise InputError(f"{path}: {option} {topic} is not in the bag (topics: {', '.join(sorted(reader.topics))})")
    if info.msgtype not in types:
        raise InputError(f"{path}: {option} {topic} is {info.msgtype}, expected {' or '.join(types)}")
    return topic


def _pick(kind: str, cands: list[str], labels: dict[str, str], path: Path) -> str:
    option, what = {"rgb": ("--rgb-topic", "colour image"), "depth": ("--depth-topic", "depth image")}[kind]
    if len(cands) > 1:
        raise InputError(f"{path}: several {what} topics ({', '.join(cands)}); pass {option}")
    if not cands:
        found = ", ".join(f"{t} ({e})" for t, e in labels.items()) or "none"
        accepted = "rgb8/bgr8/mono8 or JPEG/PNG" if kind == "rgb" else "16UC1/32FC1 or 16-bit PNG"
        raise InputError(f"{path}: no usable {what} topic (Image {accepted}); image topics with messages: {found}")
    return cands[0]


def _pick_info(cands: list[str], rgb_topic: str, path: Path) -> str:
    if not cands:
        raise InputError(f"{path}: no CameraInfo topic; record the colour camera's camera_info "
                         "(e.g. /camera/color/camera_info) with the images")
    if len(cands) == 1:
        return cands[0]
    namespace = rgb_topic.rsplit("/", 1)[0]
    same = [t for t in cands if t.rsplit("/", 1)[0] == namespace]
    if len(same) == 1:  # realsense-ros: /camera/color/image_raw beside /camera/color/camera_info
        return same[0]
    raise InputError(f"{path}: several CameraInfo topics ({', '.join(cands)}); pass --info-topic")


def _choose_topics(reader: Any, path: Path, rgb: str | None, depth: str | None, info: str | None) -> BagTopics:
    cands, labels = _candidates(reader, path)
    rgb = _given(reader, rgb, "--rgb-topic", IMAGE_TYPES, path) if rgb else _pick("rgb", cands["rgb"], labels, path)
    depth = (_given(reader, depth, "--depth-topic", IMAGE_TYPES, path) if depth
             else _pick("depth", cands["depth"], labels, path))
    if rgb == depth:
        raise UsageError(f"{rgb} is both the colour and the depth topic; pass --rgb-topic and --depth-topic")
    info = _given(reader, info, "--info-topic", (CAMERA_INFO,), path) if info else _pick_info(cands["info"], rgb, path)
    return BagTopics(rgb, depth, info)


def detect_topics(path: str | Path, rgb_topic: str | None = None, depth_topic: str | None = None,
                  info_topic: str | None = None) -> BagTopics:
    """The topics an import of ``path`` reads: those given, the others detected (see the module docstring)."""
    p = _bag_path(path)
    with _open_bag(p) as reader:
        return _choose_topics(reader, p, rgb_topic, depth_topic, info_topic)


# --- pairing ---------------------------------------------------------------------------------------------------------


def pair_stamps(a_ns: list[int], b_ns: list[int], max_dt_ns: int) -> list[tuple[int, int]]:
    """Index pairs (i, j) with |a[i] - b[j]| <= max_dt_ns: nearest first (ties: earlier a), each index used at most
    once, returned in the order of a's stamps."""
    order = sorted(range(len(b_ns)), key=lambda j: (b_ns[j], j))
    sb = [b_ns[j] for j in order]
    cands = []
    for i, t in enumerate(a_ns):
        pos = bisect.bisect_left(sb, t)
        lo = max(bisect.bisect_left(sb, t - max_dt_ns), pos - PAIR_NEIGHBOURS)
        hi = min(bisect.bisect_right(sb, t + max_dt_ns), pos + PAIR_NEIGHBOURS)
        cands += [(abs(sb[k] - t), t, i, order[k]) for k in range(lo, hi)]
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _, _, i, j in sorted(cands):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs, key=lambda p: (a_ns[p[0]], p[0]))


def _nearest_ms(a_ns: list[int], b_ns: list[int]) -> float:
    sb = sorted(b_ns)
    best = min((abs(sb[k] - t) for t in a_ns for k in (bisect.bisect_left(sb, t) - 1, bisect.bisect_left(sb, t))
                if 0 <= k < len(sb)), default=0)
    return best / 1e6


# --- decoding --------------------------------------------------------------------------------------------------------


def _check_size(h: int, w: int, topic: str) -> None:
    if not (0 < h <= MAX_IMAGE_SIDE and 0 < w <= MAX_IMAGE_SIDE) or h * w > MAX_PIXELS:
        raise InputError(f"{topic}: image size {w}x{h} is outside the limits (1-{MAX_IMAGE_SIDE} px a side, "
                         f"{MAX_PIXELS} px)")


def _encoding(msg: Any, kind: str, topic: str) -> str:
    """A raw Image's encoding, lower case; InputError when it is not one we read as ``kind`` ('rgb' / 'depth')."""
    enc = str(msg.encoding).strip().lower()
    if enc not in (COLOUR_ENCODINGS if kind == "rgb" else DEPTH_ENCODINGS):
        what, ok = ("colour", "rgb8, bgr8, mono8") if kind == "rgb" else ("depth", "16UC1, 32FC1")
        raise InputError(f"{topic}: unknown {what} encoding {msg.encoding!r} (supported: {ok})")
    return enc


def _raw_pixels(msg: Any, topic: str, channels: int, base: str) -> np.ndarray:
    """(H, W, channels) native-endian pixels of a raw Image, honouring ``step`` (row padding) and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    _check_size(h, w, topic)
    dtype = np.dtype(base).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * channels * dtype.itemsize
    if step < row:
        raise InputError(f"{topic}: step {step} is shorter than a row of {w} {msg.encoding} pixels ({row} bytes)")
    data = np.asarray(msg.data, dtype=np.uint8).ravel()
    if data.size < step * (h - 1) + row:  # the last row's padding may be left out
        raise InputError(f"{topic}: {data.size} bytes of pixel data, expected {step * h} ({w}x{h}, step {step})")
    if data.size < step * h:
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = np.ascontiguousarray(data[: step * h].reshape(h, step)[:, :row])
    return rows.view(dtype).reshape(h, w, channels).astype(np.dtype(base))


def _decode_compressed(msg: Any, topic: str, depth: bool) -> np.ndarray:
    """A CompressedImage's pixels as OpenCV decodes them (header size checked first, with Pillow)."""
    from PIL import Image, UnidentifiedImageError

    data = np.asarray(msg.data, dtype=np.uint8).ravel()
    fmt = str(msg.format)
    if depth and "compresseddepth" in fmt.lower():
        if "32fc1" in fmt.lower():
            raise InputError(f"{topic}: unknown encoding {fmt!r} (compressedDepth 32FC1); record 16UC1 depth")
        start = data[:64].tobytes().find(b"\x89PNG")  # after compressedDepth's 12-byte ConfigHeader
        data = data[max(start, 0):]
    try:
        with Image.open(io.BytesIO(data.tobytes())) as im:
            w, h = im.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise InputError(f"{topic}: CompressedImage ({fmt}) is not a readable image ({e.__class__.__name__})") from None
    _check_size(h, w, topic)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{topic}: CompressedImage ({fmt}) could not be decoded (corrupt or truncated)")
    return img


def decode_colour(msg: Any, msgtype: str, topic: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image (rgb8, bgr8, mono8) or a CompressedImage (JPEG, PNG)."""
    if msgtype == COMPRESSED:
        img = _decode_compressed(msg, topic, depth=False)
        if img.dtype != np.uint8:
            raise InputError(f"{topic}: CompressedImage ({msg.format}) is {img.dtype}; expected 8-bit colour")
        if img.ndim == 2:
            return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    enc = _encoding(msg, "rgb", topic)
    img = _raw_pixels(msg, topic, COLOUR_ENCODINGS[enc], "u1")
    if enc == "bgr8":
        img = img[..., ::-1]
    elif enc == "mono8":
        img = np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


def _mm_to_m(raw: np.ndarray) -> np.ndarray:
    d = raw.astype(np.float32) * np.float32(DEPTH_SCALE)  # as load_frame reads depth.png: written back exactly
    d[raw == 0] = np.nan
    return d


def decode_depth(msg: Any, msgtype: str, topic: str) -> np.ndarray:
    """(H, W) float32 metres, NaN = no measurement, of an Image (16UC1 / mono16 in mm, 32FC1 in metres: NaN, inf
    and 0 are no measurement) or a 16-bit PNG CompressedImage (mm; compressedDepth PNG too)."""
    if msgtype == COMPRESSED:
        img = _decode_compressed(msg, topic, depth=True)
        if img.ndim != 2 or img.dtype != np.uint16:
            raise InputError(f"{topic}: CompressedImage ({msg.format}) is not a 16-bit single-channel depth PNG")
        return _mm_to_m(img)
    enc = _encoding(msg, "depth", topic)
    px = _raw_pixels(msg, topic, 1, DEPTH_ENCODINGS[enc])[..., 0]
    if px.dtype == np.uint16:
        return _mm_to_m(px)
    d = px.astype(np.float32)
    with np.errstate(invalid="ignore"):
        d[~(np.isfinite(d) & (d > 0) & (d <= MAX_DEPTH_M))] = np.nan
    return d


# --- the import ------------------------------------------------------------------------------------------------------


def _stamp_ns(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def stamp_dict(ns: int) -> dict[str, Any]:
    """A stamp in ns as ROS writes it (sec, nanosec) plus float seconds."""
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000, "seconds": ns / 1e9}


@dataclass
class _Scan:
    """What the first pass read: per image topic the header stamps (ns) and sizes ((h, w), None when compressed)."""

    stamps: dict[str, list[int]]
    sizes: dict[str, list[tuple[int, int] | None]]
    info: Any | None


def _scan(reader: Any, path: Path, topics: BagTopics) -> _Scan:
    conns = [c for c in reader.connections if c.topic in (topics.rgb, topics.depth, topics.info)]
    scan = _Scan({topics.rgb: [], topics.depth: []}, {topics.rgb: [], topics.depth: []}, None)
    for con, raw in _messages(reader, conns, path):
        if con.topic == topics.info:
            if scan.info is None:
                scan.info = _deserialize(reader, con, raw, path)
            continue
        msg = _deserialize(reader, con, raw, path)
        kind = "rgb" if con.topic == topics.rgb else "depth"
        if con.msgtype == IMAGE:
            _encoding(msg, kind, con.topic)
        scan.stamps[con.topic].append(_stamp_ns(msg))
        scan.sizes[con.topic].append((int(msg.height), int(msg.width)) if con.msgtype == IMAGE else None)
    return scan


def _intrinsics(info: Any, topic: str) -> tuple[CameraIntrinsics, str]:
    """CameraInfo message (ROS 2 k/d or ROS 1 K/D field names) -> intrinsics and its distortion model."""
    k = info.k if hasattr(info, "k") else info.K
    d = info.d if hasattr(info, "d") else info.D
    model = str(info.distortion_model)
    return from_camera_info_msg(int(info.width), int(info.height), k, d, model, f"CameraInfo {topic}"), model


def check_sizes(rgb: tuple[int, int] | None, depth: tuple[int, int] | None, K: CameraIntrinsics,
                topics: BagTopics) -> None:
    """InputError unless the colour, depth and CameraInfo sizes ((h, w); None = not known yet) agree."""
    if rgb and depth and rgb != depth:
        raise InputError(f"colour {topics.rgb} is {rgb[1]}x{rgb[0]} but depth {topics.depth} is "
                         f"{depth[1]}x{depth[0]}; record the depth aligned to colour "
                         "(realsense-ros: /camera/aligned_depth_to_color/image_raw)")
    for topic, size in ((topics.rgb, rgb), (topics.depth, depth)):
        if size and size != K.shape:
            raise InputError(f"CameraInfo {topics.info} is {K.width}x{K.height} but {topic} is {size[1]}x{size[0]}; "
                             "pass the --info-topic of the camera these images come from")


@dataclass
class RosbagImport:
    """A bag's colour/depth pairs, found and checked; ``frames()`` decodes them.

    ``pairs`` are the kept pairs in time order (after ``every``); ``skipped`` counts colour / depth messages without
    a partner within ``max_dt_ms`` ('rgb', 'depth') and pairs left out by ``every`` ('every').
    """

    path: Path
    topics: BagTopics
    intrinsics: CameraIntrinsics
    distortion_model: str
    pairs: list[Pair]
    skipped: dict[str, int]

    def __len__(self) -> int:
        return len(self.pairs)

    def meta(self, n: int) -> dict[str, Any]:
        """meta.json of pair ``n``: stamps (the frame's is the colour one), dt, bag and topics."""
        p = self.pairs[n]
        return {
            "source": "rosbag", "bag": str(self.path.absolute()), "index": n,
            "stamp": stamp_dict(p.rgb_ns), "rgb_stamp": stamp_dict(p.rgb_ns), "depth_stamp": stamp_dict(p.depth_ns),
            "dt_ms": p.dt_ms, "topics": {"rgb": self.topics.rgb, "depth": self.topics.depth, "info": self.topics.info},
            "distortion_model": self.distortion_model,
        }

    def _frame(self, n: int, images: dict[str, np.ndarray]) -> tuple[RGBDFrame, dict[str, Any]]:
        rgb, depth = images["rgb"], images["depth"]
        check_sizes(rgb.shape[:2], depth.shape, self.intrinsics, self.topics)
        meta = self.meta(n)
        return RGBDFrame(self.intrinsics, rgb, depth, None, meta, DEPTH_SCALE), meta

    def frames(self) -> Iterator[tuple[RGBDFrame, dict[str, Any]]]:
        """(frame, meta) per pair, in time order; the frame's ``meta`` is the same dict."""
        want: dict[tuple[str, int], tuple[int, int]] = {}  # (kind, index on its topic) -> (pair, header stamp)
        for n, p in enumerate(self.pairs):
            want[("rgb", p.rgb_index)] = (n, p.rgb_ns)
            want[("depth", p.depth_index)] = (n, p.depth_ns)
        kinds = {self.topics.rgb: "rgb", self.topics.depth: "depth"}
        decoders: dict[str, Callable[[Any, str, str], np.ndarray]] = {"rgb": decode_colour, "depth": decode_depth}
        seen = {"rgb": 0, "depth": 0}
        done: dict[int, dict[str, np.ndarray]] = {}
        n_next = 0
        with _open_bag(self.path) as reader:
            conns = [c for c in reader.connections if c.topic in kinds]
            for con, raw in _messages(reader, conns, self.path):
                kind = kinds[con.topic]
                key = (kind, seen[kind])
                seen[kind] += 1
                if key not in want:
                    continue
                msg = _deserialize(reader, con, raw, self.path)
                n, ns = want[key]
                if _stamp_ns(msg) != ns:
                    raise InputError(f"{self.path}: the bag changed while it was read")
                done.setdefault(n, {})[kind] = decoders[kind](msg, con.msgtype, con.topic)
                while len(done.get(n_next, ())) == 2:  # both images of the next pair: in time order
                    yield self._frame(n_next, done.pop(n_next))
                    n_next += 1
        if n_next != len(self.pairs):
            raise InputError(f"{self.path}: the bag changed while it was read")


def open_rgbd_bag(path: str | Path, rgb_topic: str | None = None, depth_topic: str | None = None,
                  info_topic: str | None = None, every: int = 1, max_dt_ms: float = 20.0) -> RosbagImport:
    """Find the topics, read stamps, sizes and the CameraInfo, pair colour with depth and check it all (InputError
    with one line for each problem); nothing is decoded yet. ``every`` keeps every N-th pair."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise UsageError(f"every must be a positive integer, got {every!r}")
    if not (np.isfinite(max_dt_ms) and max_dt_ms >= 0):
        raise UsageError(f"max_dt_ms must be a non-negative number, got {max_dt_ms!r}")
    p = _bag_path(path)
    with _open_bag(p) as reader:
        topics = _choose_topics(reader, p, rgb_topic, depth_topic, info_topic)
        scan = _scan(reader, p, topics)
    if scan.info is None:
        raise InputError(f"{p}: no CameraInfo message on {topics.info}")
    K, model = _intrinsics(scan.info, topics.info)
    a, b = scan.stamps[topics.rgb], scan.stamps[topics.depth]
    for topic, s in ((topics.rgb, a), (topics.depth, b)):
        if not s:
            raise InputError(f"{p}: no messages on {topic}")
    idx = pair_stamps(a, b, round(max_dt_ms * 1e6))
    if not idx:
        raise InputError(f"{p}: no colour/depth pair within {max_dt_ms:g} ms ({len(a)} colour, {len(b)} depth "
                         f"messages; the nearest are {_nearest_ms(a, b):.3g} ms apart); raise --max-dt-ms")
    kept = idx[::every]
    for i, j in kept:
        check_sizes(scan.sizes[topics.rgb][i], scan.sizes[topics.depth][j], K, topics)
    pairs = [Pair(i, j, a[i], b[j]) for i, j in kept]
    skipped = {"rgb": len(a) - len(idx), "depth": len(b) - len(idx), "every": len(idx) - len(kept)}
    return RosbagImport(p, topics, K, model, pairs, skipped)


def read_rgbd_bag(path: str | Path, rgb_topic: str | None = None, depth_topic: str | None = None,
                  info_topic: str | None = None, every: int = 1,
                  max_dt_ms: float = 20.0) -> Iterator[tuple[RGBDFrame, dict[str, Any]]]:
    """(RGBDFrame, meta) per colour/depth pair of a bag, in time order: ``open_rgbd_bag(...).frames()``. Every input
    check runs before the first frame is returned."""
    return open_rgbd_bag(path, rgb_topic, depth_topic, info_topic, every, max_dt_ms).frames()
