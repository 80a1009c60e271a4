"""``cellsight collect rearrange / random-state`` and ``cellsight record``: layout, resume, one-line errors."""

from __future__ import annotations

import json

import pytest

from cellsight.cli.main import main
from cellsight.hw import HardwareError


@pytest.fixture
def state(tmp_path):
    p = tmp_path / "state.json"
    assert main(["collect", "random-state", "--tubes", "6", "--seed", "2", "--out", str(p)]) == 0
    return p


def collect(state, out, *extra):
    return main(["-q", "collect", "rearrange", "--initial", str(state), "--steps", "2", "--out", str(out),
                 "--seed", "2", "--depth-only", *extra])


def test_collect_then_analyse_a_recorded_frame(state, tmp_path, capsys):
    out = tmp_path / "ds"
    assert collect(state, out) == 0
    frames = sorted((out / "frames").iterdir())
    assert [f.name for f in frames] == ["000000", "000001", "000002"]
    for f in frames:
        gt = json.loads((f / "gt.json").read_text())
        assert gt["occupancy"] == json.loads((f / "meta.json").read_text())["sim"]["occupancy"]
    assert main(["tuberack", "occupancy", str(frames[-1]), "--out", str(tmp_path / "occ.json")]) == 0
    occ = json.loads((tmp_path / "occ.json").read_text())["occupancy"]
    assert [[int(x) for x in r] for r in occ] == json.loads((frames[-1] / "gt.json").read_text())["occupancy"]


def test_arm_error_exits_4_and_the_rerun_resumes(state, tmp_path, capsys, monkeypatch):
    from cellsight.hw.sim import SimArm

    real_place = SimArm.place

    def broken(self, slot):
        raise HardwareError("gripper fault")

    monkeypatch.setattr(SimArm, "place", broken)
    out = tmp_path / "ds"
    assert collect(state, out) == 4
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: step 0: place at") and "rerun the same command" in err and "\n" not in err
    monkeypatch.setattr(SimArm, "place", real_place)
    assert collect(state, out) == 0  # the tube is in the gripper: only the place is repeated
    assert len(list((out / "frames").iterdir())) == 3
    gts = [json.loads((f / "gt.json").read_text()) for f in sorted((out / "frames").iterdir())]
    metas = [json.loads((f / "meta.json").read_text())["sim"] for f in sorted((out / "frames").iterdir())]
    assert [g["occupancy"] for g in gts] == [m["occupancy"] for m in metas]


@pytest.mark.parametrize("argv, code, fragment", [
    (["--camera", "sim", "--arm", "xarm"], 2, "simulated camera only sees"),
    (["--camera", "kinect"], 2, "real hardware needs --cell"),
    (["--sim-setting", "moon"], 2, "unknown simulated setting"),
])
def test_usage_errors(state, tmp_path, capsys, argv, code, fragment):
    assert collect(state, tmp_path / "ds", *argv) == code
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err


def test_missing_state_and_changed_settings(state, tmp_path, capsys):
    assert collect(tmp_path / "none.json", tmp_path / "ds") == 3
    assert "no such state file" in capsys.readouterr().err
    assert collect(state, tmp_path / "ds2") == 0
    assert main(["-q", "collect", "rearrange", "--initial", str(state), "--steps", "2", "--out",
                 str(tmp_path / "ds2"), "--seed", "9", "--depth-only"]) == 2
    assert "collected with seed = 2, not 9" in capsys.readouterr().err


def test_real_hardware_without_sdks(state, tmp_path, capsys, monkeypatch):
    import sys

    for name in ("pyrealsense2", "xarm", "xarm.wrapper"):
        monkeypatch.setitem(sys.modules, name, None)
    cell = tmp_path / "cell.yaml"
    cell.write_text("xarm: {ip: 10.0.0.7}\nrack_pose_mm_deg: [300, 0, 0, 0, 0, 0]\n"
                    "capture_pose_mm_deg: [300, -60, 330, 180, 0, 0]\n")
    code = collect(state, tmp_path / "ds", "--camera", "realsense", "--arm", "xarm", "--cell", str(cell))
    err = capsys.readouterr().err
    assert code == 2 and "pip install 'cellsight[xarm]'" in err and "Traceback" not in err
    assert main(["record", "--camera", "realsense", "--out", str(tmp_path / "rec")]) == 2
    assert "pip install 'cellsight[realsense]'" in capsys.readouterr().err


def test_record_sim(tmp_path):
    out = tmp_path / "rec"
    assert main(["-q", "record", "--camera", "sim", "--n", "2", "--seed", "1", "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"000000", "000001", "rack.yaml", "record.json"}
    assert main(["-q", "info", str(out / "000001")]) == 0


@pytest.mark.parametrize("args, needle", [(["--design", "bogus"], "--design"),
                                          (["--design", "frame", "--finetune", "x"], "slot model")])
def test_train_occupancy_bad_design_is_a_usage_error(args, needle, tmp_path, capsys):
    pytest.importorskip("torch")
    rc = main(["train", "occupancy", "--out", str(tmp_path / "m"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0]
