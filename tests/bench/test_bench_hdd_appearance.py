"""``--appearance classic|shifted|both`` of ``bench disassembly-parts`` / ``disassembly-screws`` (issue #22 item 5):
the option parses, a bad one is a usage error, and a tiny run with ``both`` returns the two rows and the gap."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cellsight.bench import disassembly_parts, disassembly_screws
from cellsight.bench.hdd_appearance import appearance_gap, appearance_lines, check_appearance, scenes_dir
from cellsight.cli.main import main
from cellsight.core.errors import UsageError


def test_check_and_gap():
    for a in ("classic", "shifted", "both"):
        assert check_appearance(a) == a
    with pytest.raises(UsageError, match="--appearance must be one of classic, shifted, both"):
        check_appearance("randomised")
    assert appearance_gap({"classic": 80.0, "shifted": 60.0}) == {"drop": 20.0, "relative_drop": 0.25}
    assert appearance_gap({"classic": None, "shifted": 1.0}) == {"drop": None, "relative_drop": None}
    assert scenes_dir(Path("o"), "classic") == Path("o/scenes")
    assert scenes_dir(Path("o"), "shifted") == Path("o/scenes_shifted")


@pytest.mark.parametrize("bench", ["disassembly-parts", "disassembly-screws"])
def test_bad_appearance_exits_2(tmp_path, capsys, bench):
    rc = main(["bench", bench, "--quick", "--appearance", "sunny", "--out", str(tmp_path)])
    e = capsys.readouterr().err
    assert rc == 2 and "--appearance must be one of" in e and "Traceback" not in e


class Oracle:
    """Segments a bench frame from its ground truth (the same in every appearance: read from the classic drives)."""

    def __init__(self, root: Path):
        self.root = root

    def segment(self, frame):
        from cellsight.core.classes import HDD_PARTS
        from cellsight.core.instances import Instances, masks_to_boxes
        from cellsight.io.labelled import load_sample

        s = load_sample(self.root / "scenes" / f"drive_{frame.meta['scene_index']:05d}" / "top", HDD_PARTS.class_map)
        return Instances(masks_to_boxes(s.masks), masks=s.masks, scores=np.full(len(s.masks), 0.9, np.float32),
                         class_ids=s.class_ids)


def test_parts_bench_both_rows(tmp_path):
    out = tmp_path / "parts"
    s = disassembly_parts.run(out, None, "rgb", drives=2, image_size=(128, 96), segmenter=Oracle(out),
                              appearance="both")
    assert s["appearance"] == "both" and set(s["by_appearance"]) == {"classic", "shifted"}
    assert s["mask_ap_in_distribution"] == s["mask_ap_shifted"] == 100.0  # the oracle ignores the pixels
    assert s["appearance_gap"] == {"drop": 0.0, "relative_drop": 0.0}
    gts = [json.loads((scenes_dir(out, a) / "drive_00001" / "gt.json").read_text()) for a in ("classic", "shifted")]
    assert gts[1].pop("appearance")["name"] == "shifted" and gts[0] == gts[1]
    lines = appearance_lines(s, "mask_ap", "mask AP")
    assert lines[1].startswith("classic") and lines[2].startswith("shifted") and "relative drop 0.0 %" in lines[3]


def test_screws_bench_both_rows(tmp_path):
    s = disassembly_screws.run(tmp_path / "screws", n=1, appearance="both")
    rows = s["by_appearance"]
    assert s["appearance"] == "both" and set(rows) == {"classic", "shifted"}
    assert s["ap50_in_distribution"] == rows["classic"]["ap50"] and s["ap50_shifted"] == rows["shifted"]["ap50"]
    assert rows["classic"]["gt_screws"] == rows["shifted"]["gt_screws"] > 0
    assert set(s["appearance_gap"]) == {"drop", "relative_drop"}
    assert (tmp_path / "screws" / "scenes_shifted" / "scene_00000" / "top" / "rgb.png").is_file()
