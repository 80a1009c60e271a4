"""``cellsight sim pallet`` and ``cellsight depalletize plan|run``: outputs, schema, exit codes, one-line errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.calib.points import calibrate_points
from cellsight.cli.main import main
from cellsight.core.rle import decode_mask


@pytest.fixture(scope="module")
def pallet(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli_pallet")
    assert main(["-q", "sim", "pallet", "--n", "1", "--seed", "7400", "--out", str(out), "--layers", "2",
                 "--top", "5", "--scale", "0.5"]) == 0
    return out / "pallet_00000"


@pytest.fixture(scope="module")
def handeye(pallet, tmp_path_factory) -> Path:
    """A T.json written the way `cellsight calibrate points` writes it, for station0's true transform."""
    T = np.array(json.loads((pallet / "gt.json").read_text())["views"]["station0"]["T_robot_camera"])
    P = np.random.default_rng(0).uniform(-0.4, 0.4, (8, 3)) + [0, 0, 0.9]
    path = tmp_path_factory.mktemp("cli_he") / "T.json"
    path.write_text(json.dumps(calibrate_points(P, P @ T[:3, :3].T + T[:3, 3]).to_json()))
    return path


def run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def error_lines(out: str, err: str) -> list[str]:
    return [ln for ln in (out + err).splitlines() if ln.startswith("error:")]


def test_sim_pallet_writes_frames_and_gt(pallet):
    gt = json.loads((pallet / "gt.json").read_text())
    assert gt["layers"] == 2 and len(gt["parts"]) == 21
    for st in ("station0", "station1"):
        for f in ("rgb.png", "depth.png", "camera.json", "instances.png", "classes.png", "meta.json"):
            assert (pallet / st / f).is_file()


def test_plan_json_schema_overlay_and_robot_frame(pallet, handeye, tmp_path, capsys):
    out, png = tmp_path / "plan.json", tmp_path / "o.png"
    rc, so, se = run(capsys, ["depalletize", "plan", str(pallet / "station0"), "--handeye", str(handeye),
                              "--out", str(out), "--overlay", str(png)])
    assert rc == 0, so + se
    d = json.loads(out.read_text())
    assert d["status"] == "ok" and d["pick_order"] and set(d["pick_order"]) <= {i["id"] for i in d["instances"]}
    T = np.array(json.loads(handeye.read_text())["T_robot_camera"])
    gt = json.loads((pallet / "gt.json").read_text())
    truth = [np.array(p["grasp_world_m"]) for p in gt["parts"]]
    T_wr = np.array(gt["T_world_robot"])
    for inst in d["instances"]:
        assert {"id", "mask", "score", "center_px", "angle_deg", "grasp_camera_m", "grasp_robot_m"} <= set(inst)
        assert inst["mask"]["size"] == [480, 640] and isinstance(inst["mask"]["counts"], str)
        assert decode_mask(inst["mask"]).sum() > 1000
        if inst["id"] in d["pick_order"]:
            g_r = np.array(inst["grasp_robot_m"])
            np.testing.assert_allclose(g_r, T[:3, :3] @ inst["grasp_camera_m"] + T[:3, 3], atol=1e-4)
            g_w = T_wr[:3, :3] @ g_r + T_wr[:3, 3]
            assert min(np.linalg.norm(g_w - t) for t in truth) < 0.006  # within 6 mm of a true grasp point
    img = cv2.imread(str(png))
    assert img is not None and img.shape == (480, 640, 3)
    assert "pickable" in so


def test_plan_without_handeye_has_no_robot_frame(pallet, tmp_path, capsys):
    out = tmp_path / "plan.json"
    rc, so, se = run(capsys, ["depalletize", "plan", str(pallet / "station1"), "--out", str(out),
                              "--part-length-mm", "650"])
    assert rc == 0, so + se
    d = json.loads(out.read_text())
    assert d["instances"] and all(i["grasp_robot_m"] is None for i in d["instances"])


