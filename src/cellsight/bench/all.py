"""``cellsight bench all --quick``: every non-training benchmark's quick protocol in one process, one headline table.

Each benchmark runs through the CLI entry (``cellsight.cli.main.main``, passed in as ``cli`` by ``cellsight bench all``:
the bench layer does not import the CLI), exactly as its recorded command line says
(the evaluation seed passed explicitly where the command has ``--seed``), then the headline figures are read back from
its ``OUT/NAME/summary.json``. A benchmark that fails gives a row with its exit code and no figures; the others still
run. Writes ``OUT/headline.md`` (Markdown table) and ``OUT/summary.json`` (rows, total wall time, CPU, date).
"""

from __future__ import annotations

import json
import os
import shlex
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

Summary = dict[str, Any]


@dataclass(frozen=True)
class Figure:
    """One headline figure: where it is in the bench's summary.json and its target (BENCHMARKS.md / the issue)."""

    label: str
    get: Callable[[Summary], float | None]
    op: str = ""  # ">=" or "<=": the target's direction; "" for a figure without a target
    target: float | None = None
    unit: str = ""  # "%" (a fraction shown as percent), "ms", "mm", "deg", "fps", "x" or "" (plain)


@dataclass(frozen=True)
class Bench:
    name: str
    args: tuple[str, ...]  # options after ``--quick`` (the evaluation seed where the command has --seed)
    figures: tuple[Figure, ...]


def _geometric(s: Summary) -> Summary:
    return s["methods"]["geometric"]


def _masknet(s: Summary) -> Summary:
    return s["models"]["masknet"]


_SCREWS_FULL = "all candidates (hough + blobs + heatmap) + cnn ensemble (ours)"  # disassembly_screws.FULL

# Targets are those of BENCHMARKS.md (each section's "target" row); seeds are each command's default (evaluation) seed.
BENCHES: tuple[Bench, ...] = (
    Bench("sim", (), (
        Figure("full render (RGB + depth + labels), fps", lambda s: s["fps"], ">=", 20.0, "fps"),
        Figure("full render, ms/frame", lambda s: s["ms_per_frame"], "<=", 50.0, "ms"))),
    Bench("tuberack-occupancy", (), (
        Figure("geometric per-slot accuracy", lambda s: _geometric(s)["slot_accuracy"], ">=", 0.999, "%"),
        Figure("geometric exact match", lambda s: _geometric(s)["exact_match"], ">=", 0.98, "%"),
        Figure("geometric latency median", lambda s: _geometric(s)["latency_ms_median"], "<=", 150.0, "ms"))),
    Bench("tuberack-extraction", (), (
        Figure("cap extraction success (planned)", lambda s: s["success"], ">=", 0.999, "%"),
        Figure("robot motion at 40 tubes, planned / raster", lambda s: s["motion_ratio_40"], "<=", 0.5, "x"))),
    Bench("tuberack-types", ("--seed", "930000"), (
        Figure("matching accuracy, worst cell", lambda s: s["worst_cell"]["matching"], ">=", 0.99, "%"),
        Figure("new-type accuracy, worst cell", lambda s: s["worst_cell"]["new_type"], ">=", 0.97, "%"))),
    Bench("calibration", (), (
        Figure("kabsch rotation error, 6 pairs, sigma 1 mm",
               lambda s: s["six_pairs_sigma1"]["kabsch"]["rot_deg_median"], "<=", 0.2, "deg"),
        Figure("kabsch check RMS / pinv check RMS", lambda s: s["rms_ratio_kabsch_vs_pinv"], "<=", 0.6, "x"),
        Figure("RANSAC, 10 % outliers / clean check RMS", lambda s: s["ransac_10pct_outliers_ratio"], "<=", 1.5, "x"))),
    Bench("depalletize", ("--seed", "990000"), (
        Figure("pick success (realistic)", lambda s: s["success_rate"], ">=", 0.98, "%"),
        Figure("grasp error mean", lambda s: s["grasp_err_mm"]["mean"], "<=", 3.0, "mm"),
        Figure("grasp error max", lambda s: s["grasp_err_mm"]["max"], "<=", 8.0, "mm"))),
    Bench("masknet", (), (
        Figure("MaskNet (shipped) F1 at IoU 0.6", lambda s: _masknet(s)["f1"], ">=", 0.975),
        Figure("MaskNet (shipped) mask mAP50:95", lambda s: _masknet(s)["map"], ">=", 0.75))),
    Bench("disassembly-gaps", ("--seed", "2026"), (
        Figure("gap precision (ours)", lambda s: s["precision"], ">=", 0.95),
        Figure("gap recall (ours)", lambda s: s["recall"], ">=", 0.90),
        Figure("gap volume error mean", lambda s: s["volume_error_mean"], "<=", 0.10, "%"))),
    Bench("disassembly-parts", (), (
        Figure("part mask AP (0-100, shipped RGB model)", lambda s: s["mask_ap"], ">=", 70.0),
        Figure("ms per 1024x768 image (median)", lambda s: s["ms_per_image_median"], "<=", 300.0, "ms"))),
    Bench("disassembly-screws", (), (
        Figure("screw AP@0.5 (full detector)", lambda s: s["variants"][_SCREWS_FULL]["ap50"], ">=", 0.95),
        Figure("full detector at 1200x900", lambda s: s["ms_1200x900_median"], "<=", 200.0, "ms"))),
)
NAMES = tuple(b.name for b in BENCHES)
# Quick protocols over ~5 min on the 2-core machine would be left out (none is: the slowest, calibration, took 5.3 min
# with the 2 cores shared by a load average of 13; tube-rack types 3.7 min, depalletize 2.9 min; 2026-12-18).


