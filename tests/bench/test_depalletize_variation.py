"""`bench depalletize` / `bench masknet` rows per pallet variation: options, both rows and their gap."""

from __future__ import annotations

import pytest

from cellsight.bench import depalletize as bd
from cellsight.bench import masknet as bm
from cellsight.cli.main import main


@pytest.mark.parametrize("cmd", ["depalletize", "masknet"])
def test_bad_variation_is_a_usage_error(cmd, tmp_path, capsys):
    assert main(["bench", cmd, "--quick", "--variation", "wild", "--out", str(tmp_path)]) == 2
    assert "--variation must be one of" in capsys.readouterr().err


def test_tiny_depalletize_run_returns_both_rows(tmp_path):
    s = bd.run_rows("both", out_dir=tmp_path, pallets=1, layers=1, lengths=("short",), image_scale=0.25)
    assert set(s["rows"]) == {"default", "shifted"} and s["rows"]["shifted"]["variation"] == "shifted"
    for row in s["rows"].values():
        assert row["segmentation"]["frames"] == 2 and 0 <= row["segmentation"]["first5_uncovered_rate"] <= 1
    assert set(s["gap"]) == set(bd.headline(s["rows"]["default"]))
    assert (tmp_path / "shifted" / "summary.json").is_file() and (tmp_path / "summary.json").is_file()


def test_tiny_masknet_run_returns_both_rows(tmp_path):
    s = bm.run_rows("both", out_dir=tmp_path, pallets=1, fps=False)
    assert set(s["rows"]) == {"default", "shifted"}
    assert s["rows"]["shifted"]["frames"] == 2 and (tmp_path / "pallets-shifted" / "sim.json").is_file()
    assert set(s["gap"]) == {"masknet", "depth"}
    assert s["gap"]["depth"]["f1"] == pytest.approx(s["rows"]["shifted"]["models"]["depth"]["f1"]
                                                     - s["rows"]["default"]["models"]["depth"]["f1"], abs=1e-3)
