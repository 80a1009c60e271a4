"""What each endpoint computes: the same library calls, and the same JSON, as the CLI command of that name. Each
handler takes a loaded frame (and the folder it lives in, with the optional uploaded files) and returns an
``Outcome``: the document, a one-line summary for lists, and the overlay image."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.rack import RackModel
from cellsight.service.uploads import extra_file


@dataclass
class Outcome:
    doc: dict[str, Any]
    summary: str
    overlay: np.ndarray | None = None

    @property
    def status(self) -> str:
        return str(self.doc.get("status", "ok"))


def rack_for(folder: Path, default: Path | None) -> RackModel:
    """The uploaded rack.yaml, else the server's ``--rack`` one, else the standard 5x10 rack."""
    path = extra_file(folder, "rack") or default
    return RackModel.from_yaml(path) if path is not None else RackModel.standard()


def occupancy(frame: RGBDFrame, folder: Path, rack: RackModel) -> Outcome:
    """``tuberack occupancy``."""
    from cellsight.cells.tuberack import draw_occupancy, estimate_occupancy

    res = estimate_occupancy(frame, rack, "auto")
    doc = res.to_json()
    doc["rack"] = rack.name
    n = int(res.occupancy.sum()) if res.status == "ok" else 0
    summary = f"{n}/{res.occupancy.size} slots occupied" if res.status == "ok" else f"{res.status}: {res.message}"
    return Outcome(doc, summary, draw_occupancy(frame, rack, res))


def plan(frame: RGBDFrame, folder: Path, T_robot_camera: np.ndarray | None, product: str | None = None) -> Outcome:
    """``depalletize plan`` (product: the uploaded product.yaml, else ``product``, else camshaft_any)."""
    from cellsight.calib.points import load_handeye
    from cellsight.cells.depalletize import plan_frame
    from cellsight.cells.depalletize.overlay import draw_plan
    from cellsight.cells.depalletize.pipeline import plan_config
    from cellsight.cells.depalletize.product import load_product

    if not frame.has_depth:
        raise InputError("depalletize plan needs depth (form field 'depth', a 16-bit PNG)")
    spec = extra_file(folder, "product") or product
    prod = load_product(spec)
    handeye = extra_file(folder, "handeye")
    T = load_handeye(handeye) if handeye is not None else T_robot_camera
    res = plan_frame(frame, plan_config(prod, product_given=spec is not None), T)
    doc = res.to_json()
    k = len(res.pick_order)
    summary = (f"no_parts: none of {len(res.ids)} candidate(s) is a {prod.name}" if res.status == "no_parts"
               else f"{sum(res.verified)} camshafts, {k} pickable")
    return Outcome(doc, summary, draw_plan(frame, res))


def predicates(frame: RGBDFrame, folder: Path) -> Outcome:
    """``disassembly analyze`` on one RGB-D frame."""
    from cellsight.cells.disassembly.predicates import AnalyzeConfig, analyze

    if not frame.has_depth:
        raise InputError("disassembly predicates need depth (form field 'depth', a 16-bit PNG)")
    doc = analyze(frame, None, AnalyzeConfig())
    doc.setdefault("status", "ok")
    parts = doc.get("parts")
    summary = (f"{len(doc['gaps'])} gap(s), {len(doc.get('screws', []))} screw(s)"
               + ("" if parts is None else f", {len(parts)} part(s)"))
    return Outcome(doc, summary, _predicates_overlay(frame, doc))


def _predicates_overlay(frame: RGBDFrame, doc: dict[str, Any]) -> np.ndarray:
    """The RGB-D image with each gap's mask tinted and outlined and the screws circled (from the document)."""
    import cv2

    from cellsight.core.rle import decode_mask

    img = frame.rgb.copy() if frame.rgb is not None else np.zeros((*frame.shape, 3), np.uint8)
    for g in doc.get("gaps", []):
        if "mask_rgbd" not in g:
            continue
        m = decode_mask(g["mask_rgbd"]).astype(bool)
        img[m] = (0.5 * img[m] + 0.5 * np.array([240, 80, 40])).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, (255, 220, 0), 1, cv2.LINE_AA)
    if doc.get("screws_image") == "rgbd":
        for sc in doc.get("screws", []):
            u, v = sc["center_px"]
            cv2.circle(img, (int(round(u)), int(round(v))), int(round(sc["radius_px"])), (40, 230, 60), 2, cv2.LINE_AA)
    return img


def parts(frame: RGBDFrame, folder: Path) -> Outcome:
    """``disassembly parts`` on the uploaded frame."""
    from cellsight.cells.disassembly.parts_image import find_image_parts, parts_overlay

    if frame.rgb is None:
        raise InputError("disassembly parts needs the colour image (form field 'rgb')")
    res = find_image_parts(folder)
    return Outcome(res.doc, f"{len(res.doc['parts'])} part(s), status {res.doc['status']}", parts_overlay(res))


def screws(frame: RGBDFrame, folder: Path) -> Outcome:
    """``disassembly screws`` on the uploaded frame."""
    from cellsight.cells.disassembly.screws import work_distance_m
    from cellsight.cells.disassembly.screws_image import find_image_screws, screws_overlay

    if frame.rgb is None:
        raise InputError("disassembly screws needs the colour image (form field 'rgb')")
    z = None if frame.has_depth else work_distance_m(frame)
    res = find_image_screws(frame.rgb, frame.intrinsics, frame.depth_m, z)
    return Outcome(res.doc, f"{len(res.screws)} screw(s)", screws_overlay(frame.rgb, res.screws))


def scan_summary(doc: dict[str, Any]) -> str:
    if doc.get("status") != "ok":
        return f"{doc.get('status')}: {doc.get('message', '')}"
    occupied = [s for s in doc["slots"] if s["occupied"]]
    types = {s.get("type_id") for s in occupied if s.get("type_id") is not None}
    return f"{len(occupied)} tubes, {doc.get('caps_found', 0)} caps, {len(types)} types"


HANDLERS = {"occupancy": ("tuberack", occupancy), "plan": ("depalletize", plan),
            "predicates": ("disassembly", predicates), "parts": ("disassembly", parts),
            "screws": ("disassembly", screws)}
