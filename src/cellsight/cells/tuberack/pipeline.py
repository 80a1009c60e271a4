"""The tube-rack cell's entry points: ``estimate_occupancy(frame, rack, method)``.

Status of a result: ``ok``; ``no_rack`` (no rack pose found: nothing about the slots can be trusted); ``degenerate``
(a model without a rack pose to check it against gave every slot the same answer, what a model that saw no rack
gives); ``error`` (the frame cannot be used: no depth for the geometric method, no model installed). A rack the
chosen model cannot describe (the whole-frame model on a grid other than its own) is a ``UsageError``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from cellsight.cells.tuberack.localize import RackPose, localize_rack
from cellsight.cells.tuberack.occupancy import (
    OccupancyConfig,
    OccupancyResult,
    SlotResult,
    empty_result,
    occupancy_geometric,
)
from cellsight.core.errors import UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.core.rack import RackModel

#: geometric (depth); learned (the slot model on frames with depth, the whole-frame model on RGB-only frames);
#: frame (the paper's whole-frame design, on sensor depth or Depth Anything V2); auto (geometric with depth, else
#: learned).
METHODS = ("geometric", "learned", "frame", "auto")
#: Below this share of valid depth pixels the geometric method has too little to work with.
MIN_VALID_DEPTH = 0.2
#: Environment variable naming a local Depth Anything V2 folder for RGB-only frames.
DEPTH_MODEL_ENV = "CELLSIGHT_DEPTH_ANYTHING"
#: The grid of the shipped whole-frame model: its head has one logit per slot of a 5 x 10 rack, row-major, so it
#: describes no other grid (the slot model and the geometric method take any rack.yaml).
FRAME_MODEL_GRID = (5, 10)


def learned_available(design: str = "slots") -> bool:
    """Is the shipped model of this design installed: ``slots`` (frames with depth) or ``frame`` (RGB-only)?"""
    from cellsight.cells.tuberack.learned import MODEL_FILE, SLOT_MODEL_FILE
    from cellsight.models.runtime import MODELS_DIR

    return (MODELS_DIR / (SLOT_MODEL_FILE if design == "slots" else MODEL_FILE)).is_file()


def check_frame_design(rack: RackModel) -> None:
    """UsageError unless the whole-frame model describes ``rack``'s grid (``FRAME_MODEL_GRID``)."""
    if rack.shape != FRAME_MODEL_GRID:
        r, c = FRAME_MODEL_GRID
        raise UsageError(f"the whole-frame occupancy model (the paper's design) predicts the {r} x {c} grid it was "
                         f"trained on; rack {rack.name!r} is {rack.rows} x {rack.cols}: use method geometric or "
                         "learned (the slot model) on a frame with depth")


def has_usable_depth(frame: RGBDFrame) -> bool:
    return frame.depth_m is not None and frame.valid_depth().mean() >= MIN_VALID_DEPTH


def _no_rack(rack: RackModel, pose: RackPose, method: str, localize_ms: float) -> OccupancyResult:
    res = empty_result(rack, "no_rack", pose.message, pose)
    res.method, res.timing_ms = method, {"localize": localize_ms, "occupancy": 0.0}
    return res


def _from_probabilities(rack: RackModel, prob: np.ndarray, pose: RackPose | None, method: str,
                        timing: dict[str, float]) -> OccupancyResult:
    """The result of a model's (rows, cols) probabilities. Without a rack pose to check the model against, one
    answer for every slot is what a model that saw no rack (or a meaningless depth map) gives: ``degenerate``."""
    occ = prob > 0.5
    if pose is None and occ.size > 1 and (occ.all() or not occ.any()):
        what = "occupied" if occ.all() else "empty"
        res = empty_result(rack, "degenerate", f"every slot predicted {what} and no rack pose to check it against "
                           "(the whole-frame model does not localise the rack): the result cannot be trusted")
        res.method, res.timing_ms = method, timing
        return res
    slots = [SlotResult(r, c, bool(occ[r, c]), float(max(prob[r, c], 1 - prob[r, c])))
             for r in range(rack.rows) for c in range(rack.cols)]
    return OccupancyResult("ok", rack.rows, rack.cols, occ, slots, pose, method=method, timing_ms=timing)


def occupancy_slots(frame: RGBDFrame, rack: RackModel, config: OccupancyConfig = OccupancyConfig()
                    ) -> OccupancyResult:
    """The slot model (any grid): the rack is localised, the depth is mapped top-down into the rack frame and each
    slot is decided from its patch (the result has the rack pose, no cap centres)."""
    from cellsight.cells.tuberack.learned import slot_probabilities

    if not learned_available("slots"):
        return empty_result(rack, "error", "no learned slot model is installed (cellsight train occupancy)")
    t0 = time.perf_counter()
    pose = localize_rack(frame, rack, config.localize)
    t1 = time.perf_counter()
    if not pose.ok:
        return _no_rack(rack, pose, "learned", 1000 * (t1 - t0))
    prob = slot_probabilities(frame, rack, pose.T_camera_rack)
    timing = {"localize": 1000 * (t1 - t0), "occupancy": 1000 * (time.perf_counter() - t1)}
    return _from_probabilities(rack, prob, pose, "learned", timing)


