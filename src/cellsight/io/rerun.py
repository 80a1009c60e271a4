"""Rerun recordings (``--rerun FILE.rrd``): a frame and the result documents the CLI writes, logged under stable
entity paths (docs/rerun.md), for ``rerun FILE.rrd``.

World frame: the frame's ``T_world_camera`` when it has one (the simulated cells: z up), else the camera frame
itself (OpenCV: x right, y down, z forward). 3-D results are logged in world coordinates, image results under the
camera's Pinhole (pixels). The loops log over the ``step`` timeline (and the simulated robot time, ``robot_time``).

``rerun`` (extra ``viz``) is imported inside functions only. Each recording is its own ``RecordingStream`` (never the
global one) saved to a temporary file beside the target and renamed over it when complete, so a failed command leaves
no half recording.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import InputError, UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import transform_points
from cellsight.core.rack import RackModel
from cellsight.core.rle import decode_mask

#: The entity paths, one per kind of thing logged (docs/rerun.md describes each).
CAMERA = "world/camera"  # Transform3D (T_world_camera) + Pinhole; children rgb, depth, masks, gap_masks, screws
TOP_CAMERA = "world/top"  # the HDD scene's top view (disassembly analyze), same children
POINTS = "world/points"
RACK = "world/rack"  # Transform3D T_world_rack; children plate (Boxes3D), slots (Points3D)
CAPS = "world/caps"
GAPS = "world/gaps"
SCREWS = "world/screws"  # 3-D screw centres (predicates); the image boxes are CAMERA/screws
PARTS = "world/parts"
GRASPS = "world/grasps"  # Points3D with pick-order labels; children axes, approach (Arrows3D)
ROBOT = "world/robot"  # Transform3D T_world_robot (identity: the tube-rack scan); children tcp, path
RESULT = "result"  # TextDocument: the result document (masks left out)
EVENTS = "events"  # TextLog: one line per view / pick of a loop
STEP = "step"  # sequence timeline of the loops
ROBOT_TIME = "robot_time"  # duration timeline: simulated robot motion / cycle time so far

#: Cap on the back-projected points logged per frame (every k-th valid pixel beyond it).
MAX_POINTS = 250_000
GREEN, GREY, BLUE, ORANGE, RED = (60, 180, 75), (150, 150, 150), (0, 130, 200), (245, 130, 48), (230, 25, 75)
MISSING = "install the viz extra: pip install 'cellsight[viz]'"


def _rr() -> Any:
    try:
        import rerun as rr
    except ImportError:
        raise UsageError(MISSING) from None
    return rr


def require_rerun(path: Path | None, spawn: bool = False) -> None:
    """UsageError (exit 2) before any work when a recording is asked for and rerun is not installed."""
    if path is not None or spawn:
        _rr()


def viewer_problem() -> str | None:
    """Why no viewer can be started here (no display, no ``rerun`` binary), or None."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display"
    if _viewer() is None:
        return "no rerun viewer binary on PATH"
    return None


def _viewer() -> str | None:
    beside = Path(sys.executable).with_name("rerun")
    return shutil.which("rerun") or (str(beside) if beside.is_file() else None)