def select(only: str | list[str] | tuple[str, ...] | None) -> tuple[Bench, ...]:
    """The benchmarks named in ``only`` ("a,b" or a list; None: all), in the table's order."""
    from cellsight.core.errors import UsageError

    if only is None:
        return BENCHES
    names = [n.strip() for n in (only.split(",") if isinstance(only, str) else only) if n.strip()]
    bad = [n for n in names if n not in NAMES]
    if bad or not names:
        raise UsageError(f"unknown benchmark {', '.join(bad) or '(none)'} for --only; choose from {', '.join(NAMES)}")
    return tuple(b for b in BENCHES if b.name in names)


def argv_of(bench: Bench, out: Path, quick: bool = True) -> list[str]:
    """The CLI arguments of one benchmark's run (after ``cellsight``)."""
    return ["-q", "bench", bench.name, *(["--quick"] if quick else []), *bench.args, "--out", str(out)]


def _met(f: Figure, v: float | None) -> str:
    if v is None or f.target is None:
        return ""
    return "met" if (v >= f.target if f.op == ">=" else v <= f.target) else "missed"


def _figures(bench: Bench, summary: Summary) -> list[dict[str, Any]]:
    rows = []
    for f in bench.figures:
        v = f.get(summary)
        rows.append({"figure": f.label, "ours": None if v is None else float(v), "op": f.op, "target": f.target,
                     "unit": f.unit, "met": _met(f, v)})
    return rows


def run_one(bench: Bench, out: Path, cli: Callable[[list[str]], int], quick: bool = True) -> dict[str, Any]:
    """Run one benchmark through ``cli`` (the CLI entry: argv -> exit code); its row: command, exit code, wall
    seconds, figures (read from ``out/summary.json``)."""
    argv = argv_of(bench, out, quick)
    summary = out / "summary.json"
    if summary.is_file():  # the file this run regenerates: never report a previous run's figures
        summary.unlink()
    t0 = time.perf_counter()
    code = cli(argv)
    row: dict[str, Any] = {"benchmark": bench.name, "command": shlex.join(["cellsight", *argv]), "exit_code": code,
                           "wall_s": round(time.perf_counter() - t0, 1), "figures": [], "note": ""}
    if code == 0:
        try:
            row["figures"] = _figures(bench, json.loads(summary.read_text()))
        except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
            row["note"] = f"headline figures not found in {summary}: {e.__class__.__name__}: {e}"
    return row


