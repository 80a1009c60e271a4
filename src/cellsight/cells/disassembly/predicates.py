"""The disassembly cell's output: parts, screws and gaps merged into one versioned predicate document.

A scene folder holds ``rgbd/`` (the RGB-D frame, required) and optionally ``top/`` (the monocular top camera); a
plain frame folder is read as the RGB-D frame. Detectors that are not built are absent from the document (listed
under ``"absent"``), never faked. Layout (``format: cellsight-hdd-predicates/1``)::

    {"format", "version": 1, "status": "ok", "frames": {"rgbd": {...}, "top": {...}},
     "gaps": [{"id", "center_camera_m", "volume_cm3", "bounds_camera_m", "area_mm2", "depth_mm",
               "center_world_m", "bounds_world_m" (when T_world_camera is known),
               "center_px_top" (when a top camera is given), "mask_rgbd": COCO RLE}],
     "screws": [{"center_px", "radius_px", "score", "box_xyxy", "center_world_m", "diameter_mm"}] (in the top image
     when there is one, else in the RGB-D image; 3-D via the pixel map or the frame's own depth),
     "parts": [{"id", "class", "class_id", "score", "image", "box_xyxy", "center_px", "area_px", "mask": COCO RLE,
                "center_camera_m" (RGB-D frame), "center_world_m" (when 3-D is known)}] (with a parts model:
                ``cells/disassembly/parts.py``), "parts_models": [{"folder", "variant", "image", "input_size"}],
     "pixel_map": {...}, "absent": [...], "absent_reasons": {"parts": why} (no parts model), "timing_ms": {...}}

Without a parts model ``parts`` stays under ``absent`` (the document then matches the one before parts existed);
every addition is an extra field, so readers of version 1 keep working.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.cells.disassembly.gaps import GapConfig, detect_gaps
from cellsight.cells.disassembly.parts import cached_parts_model, detect_parts, find_parts_models
from cellsight.cells.disassembly.pixel3d import PixelMapConfig, fit_pixel_map
from cellsight.cells.disassembly.results import Gaps
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame, load_frame
from cellsight.core.geometry import project_points, transform_points
from cellsight.core.rle import encode_mask

FORMAT = "cellsight-hdd-predicates/1"


@dataclass(frozen=True)
class AnalyzeConfig:
    gaps: GapConfig = field(default_factory=GapConfig)
    pixel_map: PixelMapConfig = field(default_factory=PixelMapConfig)
    screws: bool = True   # needs the shipped screw models (cellsight/models/screws)
    #: parts model folders (``cellsight train parts``); None = the shipped ones found in cellsight/models
    #: (parts_rgb, parts_rgbxyz), () = no parts
    parts_models: tuple[str | Path, ...] | None = None


def load_scene(path: str | Path) -> tuple[RGBDFrame, RGBDFrame | None]:
    """(RGB-D frame, top frame or None) from a scene folder or a single frame folder."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such scene folder")
    if (p / "rgbd").is_dir():
        rgbd = load_frame(p / "rgbd")
        top = load_frame(p / "top", check_depth=False) if (p / "top").is_dir() else None
        return rgbd, top
    if (p / "camera.json").is_file() or p.suffix == ".npz":
        return load_frame(p), None
    raise InputError(f"{p}: expected a scene folder with rgbd/ (and top/) or a frame folder")


def _screws(frame: RGBDFrame, pixel_map: Any) -> list[dict[str, Any]]:
    """Screws in ``frame``'s image; 3-D centres (world) and head diameters from the pixel map or its own depth."""
    from cellsight.cells.disassembly.screws import detect_screws, work_distance_m

    if frame.rgb is None:
        return []
    K = frame.intrinsics
    det = detect_screws(frame.rgb, K, depth_m=frame.depth_m, z_m=None if frame.has_depth else work_distance_m(frame))
    out = det.to_json()
    if pixel_map is not None and len(det):
        pw = pixel_map(det.centers_px)
        T_cw = np.linalg.inv(frame.T_world_camera)
        for d, p, r in zip(out, pw, det.radii_px):
            if np.all(np.isfinite(p)):
                z = float((T_cw[:3, :3] @ p + T_cw[:3, 3])[2])
                d["center_world_m"] = [round(float(v), 6) for v in p]
                d["diameter_mm"] = round(float(2 * r * z / ((K.fx + K.fy) / 2) * 1000), 2)
    elif frame.T_world_camera is not None:
        for d in out:
            if "center_camera_m" in d:
                d["center_world_m"] = [round(float(v), 6) for v in
                                       transform_points(frame.T_world_camera, np.array([d["center_camera_m"]]))[0]]
    return out


