"""``cellsight bench tuberack-types``: the tube-rack paper's Table III protocol on simulated racks.

For 2 / 3 / 4 known types x 10 / 20 / 30 tubes: a first rack builds a fresh library zero-shot; a second rack of the
same types measures the matching accuracy (a tube is right when it gets the library type made from its true type);
racks with +1 and +2 new types — the look-alikes of known ones: serum_red_16x100 of serum_red_13x100,
lithium_green of heparin_green — measure the new-type accuracy (a new tube is right when it gets a type id that
did not exist before that rack). Each of the three later racks meets a copy of the library as the first rack
left it, so the +1 rack's new type is not already known to the +2 rack.

``appearance`` "shifted" renders every rack with light, exposure, white balance, tone curve and rack colours outside
the ranges the features were calibrated on (``cellsight.sim.appearance``); ``run_appearances`` reports both rows
and the gap. EVAL_SEED is the benchmark's one evaluation seed: run once per change, never tuned on.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

EVAL_SEED = 930_000
KNOWN = ("serum_red_13x100", "heparin_green_13x75", "urine_yellow_16x75", "edta_lavender_13x75")
NEW = ("serum_red_16x100", "lithium_green_13x75")


APPEARANCES = ("default", "shifted")
CELLS = tuple((k, n) for k in (2, 3, 4) for n in (10, 20, 30))  # (known types, tubes)
QUICK_CELLS = ((2, 10), (3, 20), (4, 30))  # ``--quick``: the diagonal, one repetition


def _run_scan(out: Path, seed: int, index: int, names: tuple[str, ...], n: int, lib: Any, appearance: str
              ) -> tuple[dict, dict]:
    from cellsight.cells.tuberack.analyze import analyze_scan
    from cellsight.core.rack import RackModel
    from cellsight.hw.sim_scan import simulated_scan
    from cellsight.sim.scenes.tuberack import TubeRackConfig

    cfg = TubeRackConfig(tubes=(n, n), types=(len(names), len(names)), type_names=names, appearance=appearance)
    simulated_scan(out, seed, index, cfg)
    res = analyze_scan(out, RackModel.standard(), lib, scan_id=f"{out.name}")
    gt = json.loads((out / "gt.json").read_text())
    return res, gt


def run(reps: int = 2, progress: Any = None, seed: int = EVAL_SEED, appearance: str = "default",
        cells: tuple[tuple[int, int], ...] = CELLS) -> dict[str, Any]:
    """The protocol's summary; ``seed`` draws the racks (EVAL_SEED: the recorded benchmark), ``appearance`` their
    look ("default" or "shifted"), ``cells`` the (known types, tubes) cells run (a cell's racks do not depend on
    which others run)."""
    from cellsight.recognize.library import TypeLibrary

    t0 = time.perf_counter()

    jobs = [(k, n, r) for k, n in cells for r in range(reps)]
    acc: dict[tuple[int, int], dict[str, list[int]]] = {}
    it = progress(jobs, len(jobs), f"tube types (Table III, {appearance})") if progress else jobs
    with tempfile.TemporaryDirectory() as tmp:
        for k, n, r in it:
            base = 10_000 * k + 100 * n + 10 * r
            known = KNOWN[:k]
            base_lib = Path(tmp) / f"lib_{k}_{n}_{r}.sqlite"
            with TypeLibrary(base_lib) as lib:
                res0, gt0 = _run_scan(Path(tmp) / f"b{base}", seed, base, known, n, lib, appearance)
            votes: dict[int, Counter] = {}
            for s in res0["slots"]:
                if s.get("type_id") is not None:
                    votes.setdefault(s["type_id"], Counter())[gt0["types"][s["row"]][s["col"]]] += 1
            made_for = {tid: c.most_common(1)[0][0] for tid, c in votes.items()}
            d = acc.setdefault((k, n), {"match_ok": [], "match_n": [], "new_ok": [], "new_n": []})
            for extra, idx in ((0, 1), (1, 2), (2, 3)):
                # Every later rack meets the library as the first rack left it (a copy): its new types are new to
                # that library. (Run in sequence on one library, the +1 rack's new type would already be known to
                # the +2 rack, and matching it correctly would count as a miss.)
                lib_path = Path(tmp) / f"lib_{k}_{n}_{r}_{extra}.sqlite"
                shutil.copyfile(base_lib, lib_path)
                with TypeLibrary(lib_path) as lib:
                    names = known + NEW[:extra]
                    before = {t.id for t in lib.types()}
                    res, gt = _run_scan(Path(tmp) / f"e{base}_{extra}", seed, base + idx, names, n, lib,
                                        appearance)
                    for s in res["slots"]:
                        t = gt["types"][s["row"]][s["col"]]
                        if t is None:
                            continue
                        tid = s.get("type_id")
                        if t in known:
                            d["match_n"].append(1)
                            d["match_ok"].append(int(tid is not None and made_for.get(tid) == t))
                        else:
                            d["new_n"].append(1)
                            d["new_ok"].append(int(tid is not None and tid not in before))
    rows = []
    for (k, n), d in sorted(acc.items()):
        rows.append({"known_types": k, "tubes": n,
                     "matching_accuracy": round(sum(d["match_ok"]) / max(len(d["match_n"]), 1), 4),
                     "new_type_accuracy": round(sum(d["new_ok"]) / max(len(d["new_n"]), 1), 4),
                     "known_tubes": len(d["match_n"]), "new_tubes": len(d["new_n"])})
    return {
        "benchmark": "tuberack-types", "rows": rows, "reps": reps, "cells": [list(c) for c in cells],
        "matching_accuracy": round(float(np.mean([r["matching_accuracy"] for r in rows])), 4),
        "new_type_accuracy": round(float(np.mean([r["new_type_accuracy"] for r in rows])), 4),
        "worst_cell": {"matching": min(r["matching_accuracy"] for r in rows),
                       "new_type": min(r["new_type_accuracy"] for r in rows)},
        "paper": {"matching_accuracy": 0.867, "new_type_accuracy": 0.588, "known_types": 4},
        "targets": {"matching_accuracy": 0.99, "new_type_accuracy": 0.97, "per_cell": True},
        "eval_seed": seed, "appearance": appearance, "date": time.strftime("%Y-%m-%d"),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def run_appearances(appearances: tuple[str, ...] = APPEARANCES, reps: int = 2, progress: Any = None,
                    seed: int = EVAL_SEED, cells: tuple[tuple[int, int], ...] = CELLS) -> dict[str, Any]:
    """One ``run`` per appearance: the first one's summary at the top level (headline figures), each under
    ``appearances``, and with both, ``gap`` = default - shifted (matching / new-type, mean and worst cell)."""
    bad = [a for a in appearances if a not in APPEARANCES]
    if bad or not appearances:
        from cellsight.core.errors import UsageError

        raise UsageError(f"unknown appearance {', '.join(bad) or '(none)'}; choose default, shifted or both")
    runs = {a: run(reps, progress, seed, a, cells) for a in appearances}
    out = {**runs[appearances[0]], "appearances": runs}
    if len(runs) == 2:
        d, s = runs["default"], runs["shifted"]
        out["gap"] = {"matching_accuracy": round(d["matching_accuracy"] - s["matching_accuracy"], 4),
                      "new_type_accuracy": round(d["new_type_accuracy"] - s["new_type_accuracy"], 4),
                      "worst_matching": round(d["worst_cell"]["matching"] - s["worst_cell"]["matching"], 4),
                      "worst_new_type": round(d["worst_cell"]["new_type"] - s["worst_cell"]["new_type"], 4)}
    return out