def run(out_dir: str | Path, quick: bool = True, only: str | list[str] | None = None,
        progress: Callable[..., Any] | None = None, *, cli: Callable[[list[str]], int]) -> dict[str, Any]:
    """Run the selected benchmarks' quick protocols one after the other (``OUT/NAME``) through ``cli`` (argv ->
    exit code: ``cellsight.cli.main.main``) and write ``OUT/headline.md`` and ``OUT/summary.json``.
    ``progress(items, total, description)`` wraps the loop (``cellsight.cli.common.progress``). ``exit_code`` is 0
    only when every benchmark ran and gave its figures; otherwise the first failing benchmark's exit code (1 where
    it exited 0 but its figures were missing)."""
    from cellsight.bench.sim import cpu_name

    out = Path(out_dir)
    benches = select(only)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    for b in progress(benches, len(benches), "bench all") if progress else benches:
        rows.append(run_one(b, out / b.name, cli, quick))
        if rows[-1]["exit_code"] == 130:  # Ctrl-C inside a benchmark: stop here, keep what ran
            break
    failed = [r for r in rows if r["exit_code"] != 0 or r["note"]]
    s = {"benchmark": "all", "quick": quick, "rows": rows, "total_wall_s": round(time.perf_counter() - t0, 1),
         "machine": {"cpu": cpu_name(), "cores": os.cpu_count(), "load_avg_1_5_15": _load()},
         "date": time.strftime("%Y-%m-%d"), "failed": [r["benchmark"] for r in failed],
         "exit_code": (failed[0]["exit_code"] or 1) if failed else 0}
    (out / "summary.json").write_text(json.dumps(s, indent=1) + "\n")
    (out / "headline.md").write_text(headline_md(s))
    return s


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not on every platform
        return None


def _fmt(v: float | None, unit: str) -> str:
    if v is None:
        return "—"
    if unit == "%":
        return f"{100 * v:.2f} %"
    if unit in ("ms", "fps"):
        return f"{v:.1f} {unit}"
    if unit in ("mm", "deg"):
        return f"{v:.{3 if unit == 'deg' else 2}f} {unit}"
    text = f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return text + ("×" if unit == "x" else "")


def _target(f: dict[str, Any]) -> str:
    if f["target"] is None:
        return "—"
    op = {">=": "≥", "<=": "≤"}.get(f["op"], f["op"])
    return f"{op} {_fmt(f['target'], f['unit'])} — {f['met']}" if f["met"] else f"{op} {_fmt(f['target'], f['unit'])}"


def headline_md(s: dict[str, Any]) -> str:
    """The Markdown headline table of a ``run`` summary: one line per figure (a failed bench: one line)."""
    m = s["machine"]
    lines = [f"# cellsight bench all{' --quick' if s['quick'] else ''}", "",
             f"{s['date']}, {m['cpu']} ({m['cores']} cores), load average {m['load_avg_1_5_15']} at the end; "
             f"total wall time {s['total_wall_s']:.0f} s" + (f"; failed: {', '.join(s['failed'])}" if s["failed"]
                                                              else "") + ".", "",
             "| benchmark | command | figure | ours | target | wall s |", "| --- | --- | --- | --- | --- | --- |"]
    for r in s["rows"]:
        head = f"| {r['benchmark']} | `{r['command']}` |"
        if not r["figures"]:
            why = f"exit code {r['exit_code']}" + (f": {r['note']}" if r["note"] else "")
            lines.append(f"{head} — ({why}) | — | — | {r['wall_s']:.1f} |")
        for i, f in enumerate(r["figures"]):
            wall = f"{r['wall_s']:.1f}" if i == 0 else ""
            lines.append(f"{head if i == 0 else '| | |'} {f['figure']} | {_fmt(f['ours'], f['unit'])} | "
                         f"{_target(f)} | {wall} |")
    return "\n".join(lines) + "\n"
