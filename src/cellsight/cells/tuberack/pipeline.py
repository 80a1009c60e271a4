"""The tube-rack cell's entry points: ``estimate_occupancy(frame, rack, method)``."""

from __future__ import annotations

from cellsight.cells.tuberack.occupancy import OccupancyConfig, OccupancyResult, empty_result, occupancy_geometric
from cellsight.core.errors import UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.core.rack import RackModel

METHODS = ("geometric", "learned", "auto")
#: Below this share of valid depth pixels the geometric method has too little to work with.
MIN_VALID_DEPTH = 0.2


def estimate_occupancy(frame: RGBDFrame, rack: RackModel, method: str = "auto",
                       config: OccupancyConfig = OccupancyConfig()) -> OccupancyResult:
    """Localise ``rack`` in ``frame`` and decide each slot. ``method``: geometric (needs depth), learned, or auto
    (geometric when the frame has usable depth, learned otherwise).

    >>> result = estimate_occupancy(load_frame("scan/global"), RackModel.standard())  # doctest: +SKIP
    >>> result.occupancy.shape
    (5, 10)
    """
    if method not in METHODS:
        raise UsageError(f"unknown occupancy method {method!r}; choose one of {', '.join(METHODS)}")
    has_depth = frame.depth_m is not None and frame.valid_depth().mean() >= MIN_VALID_DEPTH
    if method == "auto":
        method = "geometric" if has_depth else "learned"
    if method == "learned":
        res = empty_result(rack, "error", "the learned occupancy model is not available in this version "
                                          "(use --method geometric on a frame with depth)")
        res.method = "learned"
        return res
    if not has_depth:
        return empty_result(rack, "error", "geometric occupancy needs depth (frame has "
                            f"{0 if frame.depth_m is None else round(100 * frame.valid_depth().mean())} % valid)")
    return occupancy_geometric(frame, rack, config)
