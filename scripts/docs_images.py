"""Regenerate the simulator pictures in docs/ (rgb + colourised depth of a global and a local view).

Usage: .venv/bin/python scripts/docs_images.py [OUT_DIR=docs/img]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from cellsight.core.frame import load_frame
from cellsight.sim.scenes.tuberack import TubeRackConfig, write_tuberack_scan


def colourise(depth_m: np.ndarray) -> np.ndarray:
    v = np.isfinite(depth_m)
    lo, hi = np.percentile(depth_m[v], [1, 99])
    x = np.clip((depth_m - lo) / max(hi - lo, 1e-6), 0, 1)
    c = cv2.applyColorMap((255 * (1 - np.nan_to_num(x))).astype(np.uint8), cv2.COLORMAP_TURBO)
    c[~v] = 0
    return c


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        scan = write_tuberack_scan(Path(tmp) / "scan", seed=7, index=0,
                                   config=TubeRackConfig(tubes=(30, 30), types=(4, 4)), local_views=True)
        views = {"global": scan / "global", "local": sorted((scan / "local").iterdir())[0]}
        for name, path in views.items():
            f = load_frame(path)
            pair = np.hstack([cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR), colourise(f.depth_m)])
            cv2.imwrite(str(out / f"sim_tuberack_{name}.png"), pair)
            print(f"wrote {out / f'sim_tuberack_{name}.png'} ({path.name})")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/img"))
