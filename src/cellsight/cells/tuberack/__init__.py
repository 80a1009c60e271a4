"""Tube-rack cell: localise a rack, estimate slot occupancy (and, later, recognise tube types)."""

from cellsight.cells.tuberack.localize import LocalizeConfig, RackPose, localize_rack
from cellsight.cells.tuberack.occupancy import OccupancyConfig, OccupancyResult, SlotResult, occupancy_geometric
from cellsight.cells.tuberack.overlay import draw_occupancy
from cellsight.cells.tuberack.pipeline import METHODS, estimate_occupancy
from cellsight.core.rack import RackModel

__all__ = [
    "METHODS", "LocalizeConfig", "OccupancyConfig", "OccupancyResult", "RackModel", "RackPose", "SlotResult",
    "draw_occupancy", "estimate_occupancy", "localize_rack", "occupancy_geometric",
]
