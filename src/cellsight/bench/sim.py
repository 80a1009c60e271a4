"""``cellsight bench sim``: simulator speed (frames/s for a 640x480 global view of a full rack)."""

from __future__ import annotations

import platform
import time
from dataclasses import replace
from typing import Any

import numpy as np


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def bench_sim(frames: int = 20, runs: int = 3, sensor: str = "d405", seed: int = 0) -> dict[str, Any]:
    """Median over ``runs`` of the mean time per frame for ``frames`` renders (RGB + sensor depth + labels) of a
    full 5x10 rack. Also times the ray cast alone and the scene build + BVH, and a depth+labels-only render."""
    import os

    from cellsight.sim.capture import capture
    from cellsight.sim.render import Renderer
    from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene
    from cellsight.sim.sensors import get_sensor

    cfg = TubeRackConfig(tubes=(50, 50), sensor=sensor)
    t0 = time.perf_counter()
    trs = make_tuberack_scene(seed, 0, cfg)
    renderer = Renderer(trs.scene)
    build_s = time.perf_counter() - t0
    view = trs.global_view()
    sens = get_sensor(sensor)
    rng = np.random.default_rng(seed)
    capture(renderer, view, sens, cfg.render, rng)  # warm-up
    modes = {
        "full": cfg.render,
        "no_shadows": replace(cfg.render, shadows=False),
        "depth_labels_only": replace(cfg.render, rgb=False, shadows=False),
    }
    out: dict[str, Any] = {}
    for name, rc in modes.items():
        per_run = []
        for _ in range(runs):
            t = time.perf_counter()
            for _ in range(frames):
                capture(renderer, view, sens, rc, rng)
            per_run.append((time.perf_counter() - t) / frames)
        med = float(np.median(per_run))
        out[name] = {"ms_per_frame": round(1000 * med, 2), "fps": round(1 / med, 2),
                     "runs_ms": [round(1000 * x, 2) for x in per_run]}
    return {
        "benchmark": "sim",
        "fps": out["full"]["fps"],
        "ms_per_frame": out["full"]["ms_per_frame"],
        "modes": out,
        "scene_build_s": round(build_s, 3),
        "triangles": int(sum(len(b.mesh.triangles) for b in trs.scene.bodies)),
        "resolution": [view.intrinsics.width, view.intrinsics.height],
        "sensor": sensor,
        "frames_per_run": frames,
        "runs": runs,
        "machine": {"cpu": cpu_name(), "cores": os.cpu_count(), "python": platform.python_version()},
        "date": time.strftime("%Y-%m-%d"),
        "target_fps": 20.0,
    }
