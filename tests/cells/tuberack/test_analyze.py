"""The tube-rack analysis loop: occupancy -> caps in local views -> features -> open-set types -> library."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.cells.tuberack.analyze import analyze_scan
from cellsight.cli.main import main
from cellsight.core.rack import RackModel
from cellsight.recognize.library import TypeLibrary
from cellsight.sim.scenes.tuberack import TubeRackConfig, write_tuberack_scan

A = ("edta_lavender_13x75", "urine_yellow_16x75")
B = A + ("citrate_blue_13x75",)


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("analyze")
    ca = TubeRackConfig(tubes=(12, 12), types=(2, 2), type_names=A)
    cb = TubeRackConfig(tubes=(14, 14), types=(3, 3), type_names=B)
    a = write_tuberack_scan(root / "a", 6060, 0, ca, local_views=True)
    b = write_tuberack_scan(root / "b", 6060, 1, cb, local_views=True)
    return a, b


def _types(res, gt):
    return {(s["row"], s["col"]): (s.get("type_id"), s.get("new_type"), gt["types"][s["row"]][s["col"]])
            for s in res["slots"] if s["occupied"]}


def test_two_scans_grow_the_library(scans, tmp_path):
    rack = RackModel.standard()
    a, b = scans
    with TypeLibrary(tmp_path / "lib.sqlite") as lib:
        ra = analyze_scan(a, rack, lib)
        ga = json.loads((a / "gt.json").read_text())
        ta = _types(ra, ga)
        assert ra["status"] == "ok" and ra["caps_found"] == len(ta) == 12
        assert all(new for _, new, _ in ta.values())  # a fresh library: every type is new
        first = {tid for tid, _, _ in ta.values()}
        # No type mixes the two true types.
        for tid in first:
            assert len({t for i, _, t in ta.values() if i == tid}) == 1
        rb = analyze_scan(b, rack, lib)
        tb = _types(rb, json.loads((b / "gt.json").read_text()))
        known = [(tid, t) for tid, _, t in tb.values() if t in A]
        assert np.mean([tid in first for tid, _ in known]) >= 0.8  # measured 6/8 (a yellow cap split off once)
        new_type = [(tid, new) for tid, new, t in tb.values() if t == B[2]]
        assert new_type and all(new and tid not in first for tid, new in new_type)  # the added type is new
        for s in rb["slots"]:
            if s["occupied"]:
                assert {"cap_diameter_mm", "type_id", "type_name", "new_type"} <= set(s)
                assert 13.5 < s["cap_diameter_mm"] < 19.5
    # The registration is off by default: neither scan was corrected, and the result says so.
    for r in (ra, rb):
        assert r["colour_correction"] == {"applied": False, "log_rg_bg_lightness": [0.0, 0.0, 0.0]}


def test_global_view_only_and_cli(scans, tmp_path, capsys):
    a, _ = scans
    res = analyze_scan(a / "global", RackModel.standard(), None)
    assert res["status"] == "ok" and res["local_views"] == 0 and res["caps_found"] >= 10
    out = tmp_path / "r.json"
    assert main(["tuberack", "analyze", str(a), "--library", str(tmp_path / "l.sqlite"), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["caps_found"] == 12 and "new type ids" in capsys.readouterr().out
    assert main(["tuberack", "analyze", str(tmp_path / "missing")]) == 3


def test_a_failed_scan_neither_creates_nor_changes_a_library(scans, table_only_frame, tmp_path):
    """Issue 23: no rack in the global view -> non-ok status, and the library (a path or an open one) is not
    touched: a missing file stays missing, an existing one keeps every byte."""
    from cellsight.core.frame import save_frame

    bad = tmp_path / "no_rack"
    save_frame(table_only_frame, bad / "global")
    missing = tmp_path / "new" / "lib.sqlite"
    res = analyze_scan(bad, RackModel.standard(), missing)
    assert res["status"] == "no_rack" and res["message"] and not any(map(any, res["occupancy"]))
    assert not missing.exists()
    lib = tmp_path / "lib.sqlite"
    good = analyze_scan(scans[0] / "global", RackModel.standard(), lib)
    assert good["status"] == "ok" and lib.is_file()
    before = lib.read_bytes()
    assert analyze_scan(bad, RackModel.standard(), lib)["status"] == "no_rack"
    assert lib.read_bytes() == before
    # An open library (opening one stamps its header, so compare its content): no type, no observation added.
    with TypeLibrary(lib) as open_lib:
        content = [(t.id, t.n_obs, t.prototype.tobytes()) for t in open_lib.types()]
        assert analyze_scan(bad, RackModel.standard(), open_lib)["status"] == "no_rack"
        assert [(t.id, t.n_obs, t.prototype.tobytes()) for t in open_lib.types()] == content
