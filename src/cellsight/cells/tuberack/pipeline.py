"""The tube-rack cell's entry points: ``estimate_occupancy(frame, rack, method)``."""

from __future__ import annotations

import os
import time
from pathlib import Path

from cellsight.cells.tuberack.localize import localize_rack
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

METHODS = ("geometric", "learned", "auto")
#: Below this share of valid depth pixels the geometric method has too little to work with.
MIN_VALID_DEPTH = 0.2
#: Environment variable naming a local Depth Anything V2 folder for RGB-only frames.
DEPTH_MODEL_ENV = "CELLSIGHT_DEPTH_ANYTHING"


def learned_available(design: str = "slots") -> bool:
    """Is the shipped model of this design installed: ``slots`` (frames with depth) or ``frame`` (RGB-only)?"""
    from cellsight.cells.tuberack.learned import MODEL_FILE, SLOT_MODEL_FILE
    from cellsight.models.runtime import MODELS_DIR

    return (MODELS_DIR / (SLOT_MODEL_FILE if design == "slots" else MODEL_FILE)).is_file()


def occupancy_learned(frame: RGBDFrame, rack: RackModel, depth_model: str | os.PathLike[str] | None = None,
                      config: OccupancyConfig = OccupancyConfig()) -> OccupancyResult:
    """Learned occupancy. Frames with depth: the rack is localised, the depth is mapped top-down into the rack
    frame and the slot model decides each slot from its patch (the result has the rack pose, no cap centres).
    RGB-only frames: the paper's design, Depth Anything V2 relative depth -> whole-frame CNN -> rows x cols
    probabilities (no pose)."""
    from cellsight.cells.tuberack.learned import predict_probabilities, slot_probabilities

    t0 = time.perf_counter()
    if frame.depth_m is not None and frame.valid_depth().mean() >= MIN_VALID_DEPTH:
        if not learned_available("slots"):
            return empty_result(rack, "error", "no learned slot model is installed (cellsight train occupancy)")
        pose = localize_rack(frame, rack, config.localize)
        t1 = time.perf_counter()
        if not pose.ok:
            res = empty_result(rack, "no_rack", pose.message, pose)
            res.method, res.timing_ms = "learned", {"localize": 1000 * (t1 - t0), "occupancy": 0.0}
            return res
        prob = slot_probabilities(frame, rack, pose.T_camera_rack)
        timing = {"localize": 1000 * (t1 - t0), "occupancy": 1000 * (time.perf_counter() - t1)}
    elif frame.rgb is not None:
        path = depth_model or os.environ.get(DEPTH_MODEL_ENV)
        if not path:
            return empty_result(rack, "error", "RGB-only frame: the learned method needs Depth Anything V2 "
                                f"(--depth-model PATH or ${DEPTH_MODEL_ENV})")
        if not learned_available("frame"):
            return empty_result(rack, "error", "no learned whole-frame model is installed "
                                "(cellsight train occupancy --design frame)")
        from cellsight.depth.depth_anything import DepthAnything

        depth = DepthAnything(Path(path)).relative_depth(frame.rgb)
        prob = predict_probabilities(depth, rack.rows, rack.cols, inverse=True)
        pose = None
        timing = {"localize": 0.0, "occupancy": 1000 * (time.perf_counter() - t0)}
    else:
        return empty_result(rack, "error", "frame has neither usable depth nor rgb")
    occ = prob > 0.5
    slots = [SlotResult(r, c, bool(occ[r, c]), float(max(prob[r, c], 1 - prob[r, c])))
             for r in range(rack.rows) for c in range(rack.cols)]
    return OccupancyResult("ok", rack.rows, rack.cols, occ, slots, pose, method="learned", timing_ms=timing)


def estimate_occupancy(frame: RGBDFrame, rack: RackModel, method: str = "auto",
                       config: OccupancyConfig = OccupancyConfig(),
                       depth_model: str | os.PathLike[str] | None = None) -> OccupancyResult:
    """Localise ``rack`` in ``frame`` and decide each slot.

    ``method``: geometric (needs depth); learned (the slot CNN on the localised rack; RGB-only frames: the
    whole-frame CNN through Depth Anything V2 given by ``depth_model``); auto = geometric when the frame has
    usable depth, learned otherwise.

    >>> result = estimate_occupancy(load_frame("scan/global"), RackModel.standard())  # doctest: +SKIP
    >>> result.occupancy.shape
    (5, 10)
    """
    if method not in METHODS:
        raise UsageError(f"unknown occupancy method {method!r}; choose one of {', '.join(METHODS)}")
    has_depth = frame.depth_m is not None and frame.valid_depth().mean() >= MIN_VALID_DEPTH
    if method == "learned" or (method == "auto" and not has_depth):
        return occupancy_learned(frame, rack, depth_model, config)
    if not has_depth:
        return empty_result(rack, "error", "geometric occupancy needs depth (frame has "
                            f"{0 if frame.depth_m is None else round(100 * frame.valid_depth().mean())} % valid)")
    res = occupancy_geometric(frame, rack, config)  # result.method names what ran: "geometric"
    return res


__all__ = ["METHODS", "estimate_occupancy", "learned_available", "occupancy_learned"]