def test_plan_on_an_empty_pallet_is_no_parts_and_empty(tmp_path, capsys):
    """Issue 24: no product in view is status no_parts, an empty pick order and exit 0."""
    assert main(["-q", "sim", "pallet", "--out", str(tmp_path / "e"), "--layers", "0", "--top", "0",
                 "--scale", "0.5"]) == 0
    out = tmp_path / "plan.json"
    rc, so, se = run(capsys, ["depalletize", "plan", str(tmp_path / "e" / "pallet_00000" / "station0"),
                              "--out", str(out)])
    assert rc == 0 and json.loads(out.read_text()) == {**json.loads(out.read_text()), "status": "no_parts",
                                                       "instances": [], "pick_order": []}
    assert "no_parts" in so


def one_error(capsys, argv: list[str], code: int = 3) -> str:
    rc, so, se = run(capsys, argv)
    lines = error_lines(so, se)
    assert rc == code and len(lines) == 1, so + se
    return lines[0]


def test_bad_inputs_exit_3_with_one_line(pallet, handeye, tmp_path, capsys):
    plan = ["depalletize", "plan"]
    assert "nowhere" in one_error(capsys, [*plan, str(tmp_path / "nowhere"), "--out", str(tmp_path / "p.json")])
    nan_frame = tmp_path / "nan"
    shutil.copytree(pallet / "station0", nan_frame)
    cv2.imwrite(str(nan_frame / "depth.png"), np.zeros((480, 640), np.uint16))
    assert "depth" in one_error(capsys, [*plan, str(nan_frame), "--out", str(tmp_path / "p.json")])
    rgb_only = tmp_path / "rgb_only"
    shutil.copytree(pallet / "station0", rgb_only)
    (rgb_only / "depth.png").unlink()
    assert "depth" in one_error(capsys, [*plan, str(rgb_only), "--out", str(tmp_path / "p.json")])
    bad = tmp_path / "T.json"
    for text in ("not json", '{"T_robot_camera": [[1, 2], [3, 4]]}', "{}"):
        bad.write_text(text)
        assert "T.json" in one_error(capsys, [*plan, str(pallet / "station0"), "--handeye", str(bad),
                                              "--out", str(tmp_path / "p.json")])
    assert "missing.json" in one_error(capsys, [*plan, str(pallet / "station0"), "--handeye",
                                                str(tmp_path / "missing.json"), "--out", str(tmp_path / "p.json")])


def test_usage_errors_exit_2(tmp_path, capsys):
    assert "--sim" in one_error(capsys, ["depalletize", "run", "--out", str(tmp_path)], 2)
    assert "--length" in one_error(capsys, ["depalletize", "run", "--sim", "--length", "huge", "--out",
                                            str(tmp_path)], 2)
    assert "--layers" in one_error(capsys, ["sim", "pallet", "--out", str(tmp_path), "--layers", "x"], 2)


def test_run_sim_writes_picks_and_summary(tmp_path, capsys):
    out = tmp_path / "run"
    rc, so, se = run(capsys, ["depalletize", "run", "--sim", "--pallets", "1", "--seed", "7401", "--layers", "1",
                              "--top", "3", "--scale", "0.5", "--out", str(out)])
    assert rc == 0, so + se
    lines = [json.loads(ln) for ln in (out / "picks.jsonl").read_text().splitlines()]
    s = json.loads((out / "summary.json").read_text())
    assert len(lines) == 3 and all(r["success"] for r in lines)
    assert s["success_rate"] == 1.0 and s["picks"] == 3 and s["failures"] == 0 and s["halted"] is False
    assert set(s["grasp_err_mm"]) >= {"mean", "max", "std"} and s["missed"] == 0
    assert "3 picks" in so and "pallet emptied" in so


def test_run_sim_halt_is_reported(tmp_path, capsys):
    out = tmp_path / "run"
    rc, so, se = run(capsys, ["depalletize", "run", "--sim", "--seed", "7402", "--layers", "1", "--top", "3",
                              "--scale", "0.5", "--calib-error-mm", "20", "--out", str(out)])
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["halted"] is True and s["failures"] == 5 and "HALTED" in so


def test_bench_command_is_registered(capsys):
    rc, so, se = run(capsys, ["bench", "depalletize", "--help"])
    assert rc == 0 and "--quick" in so
