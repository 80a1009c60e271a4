"""``plan_frame``: one RGB-D frame -> camshaft instances, grasp points (camera and robot frame) and a pick order.

>>> plan = plan_frame(load_frame("pallet/station0"), PlanConfig(), T_robot_camera)   # doctest: +SKIP
>>> plan.pick_order[0], plan.grasps[plan.index(plan.pick_order[0])].grasp_camera_m    # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellsight.cells.depalletize.grasp import GraspConfig, GraspEstimate, estimate_grasp, up_from_handeye
from cellsight.cells.depalletize.product import ProductModel, load_product
from cellsight.cells.depalletize.verify import ShaftFit, depth_noise_m, verify_shaft
from cellsight.core.frame import RGBDFrame
from cellsight.core.instances import Instances
from cellsight.segment.depth import DepthSegmenter, DepthSegmenterConfig, Segmenter, get_segmenter

#: Height bands of this size (below the highest top) group shafts into layers (layers are ~60 mm apart); within a
#: band the pick order walks the image rows, so it does not flicker with sensor noise between captures.
LAYER_TOL_M = 0.03


@dataclass(frozen=True)
class PlanConfig:
    segmenter: str = "depth"
    grasp: GraspConfig = field(default_factory=GraspConfig)
    #: Learned masks are trimmed to their own surface: pixels deeper than this below the mask's nearest surface
    #: (a lower layer seen past the shaft's end or side; layers are 60 mm apart, a shaft's visible half 22 mm)
    #: are dropped, then the largest 8-connected piece is kept. None: masks as the segmenter gives them.
    depth_band_m: float | None = 0.03
    depth_grow_m: float = 0.008  # ... and grown by up to this much within that band (a mask end short of the shaft's)
    #: The product every candidate is verified against in 3-D (verify.py); None: camshaft_any, every simulated
    #: length. A candidate that is not the product is listed with its reason and never enters the pick order.
    product: ProductModel | None = None
    verify: bool = True


def plan_config(product: ProductModel, *, product_given: bool = True, diameter_mm: float | None = None,
                part_length_mm: float | None = None, segmenter: str = "depth") -> PlanConfig:
    """The ``PlanConfig`` that ``depalletize plan`` (and the vision server) use for ``product``: the section diameter
    is the product's (44 mm when no product was named), and a product of one length completes shafts with a hidden
    end. ``diameter_mm`` / ``part_length_mm`` override either."""
    if diameter_mm is None:
        diameter_mm = 2000 * product.nominal_radius_m if product_given else 44.0
    if part_length_mm is None and product_given and product.length_mm[0] == product.length_mm[1]:
        part_length_mm = product.length_mm[0]
    grasp = GraspConfig(radius_m=diameter_mm / 2000,
                        part_length_m=None if part_length_mm is None else part_length_mm / 1000)
    return PlanConfig(segmenter=segmenter, grasp=grasp, product=product)


def segmenter_for(config: PlanConfig) -> Segmenter:
    """The plan's segmenter; the depth segmenter gets the thresholds of the product's size (``config.product``, else
    camshaft_any: for the shipped products these are DepthSegmenterConfig's defaults)."""
    if config.segmenter != "depth":
        return get_segmenter(config.segmenter)
    p = config.product or load_product(None)
    return DepthSegmenter(DepthSegmenterConfig.for_shaft(p.diameter_mm, p.length_mm, p.head_diameter_mm))


def refine_with_depth(masks: np.ndarray, depth_m: np.ndarray, band_m: float, grow_px: int = 0) -> np.ndarray:
    """(N, H, W) masks -> the pixels of each mask (grown by ``grow_px``) no deeper than its 5th-percentile depth +
    ``band_m``, then the 8-connected piece that overlaps the original mask most."""
    import cv2

    out = np.zeros_like(masks)
    finite = np.isfinite(depth_m)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1,) * 2) if grow_px else None
    for k, m in enumerate(masks):
        d = depth_m[m & finite]
        if not len(d):
            continue
        area = cv2.dilate(m.astype(np.uint8), kernel).astype(bool) if grow_px else m
        keep = area & finite & (depth_m <= np.percentile(d, 5) + band_m)
        n, lab = cv2.connectedComponents(keep.astype(np.uint8), connectivity=8)
        if n > 1:
            best = np.bincount(lab[m & keep], minlength=n)[1:]
            if best.any():
                out[k] = lab == 1 + int(np.argmax(best))
    return out


