"""RealSense and xArm adapters with the SDKs absent and with small fakes of their surface."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from cellsight.hw import HardwareError, MissingSDKError
from cellsight.hw.base import RackPlacement, pose_from_xyzrpy


@pytest.fixture
def no_sdks(monkeypatch):
    for name in ("pyrealsense2", "xarm", "xarm.wrapper"):
        monkeypatch.setitem(sys.modules, name, None)  # import raises ImportError


def test_missing_sdks_say_what_to_install(no_sdks, rack):
    from cellsight.hw.realsense import RealSenseCamera
    from cellsight.hw.xarm import XArm

    with pytest.raises(MissingSDKError, match=r"pip install 'cellsight\[realsense\]'"):
        RealSenseCamera()
    with pytest.raises(MissingSDKError, match=r"pip install 'cellsight\[xarm\]'"):
        XArm("192.168.1.185", RackPlacement(rack, np.eye(4)))


# --- a fake pyrealsense2 --------------------------------------------------------------------------------------

class _Intr:
    width, height, fx, fy, ppx, ppy, coeffs = 8, 6, 5.0, 5.5, 3.5, 2.5, [0.0] * 5


class _Frame:
    def __init__(self, data):
        self.data = data

    def get_data(self):
        return self.data

    def __bool__(self):
        return self.data is not None


class _FrameSet:
    def __init__(self, depth, color):
        self.depth, self.color = depth, color

    def get_depth_frame(self):
        return _Frame(self.depth)

    def get_color_frame(self):
        return _Frame(self.color)

    def get_timestamp(self):
        return 1234.5


def fake_realsense(presets=("Custom", "Default", "High Accuracy"), fail_start=False):
    rs = types.ModuleType("pyrealsense2")
    log = {"options": {}, "streams": [], "stopped": False, "aligned_to": None}
    rs.stream = types.SimpleNamespace(depth="depth", color="color")
    rs.format = types.SimpleNamespace(z16="z16", rgb8="rgb8")
    rs.option = types.SimpleNamespace(visual_preset="visual_preset")
    rs.camera_info = types.SimpleNamespace(serial_number="sn", name="name")
    depth = np.full((6, 8), 2500, np.uint16)
    depth[0, 0] = 0
    color = np.full((6, 8, 3), 90, np.uint8)

    class Sensor:
        def get_depth_scale(self):
            return 0.0001

        def supports(self, opt):
            return True

        def get_option_range(self, opt):
            return types.SimpleNamespace(min=0, max=len(presets) - 1)

        def get_option_value_description(self, opt, v):
            return presets[int(v)]

        def set_option(self, opt, v):
            log["options"][opt] = v

    class Device:
        def first_depth_sensor(self):
            return Sensor()

        def supports(self, f):
            return True

        def get_info(self, f):
            return {"sn": "123456", "name": "Intel RealSense D405"}[f]

    class Profile:
        def get_device(self):
            return Device()

        def get_stream(self, s):
            vsp = types.SimpleNamespace(get_intrinsics=lambda: _Intr())
            return types.SimpleNamespace(as_video_stream_profile=lambda: vsp)

    class Config:
        def enable_stream(self, *a):
            log["streams"].append(a)

        def enable_device(self, serial):
            log["serial"] = serial

    class Pipeline:
        def start(self, cfg):
            if fail_start:
                raise RuntimeError("Couldn't resolve requests")
            return Profile()

        def wait_for_frames(self, timeout_ms=5000):
            return _FrameSet(depth, color)

        def stop(self):
            log["stopped"] = True

    class Align:
        def __init__(self, to):
            log["aligned_to"] = to

        def process(self, frames):
            return frames

    rs.pipeline, rs.config, rs.align = Pipeline, Config, Align
    return rs, log


def test_realsense_capture_with_a_fake_sdk(monkeypatch, tmp_path):
    from cellsight.core.frame import load_frame, save_frame
    from cellsight.hw.realsense import RealSenseCamera

    rs, log = fake_realsense()
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cam = RealSenseCamera(serial="123456", width=8, height=6, preset="high accuracy")
    assert log["options"]["visual_preset"] == 2 and log["aligned_to"] == "color" and log["serial"] == "123456"
    assert ("depth", 8, 6, "z16", 30) in log["streams"]
    f = cam.capture()
    assert f.intrinsics.fx == 5.0 and f.depth_scale == 0.0001 and f.T_world_camera is None
    assert np.isnan(f.depth_m[0, 0]) and f.depth_m[1, 1] == pytest.approx(0.25)
    assert f.meta["device"] == "Intel RealSense D405" and f.meta["preset"] == "High Accuracy"
    back = load_frame(save_frame(f, tmp_path / "rec"))  # recorded frames read like simulated ones
    assert np.array_equal(np.isnan(back.depth_m), np.isnan(f.depth_m)) and back.depth_scale == 0.0001
    cam.close()
    assert log["stopped"]


def test_realsense_errors(monkeypatch):
    from cellsight.hw.realsense import RealSenseCamera

    rs, _ = fake_realsense()
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    with pytest.raises(HardwareError, match="no preset 'Max Range'; the device offers Custom, Default, High Acc"):
        RealSenseCamera(preset="Max Range")
    rs2, _ = fake_realsense(fail_start=True)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs2)
    with pytest.raises(HardwareError, match="cannot start"):
        RealSenseCamera()


def test_realsense_on_an_arm_reports_its_pose(monkeypatch):
    from cellsight.hw.realsense import RealSenseCamera

    rs, _ = fake_realsense()
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    T_base_tcp = pose_from_xyzrpy([300, 0, 300], [180, 0, 0])
    T_tc = pose_from_xyzrpy([0, 60, 0], [0, 0, 0])
    arm = types.SimpleNamespace(pose=lambda: T_base_tcp)
    f = RealSenseCamera(preset=None, arm=arm, T_tcp_camera=T_tc).capture()
    np.testing.assert_allclose(f.T_world_camera, T_base_tcp @ T_tc)


# --- a fake xarm.wrapper.XArmAPI ------------------------------------------------------------------------------

def fake_xarm(fail_on: str | None = None, code: int = 9):
    calls: list[tuple] = []

    class XArmAPI:
        connected = True
        error_code, warn_code = 0, 0

        def __init__(self, ip, is_radian=False):
            calls.append(("init", ip, is_radian))
            self._pos = [200.0, 0.0, 300.0, 180.0, 0.0, 0.0]

        def _ret(self, name, *a, **kw):
            calls.append((name, a, kw))
            if name == fail_on:
                self.error_code = 31
                return code
            return 0

        def clean_error(self):
            return self._ret("clean_error")

        def clean_warn(self):
            return self._ret("clean_warn")

        def motion_enable(self, enable=True):
            return self._ret("motion_enable", enable=enable)

        def set_mode(self, mode=0):
            return self._ret("set_mode", mode)

        def set_state(self, state=0):
            return self._ret("set_state", state=state)

        def get_position(self, is_radian=None):
            return 0, list(self._pos)

        def set_position(self, **kw):
            r = self._ret("set_position", **kw)
            if r == 0:
                self._pos = [kw[k] for k in ("x", "y", "z", "roll", "pitch", "yaw")]
            return r

        def open_lite6_gripper(self):
            return self._ret("open_lite6_gripper")

        def close_lite6_gripper(self):
            return self._ret("close_lite6_gripper")

        def disconnect(self):
            calls.append(("disconnect",))

    xarm = types.ModuleType("xarm")
    wrapper = types.ModuleType("xarm.wrapper")
    wrapper.XArmAPI = XArmAPI
    xarm.wrapper = wrapper
    return xarm, wrapper, calls


@pytest.fixture
def xarm_sdk(monkeypatch):
    def install(**kw):
        xarm, wrapper, calls = fake_xarm(**kw)
        monkeypatch.setitem(sys.modules, "xarm", xarm)
        monkeypatch.setitem(sys.modules, "xarm.wrapper", wrapper)
        return calls

    return install


def make_arm(rack, **kw):
    from cellsight.hw.xarm import XArm

    return XArm("10.0.0.7", RackPlacement(rack, pose_from_xyzrpy([300, 0, 0], [0, 0, 0])), gripper_s=0.0, **kw)


def test_xarm_pick_and_place(xarm_sdk, rack):
    calls = xarm_sdk()
    arm = make_arm(rack, speed_mm_s=400, max_speed_mm_s=200)
    assert [c[0] for c in calls[:6]] == ["init", "clean_error", "clean_warn", "motion_enable", "set_mode",
                                         "set_state"]
    assert calls[0] == ("init", "10.0.0.7", False)
    arm.pick((0, 0))
    moves = [c[2] for c in calls if c[0] == "set_position"]
    assert len(moves) == 3 and all(m["speed"] == 200 and m["wait"] and m["is_radian"] is False for m in moves)
    assert moves[1]["z"] < moves[0]["z"] == moves[2]["z"]  # approach, descend, lift
    assert moves[1]["x"] == pytest.approx(300 + 1000 * float(rack.slot_xy(0, 0)[0]))
    assert abs(abs(moves[1]["roll"]) - 180) < 1e-6  # tool pointing down
    names = [c[0] for c in calls]
    assert names.index("open_lite6_gripper") < names.index("close_lite6_gripper") and arm.holding() is True
    arm.place((1, 1))
    last = [c[2] for c in calls if c[0] == "set_position"][-1]
    assert arm.holding() is False and calls[-1][0] == "set_position"  # opened, then lifted
    np.testing.assert_allclose(arm.pose()[:3, 3] * 1000, [last["x"], last["y"], last["z"]])
    assert arm.motion_time(arm.pose()) == pytest.approx(arm.model.settle_s)
    arm.close()
    assert calls[-1] == ("disconnect",)


def test_xarm_error_code_stops_the_arm(xarm_sdk, rack):
    calls = xarm_sdk(fail_on="set_position")
    arm = make_arm(rack)
    with pytest.raises(HardwareError, match=r"set_position returned code 9 \(controller error 31"):
        arm.pick((0, 0))
    assert calls[-1][0] == "set_state" and calls[-1][2] == {"state": 4}  # stopped


def test_xarm_refuses_low_moves_and_connect_errors(xarm_sdk, rack):
    calls = xarm_sdk()
    arm = make_arm(rack, z_min_mm=100)
    with pytest.raises(HardwareError, match="below z_min_mm"):
        arm.move_to(pose_from_xyzrpy([300, 0, 50], [180, 0, 0]))
    assert not any(c[0] == "set_position" for c in calls)
    xarm_sdk(fail_on="motion_enable")
    with pytest.raises(HardwareError, match="motion_enable returned code 9"):
        make_arm(rack)
