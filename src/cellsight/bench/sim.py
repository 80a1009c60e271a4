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


def _modes(render: Any) -> dict[str, Any]:
    return {
        "full": render,
        "no_shadows": replace(render, shadows=False),
        "depth_labels_only": replace(render, rgb=False, shadows=False),
    }


def sim_run(job: tuple[int, int, str, int]) -> dict[str, Any]:
    """One run of ``bench sim`` (a job: a worker process or Ray task builds its own scene): (seed, run, sensor,
    frames) -> scene build + BVH seconds, mean seconds per frame for each render mode, triangle count, resolution,
    host. Every run renders the same scene (scene 0 of ``seed``); the sensor noise is seeded from (seed, run)."""
    from cellsight.sim.capture import capture
    from cellsight.sim.render import Renderer
    from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene
    from cellsight.sim.sensors import get_sensor

    seed, run, sensor, frames = job
    cfg = TubeRackConfig(tubes=(50, 50), sensor=sensor)
    t0 = time.perf_counter()
    trs = make_tuberack_scene(seed, 0, cfg)
    renderer = Renderer(trs.scene)
    build_s = time.perf_counter() - t0
    view, sens = trs.global_view(), get_sensor(sensor)
    rng = np.random.default_rng([seed, run])
    capture(renderer, view, sens, cfg.render, rng)  # warm-up
    per_frame = {}
    for name, rc in _modes(cfg.render).items():
        t = time.perf_counter()
        for _ in range(frames):
            capture(renderer, view, sens, rc, rng)
        per_frame[name] = (time.perf_counter() - t) / frames
    return {"build_s": build_s, "s_per_frame": per_frame, "host": platform.node(),
            "triangles": int(sum(len(b.mesh.triangles) for b in trs.scene.bodies)),
            "resolution": [view.intrinsics.width, view.intrinsics.height]}


def bench_sim(frames: int = 20, runs: int = 3, sensor: str = "d405", seed: int = 0, workers: int = 1,
              ray: str | None = None, on_done: Any = None) -> dict[str, Any]:
    """Median over ``runs`` of the mean time per frame for ``frames`` renders (RGB + sensor depth + labels) of a
    full 5x10 rack. Also times the ray cast alone and the scene build + BVH, and a depth+labels-only render.
    The runs are jobs (``cellsight.dist.jobs.map_jobs``): one after the other here by default, or ``workers``
    at a time in processes / as Ray tasks (``ray``: local or a cluster address), each timing its own scene;
    ``parallel`` gives the frames rendered (warm-ups included) per second of wall time over all of them, scene
    builds included, the Ray start not."""
    import os
    from contextlib import nullcontext

    from cellsight.dist.jobs import map_jobs, ray_session

    with ray_session(ray, workers) if ray is not None else nullcontext():  # started before the clock starts
        t0 = time.perf_counter()
        res = map_jobs(sim_run, [(seed, r, sensor, frames) for r in range(runs)], workers=workers, ray=ray,
                       on_done=on_done)
        wall_s = time.perf_counter() - t0
    out: dict[str, Any] = {}
    for name in res[0]["s_per_frame"]:
        per_run = [r["s_per_frame"][name] for r in res]
        med = float(np.median(per_run))
        out[name] = {"ms_per_frame": round(1000 * med, 2), "fps": round(1 / med, 2),
                     "runs_ms": [round(1000 * x, 2) for x in per_run]}
    return {
        "benchmark": "sim",
        "fps": out["full"]["fps"],
        "ms_per_frame": out["full"]["ms_per_frame"],
        "modes": out,
        "scene_build_s": round(float(np.median([r["build_s"] for r in res])), 3),
        "triangles": res[0]["triangles"],
        "resolution": res[0]["resolution"],
        "sensor": sensor,
        "frames_per_run": frames,
        "runs": runs,
        "parallel": {"workers": workers, "ray": ray, "hosts": sorted({r["host"] for r in res}),
                     "wall_s": round(wall_s, 2),
                     "frames_per_s": round(runs * (frames * len(out) + 1) / wall_s, 2)},
        "machine": {"cpu": cpu_name(), "cores": os.cpu_count(), "python": platform.python_version()},
        "date": time.strftime("%Y-%m-%d"),
        "target_fps": 20.0,
    }