@dataclass
class DepalletPlan:
    """Instances (visible masks) with one GraspEstimate each; ``ids`` are 1..N; ``grasp_robot_m`` (N, 3) or None
    without a hand-eye transform; ``pick_order`` lists pickable ids, highest first."""

    instances: Instances
    grasps: list[GraspEstimate]
    ids: list[int]
    pick_order: list[int]
    grasp_robot_m: np.ndarray | None
    timing_ms: dict[str, float]
    status: str = "ok"  # "ok", or "no_parts" when no candidate is the product (pick_order is then empty)
    fits: list[ShaftFit | None] = field(default_factory=list)  # the product check's measurements, per instance
    product: str | None = None
    verified: list[bool] = field(default_factory=list)  # per instance: it is the product (True when not checked)

    def index(self, instance_id: int) -> int:
        return self.ids.index(instance_id)

    def to_json(self) -> dict[str, Any]:
        """The ``depalletize plan`` result (issue #9 layout, plus per-instance diagnostics)."""
        from cellsight.core.rle import encode_mask

        out = []
        for k, (iid, g) in enumerate(zip(self.ids, self.grasps)):
            d: dict[str, Any] = {
                "id": iid, "mask": encode_mask(self.instances.masks[k]),
                "score": round(float(self.instances.scores[k]), 4),
                "center_px": _r(g.center_px, 2), "angle_deg": None if not np.isfinite(g.angle_deg) else
                round(g.angle_deg, 3), "grasp_camera_m": _r(g.grasp_camera_m, 5),
                "grasp_robot_m": None if self.grasp_robot_m is None else _r(self.grasp_robot_m[k], 5),
                "axis_camera": _r(g.axis_camera, 5), "head_found": g.head_found,
                "top_height_m": None if not np.isfinite(g.top_height_m) else round(g.top_height_m, 5),
                "visible_length_m": round(g.visible_length_m, 4), "full_length_m": round(g.full_length_m, 4),
                "covered": g.covered, "pickable": iid in self.pick_order, "reason": g.reason,
            }
            if k < len(self.fits) and self.fits[k] is not None:
                d["product_check"] = {"ok": self.verified[k], **self.fits[k].to_json()}
            out.append(d)
        return {"status": self.status, "product": self.product, "instances": out, "pick_order": list(self.pick_order),
                "timing_ms": {k: round(v, 2) for k, v in self.timing_ms.items()}}


def _r(v: np.ndarray, nd: int) -> list[float] | None:
    v = np.asarray(v, float)
    return None if not np.all(np.isfinite(v)) else [round(float(x), nd) for x in v]


def _box_window(box: np.ndarray, shape: tuple[int, int]) -> tuple[slice, slice]:
    """Rows and columns of an instance's box (a pixel of margin): masked work on the box, not the whole frame."""
    x0, y0, x1, y1 = (int(v) for v in np.round(box))
    return slice(max(0, y0 - 1), min(shape[0], y1 + 2)), slice(max(0, x0 - 1), min(shape[1], x1 + 2))


def _reject_reason(g: GraspEstimate, score: float, c: GraspConfig) -> str:
    if not g.ok:
        return g.reason
    if g.covered:
        return "covered by a neighbour"
    if g.extra.get("cut_by_border"):
        return "cut by the image border along its length"
    if score < c.min_score:
        return f"low score {score:.2f}"
    if c.part_length_m is not None and g.visible_length_m < c.min_visible_share * c.part_length_m:
        return f"only {g.visible_length_m * 1000:.0f} mm of {c.part_length_m * 1000:.0f} mm visible"
    return ""


def plan_frame(frame: RGBDFrame, config: PlanConfig | None = None, T_robot_camera: np.ndarray | None = None
               ) -> DepalletPlan:
    """Segment, estimate grasps, reject covered / cut / low-score shafts, order the rest highest first."""
    config = config or PlanConfig()
    t0 = time.perf_counter()
    inst = segmenter_for(config).segment(frame)
    if config.depth_band_m is not None and len(inst) and config.segmenter != "depth" and frame.depth_m is not None:
        grow = max(1, round(config.depth_grow_m * frame.intrinsics.fx / float(np.nanmedian(frame.depth_m))))
        inst = Instances.from_masks(refine_with_depth(inst.masks, frame.depth_m, config.depth_band_m, grow),
                                    scores=inst.scores, class_ids=inst.class_ids, data=inst.data)
        inst = inst[np.flatnonzero(inst.masks.any((1, 2)))]
    t1 = time.perf_counter()
    up = up_from_handeye(T_robot_camera)
    product = (config.product or load_product(None)) if config.verify else None
    grasps: list[GraspEstimate] = []
    fits: list[ShaftFit | None] = []
    verified: list[bool] = []
    if len(inst):
        xyz = frame.xyz()
        for k in range(len(inst)):
            g = estimate_grasp(xyz, inst.masks[k], frame.intrinsics, up, config.grasp, inst.boxes_xyxy[k])
            ok, why, fit = True, "", None
            if product is not None:
                win = _box_window(inst.boxes_xyxy[k], inst.masks[k].shape)
                m = inst.masks[k][win]
                noise = depth_noise_m(frame.depth_m[win], m)
                ok, why, fit = verify_shaft(xyz[win][m], up, product, noise)
            g.reason = why or _reject_reason(g, float(inst.scores[k]), config.grasp)
            grasps.append(g)
            fits.append(fit)
            verified.append(ok)
    ids = list(range(1, len(inst) + 1))
    pickable = [i for i, g in zip(ids, grasps) if not g.reason]
    # Highest first (regional height); within a layer, by position across the rows so moves stay short.
    heights = {i: grasps[i - 1].top_height_m for i in pickable}
    h_max = max(heights.values(), default=0.0)
    def key(i: int) -> tuple[int, int, float]:
        uv = grasps[i - 1].center_px
        return round((h_max - heights[i]) / LAYER_TOL_M), round(float(uv[1])), float(uv[0])

    order = sorted(pickable, key=key)
    robot = None
    if T_robot_camera is not None and grasps:
        T = np.asarray(T_robot_camera, float)
        G = np.array([g.grasp_camera_m for g in grasps])
        robot = G @ T[:3, :3].T + T[:3, 3]
    t2 = time.perf_counter()
    timing = {"segment": 1000 * (t1 - t0), "grasp": 1000 * (t2 - t1), "total": 1000 * (t2 - t0)}
    status = "ok" if any(verified) else "no_parts"
    return DepalletPlan(inst, grasps, ids, order, robot, timing, status, fits,
                        None if product is None else product.name, verified)
