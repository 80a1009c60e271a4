"""The ``--appearance`` option of ``bench disassembly-parts`` / ``disassembly-screws`` (issue #22 item 5): the
held-out drives in the classic look (in distribution: what the shipped models were trained on), in the shifted
look (``sim/scenes/hdd_appearance.py``), or both with the gap between them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cellsight.core.errors import UsageError

#: One row, or both rows side by side with the gap.
BENCH_APPEARANCES = ("classic", "shifted", "both")


def check_appearance(appearance: str) -> str:
    if appearance not in BENCH_APPEARANCES:
        raise UsageError(f"--appearance must be one of {', '.join(BENCH_APPEARANCES)}, got {appearance!r}")
    return appearance


def scenes_dir(out: Path, appearance: str) -> Path:
    """Where the held-out drives of ``appearance`` are kept: ``out/scenes`` (classic, as before) or
    ``out/scenes_<appearance>``."""
    return out / ("scenes" if appearance == "classic" else f"scenes_{appearance}")


def appearance_gap(rows: dict[str, float | None]) -> dict[str, float | None]:
    """In-distribution (classic) vs shifted: the absolute and the relative drop."""
    a, b = rows.get("classic"), rows.get("shifted")
    if a is None or b is None:
        return {"drop": None, "relative_drop": None}
    return {"drop": round(a - b, 4), "relative_drop": round((a - b) / a, 4) if a else None}


def appearance_lines(s: dict[str, Any], metric: str, label: str) -> list[str]:
    """The side-by-side rows of a ``both`` summary (nothing for one appearance): ``metric`` per appearance, the
    drop and the relative drop."""
    if s.get("appearance") != "both":
        return [f"appearance: {s.get('appearance', 'classic')}"]
    rows = s["by_appearance"]
    g = s["appearance_gap"]

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:g}"

    out = [f"{'appearance':14s} {label:>8s}"]
    out += [f"{a:14s} {f(r[metric]):>8s}" for a, r in rows.items()]
    rel = "-" if g["relative_drop"] is None else f"{100 * g['relative_drop']:.1f} %"
    out.append(f"{'gap':14s} {f(g['drop']):>8s}  (relative drop {rel}: the number to shrink)")
    return out