def occupancy_frame(frame: RGBDFrame, rack: RackModel, depth_model: str | os.PathLike[str] | None = None,
                    config: OccupancyConfig = OccupancyConfig(), method: str = "frame") -> OccupancyResult:
    """The paper's whole-frame design: depth -> small ResNet -> one logit per slot of the 5 x 10 grid it was trained
    on (``check_frame_design``: UsageError for any other grid). Frames with depth: the sensor depth, and the rack is
    localised first so that a frame without a rack is ``no_rack`` (the model itself would answer anyway);
    RGB-only frames: Depth Anything V2 relative depth (``depth_model`` or $CELLSIGHT_DEPTH_ANYTHING), no pose."""
    from cellsight.cells.tuberack.learned import predict_probabilities

    check_frame_design(rack)
    if not has_usable_depth(frame) and frame.rgb is None:
        return empty_result(rack, "error", "frame has neither usable depth nor rgb")
    path = None if has_usable_depth(frame) else depth_model or os.environ.get(DEPTH_MODEL_ENV)
    if not has_usable_depth(frame) and not path:
        return empty_result(rack, "error", "RGB-only frame: the learned method needs Depth Anything V2 "
                            f"(--depth-model PATH or ${DEPTH_MODEL_ENV})")
    if not learned_available("frame"):
        return empty_result(rack, "error", "no learned whole-frame model is installed "
                            "(cellsight train occupancy --design frame)")
    t0 = time.perf_counter()
    pose: RackPose | None = None
    if path is None:
        pose = localize_rack(frame, rack, config.localize)
        if not pose.ok:
            return _no_rack(rack, pose, method, 1000 * (time.perf_counter() - t0))
        depth, inverse = frame.depth_m, False
    else:
        from cellsight.depth.depth_anything import DepthAnything

        depth, inverse = DepthAnything(Path(path)).relative_depth(frame.rgb), True
    t1 = time.perf_counter()
    prob = predict_probabilities(depth, rack.rows, rack.cols, inverse=inverse)
    timing = {"localize": 1000 * (t1 - t0) if pose else 0.0, "occupancy": 1000 * (time.perf_counter() - t1)}
    return _from_probabilities(rack, prob, pose, method, timing)


def occupancy_learned(frame: RGBDFrame, rack: RackModel, depth_model: str | os.PathLike[str] | None = None,
                      config: OccupancyConfig = OccupancyConfig()) -> OccupancyResult:
    """Learned occupancy. Frames with depth: the slot model (``occupancy_slots``, any grid). RGB-only frames: the
    paper's design (``occupancy_frame``), Depth Anything V2 relative depth -> whole-frame CNN (5 x 10 only)."""
    if has_usable_depth(frame):
        return occupancy_slots(frame, rack, config)
    if frame.rgb is None:
        return empty_result(rack, "error", "frame has neither usable depth nor rgb")
    return occupancy_frame(frame, rack, depth_model, config, method="learned")


def estimate_occupancy(frame: RGBDFrame, rack: RackModel, method: str = "auto",
                       config: OccupancyConfig = OccupancyConfig(),
                       depth_model: str | os.PathLike[str] | None = None) -> OccupancyResult:
    """Localise ``rack`` in ``frame`` and decide each slot.

    ``method``: geometric (needs depth); learned (the slot CNN on the localised rack; RGB-only frames: the
    whole-frame CNN through Depth Anything V2 given by ``depth_model``); frame (the whole-frame CNN, 5 x 10 racks
    only); auto = geometric when the frame has usable depth, learned otherwise. See the module docstring for the
    statuses.

    >>> result = estimate_occupancy(load_frame("scan/global"), RackModel.standard())  # doctest: +SKIP
    >>> result.occupancy.shape
    (5, 10)
    """
    if method not in METHODS:
        raise UsageError(f"unknown occupancy method {method!r}; choose one of {', '.join(METHODS)}")
    if method == "frame":
        return occupancy_frame(frame, rack, depth_model, config)
    has_depth = has_usable_depth(frame)
    if method == "learned" or (method == "auto" and not has_depth):
        return occupancy_learned(frame, rack, depth_model, config)
    if not has_depth:
        return empty_result(rack, "error", "geometric occupancy needs depth (frame has "
                            f"{0 if frame.depth_m is None else round(100 * frame.valid_depth().mean())} % valid)")
    return occupancy_geometric(frame, rack, config)  # result.method names what ran: "geometric"


__all__ = ["FRAME_MODEL_GRID", "METHODS", "check_frame_design", "estimate_occupancy", "has_usable_depth",
           "learned_available", "occupancy_frame", "occupancy_learned", "occupancy_slots"]
