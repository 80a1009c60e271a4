"""cellsight: eyes for robot work cells, from RGB-D frames to robot-ready facts."""

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import CellsightError, ConfigError, InputError, NoDataError, UsageError
from cellsight.core.frame import RGBDFrame, load_frame, save_frame
from cellsight.core.instances import Instances

__version__ = "0.1.0"

__all__ = [
    "CameraIntrinsics",
    "CellsightError",
    "ConfigError",
    "InputError",
    "Instances",
    "NoDataError",
    "RGBDFrame",
    "UsageError",
    "__version__",
    "load_frame",
    "save_frame",
]


def __getattr__(name: str):  # lazy cell namespaces: cellsight.tuberack.estimate_occupancy(...)
    if name == "tuberack":
        from cellsight.cells import tuberack

        return tuberack
    raise AttributeError(f"module 'cellsight' has no attribute {name!r}")
