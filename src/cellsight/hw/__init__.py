"""Hardware interfaces and their implementations: ``Camera`` / ``Arm`` protocols (base.py), the simulated cell
(sim.py), Intel RealSense (realsense.py, extra ``realsense``) and UFACTORY xArm / Lite 6 (xarm.py, extra ``xarm``)
adapters, imported lazily; the rearrangement collection loop (collect.py) and rack states (state.py)."""

from cellsight.hw.base import Arm, Camera, HardwareError, MissingSDKError, RackPlacement
from cellsight.hw.state import RackState, load_state, save_state

__all__ = ["Arm", "Camera", "HardwareError", "MissingSDKError", "RackPlacement", "RackState", "load_state",
           "save_state"]