def _gaps(gaps: Gaps, T_world_rgbd: np.ndarray | None, top: RGBDFrame | None) -> list[dict[str, Any]]:
    """The document's gaps: ids, the gap JSON (world too when the RGB-D pose is known), the centre's pixel in the
    top image when a posed ``top`` frame is given, the mask in the RGB-D image."""
    out = []
    for k, g in enumerate(gaps):
        d = {"id": k, **g.to_json(T_world_rgbd)}
        if top is not None and top.T_world_camera is not None and T_world_rgbd is not None:
            pc = transform_points(np.linalg.inv(top.T_world_camera) @ T_world_rgbd, g.center_camera_m[None])
            uv, _ = project_points(pc, top.intrinsics)
            d["center_px_top"] = [round(float(uv[0, 0]), 2), round(float(uv[0, 1]), 2)]
        if g.mask is not None:
            d["mask_rgbd"] = encode_mask(g.mask)
        out.append(d)
    return out


def _frame_info(f: RGBDFrame) -> dict[str, Any]:
    K = f.intrinsics
    return {"width": K.width, "height": K.height, "has_depth": f.has_depth,
            "T_world_camera": None if f.T_world_camera is None else np.round(f.T_world_camera, 9).tolist()}


NO_PARTS_MODEL = ("no parts model: none shipped in cellsight/models/parts_rgb or parts_rgbxyz and none given "
                  "(train one with `cellsight train parts`, pass --parts-model DIR)")


def _parts(doc: dict[str, Any], rgbd: RGBDFrame, top: RGBDFrame | None, pixel_map: Any, config: AnalyzeConfig,
           tm: dict[str, float]) -> None:
    """Run the parts models: rgb ones on the top frame (the RGB-D frame's colour image without one), rgbxyz ones on
    the RGB-D frame. Adds ``parts`` / ``parts_models`` or leaves parts absent with the reason."""
    folders = find_parts_models() if config.parts_models is None else list(config.parts_models)
    if not folders:
        doc["absent_reasons"] = {"parts": NO_PARTS_MODEL if config.parts_models is None else "parts models off"}
        return
    t1 = time.perf_counter()
    doc["parts"], doc["parts_models"] = [], []
    for folder in folders:
        pm = cached_parts_model(folder)
        on_top = pm.image == "top" and top is not None and top.rgb is not None
        frame, image = (top, "top") if on_top else (rgbd, "rgbd")
        assert frame is not None
        for d in detect_parts(pm, frame, image, pixel_map if on_top else None).to_json():
            doc["parts"].append({"id": len(doc["parts"]), **d})
        doc["parts_models"].append({"folder": str(pm.folder), "variant": pm.variant, "image": image,
                                    "input_size": list(pm.segmenter.config.input_size)})
    doc["absent"].remove("parts")
    tm["parts"] = round((time.perf_counter() - t1) * 1000, 2)


def analyze(rgbd: RGBDFrame, top: RGBDFrame | None = None, config: AnalyzeConfig | None = None) -> dict[str, Any]:
    """Gaps from the RGB-D frame; with a top camera (both poses known) each gap also gets its top-image pixel and
    the kNN pixel->3D map is fitted (its size reported) so other detectors' pixels can be lifted."""
    config = config or AnalyzeConfig()
    t0 = time.perf_counter()
    res = detect_gaps(rgbd, config=config.gaps)
    tm = {"gaps": res.timing_ms["total"]}
    doc: dict[str, Any] = {"format": FORMAT, "version": 1, "status": "ok",
                           "frames": {"rgbd": _frame_info(rgbd)}, "gaps": [], "absent": ["parts", "screws"]}
    T_wc = rgbd.T_world_camera
    top_ok = top is not None and top.T_world_camera is not None and T_wc is not None
    if top is not None:
        doc["frames"]["top"] = _frame_info(top)
    doc["gaps"] = _gaps(res.gaps, T_wc, top if top_ok else None)
    pixel_map = None
    if top_ok:
        t1 = time.perf_counter()
        P = transform_points(T_wc, rgbd.xyz()[rgbd.valid_depth()])
        pixel_map = fit_pixel_map(P, top.intrinsics, top.T_world_camera, config.pixel_map)
        doc["pixel_map"] = {"method": pixel_map.method, "k": config.pixel_map.k,
                            "zbuffer": config.pixel_map.zbuffer, "points": pixel_map.n_points}
        tm["pixel_map"] = round((time.perf_counter() - t1) * 1000, 2)
    _parts(doc, rgbd, top, pixel_map, config, tm)
    if config.screws:
        t1 = time.perf_counter()
        doc["screws"] = _screws(top if top is not None and top.rgb is not None else rgbd, pixel_map)
        doc["screws_image"] = "top" if top is not None and top.rgb is not None else "rgbd"
        doc["absent"].remove("screws")
        tm["screws"] = round((time.perf_counter() - t1) * 1000, 2)
    doc["surface"] = {"height_m": round(res.surface_height_m, 6), "threshold_m": round(res.threshold_height_m, 6),
                      "plane_normal_camera": [round(float(v), 6) for v in res.plane_normal],
                      "plane_d_m": round(res.plane_d, 6)}
    tm["total"] = round((time.perf_counter() - t0) * 1000, 2)
    doc["timing_ms"] = tm
    return doc
