"""The simulated active scan: planned views cover every tube and take far less robot motion than raster."""

from __future__ import annotations

import json

import numpy as np

from cellsight.cells.tuberack.active import simulated_scan
from cellsight.cells.tuberack.analyze import analyze_scan
from cellsight.cli.main import main
from cellsight.core.rack import RackModel
from cellsight.sim.scenes.tuberack import TubeRackConfig


def test_planned_scan_is_analysable_and_faster_than_raster(tmp_path):
    cfg = TubeRackConfig(tubes=(30, 30), types=(2, 3))
    planned = simulated_scan(tmp_path / "p", 21, 0, cfg, planner="planned")
    raster = simulated_scan(tmp_path / "r", 21, 0, cfg, planner="raster")
    assert planned["status"] == raster["status"] == "ok"
    assert planned["views"] < raster["views"] and planned["motion_s"] <= 0.5 * raster["motion_s"]
    assert len(list((tmp_path / "p" / "local").iterdir())) == planned["views"]
    res = analyze_scan(tmp_path / "p", RackModel.standard(), None)
    gt = np.array(json.loads((tmp_path / "p" / "gt.json").read_text())["occupancy"], bool)
    assert (np.array(res["occupancy"], bool) == gt).mean() >= 0.98
    assert res["caps_found"] >= 0.95 * gt.sum()  # every tube's cap is read from some planned view


def test_cli_needs_sim(tmp_path, capsys):
    assert main(["tuberack", "scan", "--out", str(tmp_path / "s")]) == 2
    assert "--sim" in capsys.readouterr().err