def _spawn(path: Path, note: Callable[[str], None]) -> None:
    why = viewer_problem()
    if why is not None:
        note(f"note: --rerun-spawn: {why}; open the recording with `rerun {path}`")
        return
    subprocess.Popen([str(_viewer()), str(path)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


class Recorder:
    """One recording stream plus the step / robot-time state of a loop; the ``log_*`` functions write into it.

    Until ``next_step`` is first called everything is logged static (a one-frame command); after it, on the
    ``step`` and ``robot_time`` timelines."""

    def __init__(self, stream: Any) -> None:
        self.rr = _rr()
        self.stream = stream
        self.step = -1
        self.robot_time_s = 0.0
        self.tcp_path: list[list[float]] = []
        self.world_axes = False

    @property
    def static(self) -> bool:
        return self.step < 0

    def log(self, entity: str, *archetypes: Any) -> None:
        self.stream.log(entity, *archetypes, static=self.static)

    def next_step(self, robot_time_s: float | None = None) -> int:
        """Advance the ``step`` timeline (and ``robot_time`` to ``robot_time_s`` seconds when given)."""
        self.step += 1
        if robot_time_s is not None:
            self.robot_time_s = float(robot_time_s)
        self.stream.set_time(STEP, sequence=self.step)
        self.stream.set_time(ROBOT_TIME, duration=self.robot_time_s)
        return self.step


@contextmanager
def recording(path: Path | None, spawn: bool = False, note: Callable[[str], None] = _stderr
              ) -> Iterator[Recorder | None]:
    """A Recorder saving to ``path`` (``None`` and no ``spawn``: yields None, nothing happens). Written to a temp file
    in the same folder, renamed over ``path`` only when the block completes; ``spawn``: then opened in a viewer when
    one can be started (else a one-line ``note``; without ``path`` the recording goes to the temp folder)."""
    if path is None and not spawn:
        yield None
        return
    rr = _rr()
    target = Path(path) if path is not None else Path(tempfile.gettempdir()) / f"cellsight-{uuid.uuid4().hex[:8]}.rrd"
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    stream = rr.RecordingStream("cellsight", recording_id=uuid.uuid4())
    try:
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            stream.save(tmp)
        except (OSError, RuntimeError) as e:  # rerun reports a file it cannot create as a RuntimeError
            raise InputError(f"{target}: cannot write the recording ({getattr(e, 'strerror', None) or e})") from None
        yield Recorder(stream)
        stream.flush()
        stream.disconnect()
        if not tmp.is_file():
            raise InputError(f"{target}: cannot write the recording")
        try:
            os.replace(tmp, target)
        except OSError as e:
            raise InputError(f"{target}: cannot write ({e.strerror or e.__class__.__name__})") from None
    finally:
        stream.disconnect()
        tmp.unlink(missing_ok=True)
    if spawn:
        if path is None:
            note(f"note: recording written to {target}")
        _spawn(target, note)


def write_recording(path: Path | None, spawn: bool, log: Callable[..., None], *args: Any) -> None:
    """``log(recorder, *args)`` into a new recording at ``path`` (nothing when neither ``path`` nor ``spawn``)."""
    with recording(path, spawn) as rec:
        if rec is not None:
            log(rec, *args)


# ------------------------------------------------------------------------------------------------------- frames


def _T(frame: RGBDFrame | None) -> np.ndarray:
    return frame.T_world_camera if frame is not None and frame.T_world_camera is not None else np.eye(4)


def _transform(rec: Recorder, entity: str, T: np.ndarray) -> None:
    rec.log(entity, rec.rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))


def _world(rec: Recorder, frame: RGBDFrame | None) -> None:
    """The world's axes, once per recording: z up for a posed frame, else the camera's (OpenCV)."""
    if not rec.world_axes:
        rec.world_axes = True
        posed = frame is not None and frame.T_world_camera is not None
        vc = rec.rr.ViewCoordinates.RIGHT_HAND_Z_UP if posed else rec.rr.ViewCoordinates.RDF
        rec.stream.log("world", vc, static=True)


def log_camera(rec: Recorder, K: Any, T_world_camera: np.ndarray, entity: str = CAMERA) -> None:
    """Transform3D + Pinhole (``K``: CameraIntrinsics; distortion is not shown) at ``entity``."""
    rr = rec.rr
    _transform(rec, entity, T_world_camera)
    rec.log(entity, rr.Pinhole(image_from_camera=K.matrix, resolution=[K.width, K.height],
                               camera_xyz=rr.ViewCoordinates.RDF))


def log_frame(rec: Recorder, frame: RGBDFrame, entity: str = CAMERA, points: bool = True,
              compress: bool = False) -> None:
    """Camera (pose + Pinhole), ``entity``/rgb, ``entity``/depth (metres; no measurement = 0) and, with ``points``,
    the back-projected cloud in world coordinates at ``world/points`` (coloured by rgb, at most ``MAX_POINTS``)."""
    rr = rec.rr
    _world(rec, frame)
    log_camera(rec, frame.intrinsics, _T(frame), entity)
    if frame.rgb is not None:
        img = rr.Image(frame.rgb)
        rec.log(f"{entity}/rgb", img.compress(jpeg_quality=90) if compress else img)
    if frame.depth_m is None:
        return
    rec.log(f"{entity}/depth", rr.DepthImage(np.nan_to_num(frame.depth_m, nan=0.0).astype(np.float32), meter=1.0))
    if points:
        valid = frame.valid_depth()
        pts = frame.xyz()[valid]
        cols = frame.rgb[valid] if frame.rgb is not None else None
        k = max(1, -(-len(pts) // MAX_POINTS))
        rec.log(POINTS, rr.Points3D(transform_points(_T(frame), pts[::k]), colors=None if cols is None else cols[::k],
                                    radii=rr.Radius.ui_points(1.0)))


def log_image(rec: Recorder, rgb: np.ndarray, entity: str = CAMERA) -> None:
    """A plain photo (no intrinsics): ``entity``/rgb only."""
    rec.log(f"{entity}/rgb", rec.rr.Image(rgb))


def log_result(rec: Recorder, doc: dict[str, Any]) -> None:
    """The result document as JSON text at ``result`` (RLE masks left out)."""
    rec.log(RESULT, rec.rr.TextDocument(json.dumps(_strip(doc), indent=1), media_type="text/plain"))


def _strip(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _strip(x) for k, x in v.items() if not (isinstance(x, dict) and "counts" in x)}
    if isinstance(v, list):
        return [_strip(x) for x in v]
    return v


def log_masks(rec: Recorder, items: list[dict[str, Any]], shape: tuple[int, int], entity: str,
              label: Callable[[dict[str, Any]], str], key: str = "mask") -> int:
    """The items' RLE masks as one SegmentationImage at ``entity`` (item i -> class id i + 1, later items drawn over
    earlier ones, labels in its AnnotationContext); returns the number of masks drawn."""
    rr = rec.rr
    seg = np.zeros(shape, np.uint16)
    labels = []
    for i, it in enumerate(items):
        if it.get(key) is None:
            continue
        m = decode_mask(it[key]).astype(bool)
        if m.shape != tuple(shape):
            continue
        seg[m] = i + 1
        labels.append((i + 1, label(it)))
    rec.log(entity, rr.AnnotationContext([rr.AnnotationInfo(id=i, label=s) for i, s in labels]))
    rec.log(entity, rr.SegmentationImage(seg))
    return len(labels)


# ------------------------------------------------------------------------------------------------- the cells


def _slot_color(s: dict[str, Any]) -> tuple[int, int, int]:
    if not s["occupied"]:
        return GREY
    return BLUE if s.get("found_in_local_view") else GREEN


def log_rack(rec: Recorder, doc: dict[str, Any], rack: RackModel, T_world_camera: np.ndarray) -> int:
    """``world/rack`` (T_world_rack from the document's ``rack_pose_camera``), its plate (Boxes3D) and one point per
    slot of ``doc["slots"]`` at ``world/rack/slots`` (rack frame; green occupied, grey empty, blue found in a local
    view; labels row,col [type]). Nothing without a rack pose. Returns the number of slots logged."""
    rr = rec.rr
    if doc.get("rack_pose_camera") is None:
        return 0
    _transform(rec, RACK, T_world_camera @ np.asarray(doc["rack_pose_camera"], float))
    sx, sy, sz = (v / 1000 for v in rack.size_mm)
    rec.log(f"{RACK}/plate", rr.Boxes3D(centers=[[0, 0, rack.top_height_mm / 2000]], sizes=[[sx, sy, sz]],
                                        colors=[GREY], labels=[rack.name]))
    centers = rack.slot_centers()
    slots = doc["slots"]
    pos = [centers[s["row"], s["col"]] for s in slots]
    labels = [f"{s['row']},{s['col']}" + (f" type {s['type_id']}" if s.get("type_id") is not None else "")
              for s in slots]
    rec.log(f"{RACK}/slots", rr.Points3D(np.reshape(pos, (-1, 3)), colors=[_slot_color(s) for s in slots],
                                         radii=rack.slot_diameter_mm / 2000, labels=labels))
    return len(slots)


def log_caps(rec: Recorder, doc: dict[str, Any], T_world_camera: np.ndarray) -> int:
    """Caps of the occupied slots at ``world/caps`` (world centre, radius from the measured diameter, class id and
    label = type id when the library gave one) and their image centres at CAMERA/caps. Returns the count."""
    rr = rec.rr
    caps = [s for s in doc["slots"] if s.get("cap_center_world_m") or s.get("cap_center_camera_m")]
    pos = [s["cap_center_world_m"] if s.get("cap_center_world_m") else
           transform_points(T_world_camera, np.array([s["cap_center_camera_m"]]))[0] for s in caps]
    rec.log(CAPS, rr.Points3D(np.reshape(np.asarray(pos, float), (-1, 3)),
                              radii=[s.get("cap_diameter_mm", 16.0) / 2000 for s in caps],
                              class_ids=[s.get("type_id") or 0 for s in caps],
                              labels=[f"type {s['type_id']}" if s.get("type_id") is not None else
                                      f"{s['row']},{s['col']}" for s in caps]))
    px = [s["cap_center_px"] for s in caps if s.get("cap_center_px")]
    rec.log(f"{CAMERA}/caps", rr.Points2D(np.reshape(px, (-1, 2)), radii=3.0, colors=[GREEN]))
    return len(caps)


def log_occupancy(rec: Recorder, frame: RGBDFrame, doc: dict[str, Any], rack: RackModel) -> None:
    """``tuberack occupancy``: the frame, the rack grid with slot states, the caps, the document."""
    log_frame(rec, frame)
    log_rack(rec, doc, rack, _T(frame))
    log_caps(rec, doc, _T(frame))
    log_result(rec, doc)


def log_analysis(rec: Recorder, frame: RGBDFrame, views: list[tuple[str, RGBDFrame]], doc: dict[str, Any],
                 rack: RackModel) -> None:
    """``tuberack analyze``: as ``log_occupancy`` (caps labelled with their type ids) plus each local view's camera
    and rgb at ``world/views/<name>``."""
    log_occupancy(rec, frame, doc, rack)
    for name, f in views:
        log_frame(rec, f, f"world/views/{name}", points=False, compress=True)


def log_plan(rec: Recorder, frame: RGBDFrame, doc: dict[str, Any]) -> int:
    """``depalletize plan``: the frame, instance masks (CAMERA/masks), grasp points at ``world/grasps`` labelled
    with their pick-order rank, shaft axes and approach arrows. Returns the number of grasps logged."""
    rr = rec.rr
    log_frame(rec, frame, points=rec.static, compress=not rec.static)
    inst = doc["instances"]
    log_masks(rec, inst, frame.shape, f"{CAMERA}/masks", lambda i: f"id {i['id']}")
    rank = {iid: r for r, iid in enumerate(doc["pick_order"], 1)}
    g = [i for i in inst if i.get("grasp_camera_m") is not None]
    T = _T(frame)
    pos = transform_points(T, np.reshape(np.asarray([i["grasp_camera_m"] for i in g], float), (-1, 3)))
    axes = np.reshape(np.asarray([i.get("axis_camera") or [0, 0, 0] for i in g], float), (-1, 3)) @ T[:3, :3].T
    length = np.array([i.get("full_length_m") or 0.1 for i in g], float)
    rec.log(GRASPS, rr.Points3D(pos, radii=0.01, colors=[GREEN if i["id"] in rank else RED for i in g],
                                labels=[f"#{rank[i['id']]} id {i['id']}" if i["id"] in rank else
                                        f"id {i['id']} {i.get('reason') or 'not pickable'}" for i in g]))
    rec.log(f"{GRASPS}/axes", rr.Arrows3D(origins=pos - axes * length[:, None] / 2, vectors=axes * length[:, None],
                                          colors=[BLUE]))
    approach = np.tile(T[:3, :3] @ np.array([0.0, 0.0, -0.1]), (len(g), 1))
    rec.log(f"{GRASPS}/approach", rr.Arrows3D(origins=pos - approach, vectors=approach, colors=[ORANGE]))
    log_result(rec, doc)
    return len(g)


def _gap_boxes(rec: Recorder, gaps: list[dict[str, Any]], T: np.ndarray) -> None:
    rr = rec.rr
    mins, sizes = [], []
    for g in gaps:
        b = np.asarray(g.get("bounds_world_m") or g["bounds_camera_m"], float)
        if "bounds_world_m" not in g or g["bounds_world_m"] is None:  # camera box: its corners' world extent
            c = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
            w = transform_points(T, c)
            b = np.stack([w.min(0), w.max(0)])
        mins.append(b[0])
        sizes.append(b[1] - b[0])
    rec.log(GAPS, rr.Boxes3D(mins=np.reshape(mins, (-1, 3)), sizes=np.reshape(sizes, (-1, 3)), colors=[ORANGE],
                             labels=[f"gap {i}: {g['volume_cm3']:.2f} cm3" for i, g in enumerate(gaps)]))


def log_gaps(rec: Recorder, frame: RGBDFrame | None, doc: dict[str, Any], points: np.ndarray | None = None) -> None:
    """``disassembly gaps``: the frame (or, for a point cloud, its points), the gaps' boxes at ``world/gaps``."""
    if frame is not None:
        log_frame(rec, frame)
    else:
        _world(rec, None)
        if points is not None:
            k = max(1, -(-len(points) // MAX_POINTS))
            rec.log(POINTS, rec.rr.Points3D(np.asarray(points)[::k], radii=rec.rr.Radius.ui_points(1.0)))
    _gap_boxes(rec, doc["gaps"], _T(frame))
    log_result(rec, doc)


def log_screw_boxes(rec: Recorder, screws: list[dict[str, Any]], entity: str = CAMERA) -> int:
    """Screw heads as Boxes2D at ``entity``/screws (labels: score, diameter). Returns the count."""
    rec.log(f"{entity}/screws", rec.rr.Boxes2D(
        array=np.reshape(np.asarray([s["box_xyxy"] for s in screws], float), (-1, 4)),
        array_format=rec.rr.Box2DFormat.XYXY, colors=[RED],
        labels=[f"{s['score']:.2f}" + (f" {s['diameter_mm']:.1f} mm" if s.get("diameter_mm") else "")
                for s in screws]))
    return len(screws)


def log_screws(rec: Recorder, frame: RGBDFrame | None, rgb: np.ndarray, doc: dict[str, Any]) -> None:
    """``disassembly screws``: the frame (or the plain photo) and the screw boxes at CAMERA/screws."""
    if frame is not None:
        log_frame(rec, frame)
    else:
        log_image(rec, rgb)
    log_screw_boxes(rec, doc["screws"])
    log_result(rec, doc)


def _part_label(p: dict[str, Any]) -> str:
    return f"{p.get('class', p.get('class_id'))} {p.get('score', 0):.2f}"


def log_parts(rec: Recorder, frame: RGBDFrame | None, rgb: np.ndarray, doc: dict[str, Any]) -> None:
    """``disassembly parts``: the image (with its camera when it came from a frame), the part masks at
    CAMERA/masks (labels: class and score), 3-D centres at ``world/parts`` when the document has them."""
    if frame is not None:
        log_frame(rec, frame, points=False)
    else:
        log_image(rec, rgb)
    parts = sorted(doc["parts"], key=lambda p: p.get("score", 0))
    log_masks(rec, parts, rgb.shape[:2], f"{CAMERA}/masks", _part_label)
    _part_centres(rec, doc["parts"])
    log_result(rec, doc)


def _part_centres(rec: Recorder, parts: list[dict[str, Any]]) -> None:
    posed = [p for p in parts if p.get("center_world_m")]
    if posed:
        rec.log(PARTS, rec.rr.Points3D([p["center_world_m"] for p in posed], radii=0.004,
                                       labels=[_part_label(p) for p in posed]))


def log_predicates(rec: Recorder, rgbd: RGBDFrame, top: RGBDFrame | None, doc: dict[str, Any]) -> None:
    """``disassembly analyze``: the RGB-D frame at CAMERA (with the cloud), the top view at ``world/top``, gap boxes
    and masks (CAMERA/gap_masks), part masks in their image (<camera>/masks), screws (boxes in their image and 3-D
    centres at ``world/screws``)."""
    rr = rec.rr
    log_frame(rec, rgbd)
    cams = {"rgbd": (CAMERA, rgbd)}
    if top is not None:
        log_frame(rec, top, TOP_CAMERA, points=False)
        cams["top"] = (TOP_CAMERA, top)
    _gap_boxes(rec, doc["gaps"], _T(rgbd))
    log_masks(rec, doc["gaps"], rgbd.shape, f"{CAMERA}/gap_masks", lambda g: f"gap {g.get('id')}", key="mask_rgbd")
    for image, (entity, f) in cams.items():
        parts = sorted([p for p in doc.get("parts") or [] if p.get("image") == image], key=lambda p: p["score"])
        if parts:
            log_masks(rec, parts, f.shape, f"{entity}/masks", _part_label)
    _part_centres(rec, doc.get("parts") or [])
    screws = doc.get("screws") or []
    entity = cams.get(doc.get("screws_image") or "", (CAMERA, rgbd))[0]
    log_screw_boxes(rec, screws, entity)
    posed = [s for s in screws if s.get("center_world_m")]
    rec.log(SCREWS, rr.Points3D(np.reshape([s["center_world_m"] for s in posed], (-1, 3)), radii=0.002,
                                colors=[RED]))
    log_result(rec, doc)


# ------------------------------------------------------------------------------------------------------ loops


def log_scan_view(rec: Recorder, frame: RGBDFrame, name: str, robot_time_s: float) -> None:
    """One in-hand view of the tube-rack scan: a step; the camera (= tool) pose at ``world/robot/tcp`` (with its
    Pinhole and rgb), the path so far, an event line. The scan's robot base is the world (``world/robot`` = I)."""
    if rec.static:
        _transform(rec, ROBOT, np.eye(4))
    rec.next_step(robot_time_s)
    log_camera(rec, frame.intrinsics, _T(frame), f"{ROBOT}/tcp")
    if frame.rgb is not None:
        rec.log(f"{ROBOT}/tcp/rgb", rec.rr.Image(frame.rgb).compress(jpeg_quality=90))
    _path(rec, _T(frame)[:3, 3])
    rec.log(EVENTS, rec.rr.TextLog(f"view {name} at t = {robot_time_s:.2f} s", level="INFO"))


def _path(rec: Recorder, p: np.ndarray) -> None:
    rec.tcp_path.append([float(v) for v in p])
    rec.log(f"{ROBOT}/path", rec.rr.LineStrips3D([rec.tcp_path], colors=[BLUE]))


def log_pick(rec: Recorder, frame: RGBDFrame, plan: dict[str, Any], record: dict[str, Any],
             T_world_robot: np.ndarray) -> None:
    """One pick attempt of the pallet loop: a step (robot time: the cycle times so far); the capture it was planned
    on, its masks, grasps and pick order (as ``log_plan``), ``world/robot`` (T_world_robot), the tool at the grasp
    point (``world/robot/tcp``, robot frame), the tool path, the attempt as an event line."""
    rr = rec.rr
    rec.next_step(rec.robot_time_s + float(record.get("cycle_s") or 0.0))
    _transform(rec, ROBOT, T_world_robot)
    log_plan(rec, frame, plan)
    p = np.asarray(record["grasp_robot_m"], float)
    rec.log(f"{ROBOT}/tcp", rr.Transform3D(translation=p))
    rec.log(f"{ROBOT}/tcp/point", rr.Points3D([[0.0, 0.0, 0.0]], radii=0.015,
                                              colors=[GREEN if record["success"] else RED]))
    _path(rec, p)
    what = "picked" if record["success"] else f"failed ({record.get('reason')})"
    rec.log(EVENTS, rr.TextLog(f"pallet {record.get('pallet')} cycle {record.get('cycle')} station "
                               f"{record.get('station')}: {what}", level="INFO" if record["success"] else "WARN"))
