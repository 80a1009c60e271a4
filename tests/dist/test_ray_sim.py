"""``--ray local`` on ``sim tuberack`` and the benchmarks: the same bytes / the same summary as a local run."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from cellsight.cli.main import main

FAST = ["--tubes", "3:5", "--types", "1:2", "--sensor", "ideal"]


def hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_sim_tuberack_ray_is_byte_identical(tmp_path, ray_local):
    plain, ray = tmp_path / "plain", tmp_path / "ray"
    assert main(["sim", "tuberack", "--n", "3", "--seed", "7", "--out", str(plain), *FAST]) == 0
    assert main(["sim", "tuberack", "--n", "3", "--seed", "7", "--out", str(ray), "--ray", "local", *FAST]) == 0
    h = hashes(plain)
    assert len(h) == 3 * 8 and {k.split("/")[0] for k in h} == {f"scene_{i:05d}" for i in range(3)}
    assert hashes(ray) == h  # every file, gt.json and meta.json included (no timings in them)


def test_sim_tuberack_ray_with_start_and_local_views(tmp_path, ray_local):
    plain, ray = tmp_path / "plain", tmp_path / "ray"
    args = ["sim", "tuberack", "--n", "1", "--start", "4", "--seed", "7", "--local-views", "--tubes", "2", *FAST[2:]]
    assert main([*args, "--out", str(plain)]) == 0
    assert main([*args, "--out", str(ray), "--ray", "local"]) == 0
    assert (ray / "scene_00004" / "local").is_dir() and hashes(ray) == hashes(plain)


def _deterministic(d: Any) -> Any:
    """The summary less what is wall-clock (latencies) or the day it ran."""
    if isinstance(d, dict):
        return {k: _deterministic(v) for k, v in d.items() if not k.startswith("latency") and k != "date"}
    return d


def test_bench_tuberack_occupancy_summary_same_with_ray(ray_local):
    from cellsight.bench.tuberack_occupancy import run

    kw = {"n_per_condition": 1, "sensor": "ideal", "image_size": (424, 240), "methods": ("geometric",)}
    a, b = run(**kw), run(**kw, ray="local", workers=2)
    assert a["methods"]["geometric"]["slot_accuracy"] >= 0.99  # a real run, not an empty one
    assert _deterministic(a) == _deterministic(b)


def test_bench_sim_on_ray(tmp_path, ray_local):
    out = tmp_path / "b"
    assert main(["bench", "sim", "--frames", "1", "--runs", "2", "--workers", "2", "--ray", "local",
                 "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert all(len(m["runs_ms"]) == 2 for m in s["modes"].values()) and s["triangles"] > 0
    assert s["parallel"]["ray"] == "local" and s["parallel"]["frames_per_s"] > 0


def test_bench_depalletize_summary_same_with_ray(tmp_path, ray_local):
    """The pallets of the grasp benchmark as Ray tasks: the same picks, the same summary (timings aside)."""
    from cellsight.bench.depalletize import run

    kw = {"pallets": 1, "layers": 1, "lengths": ("short",), "image_scale": 0.5}
    a = run(**kw, out_dir=tmp_path / "a")
    b = run(**kw, out_dir=tmp_path / "b", ray="local", workers=2)
    assert a["picks"] > 0
    timing = {"plan_ms", "wall_s", "date", "cycle_s", "per_length", "machine"}
    assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}
    strip = ("plan_s", "plan_ms", "cycle_s", "time_s")

    def picks(p):
        return [{k: v for k, v in json.loads(line).items() if not k.startswith(strip)}
                for line in p.read_text().splitlines()]

    assert picks(tmp_path / "a" / "picks.jsonl") == picks(tmp_path / "b" / "picks.jsonl")
