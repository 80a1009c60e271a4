"""``cellsight bench all --quick``: every non-training benchmark's quick protocol, one headline table."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import typer

from cellsight.bench.all import NAMES  # standard library only: cheap at start-up
from cellsight.cli.common import say


def register(bench_app: typer.Typer, entry: Callable[[list[str]], int]) -> None:
    """Add ``bench all`` to the ``bench`` group. ``entry`` is the CLI's ``main`` (argv -> exit code), passed in by
    ``cellsight.cli.main`` itself (importing it from here would be an import cycle)."""

    @bench_app.command("all")
    def bench_all(
        quick: bool = typer.Option(False, "--quick", help="Each benchmark's quick protocol (required for now: the "
                                   "full protocols take hours; run those one by one)."),
        out: Path = typer.Option(Path("bench_out/all"), "--out", help="Folder for headline.md, summary.json and "
                                 "one sub-folder per benchmark."),
        only: str | None = typer.Option(None, "--only", help=f"Comma-separated benchmarks of {', '.join(NAMES)} "
                                        "(default: all of them, in that order)."),
    ) -> None:
        """Run sim, tube-rack, calibration, depalletizing, MaskNet and disassembly quick benchmarks in this process
        and write OUT/headline.md (benchmark, command, figure, ours, target, wall s) and OUT/summary.json."""
        from cellsight.bench.all import run, select
        from cellsight.cli.common import check_outputs, progress
        from cellsight.core.errors import UsageError

        if not quick:
            raise UsageError("bench all needs --quick for now: the full protocols take hours (run each benchmark "
                             "on its own without --quick)")
        select(only)  # an unknown name fails before anything runs
        check_outputs({"headline": out / "headline.md", "summary JSON": out / "summary.json"},
                      folders={"output folder": out})
        s = run(out, quick=True, only=only, progress=progress, cli=lambda argv: _in_process(entry, argv))
        for r in s["rows"]:
            figs = "; ".join(f"{f['figure']} {_short(f['ours'])}" + (f" ({f['met']})" if f["met"] else "")
                             for f in r["figures"])
            say(f"{r['benchmark']:20s} exit {r['exit_code']:3d} {r['wall_s']:7.1f} s  {figs or r['note'] or '-'}")
        say(f"total {s['total_wall_s']:.0f} s on {s['machine']['cpu']}; table in {out / 'headline.md'}")
        if s["exit_code"]:
            say(f"failed: {', '.join(s['failed'])}")
            raise typer.Exit(s["exit_code"])


def _in_process(entry: Callable[[list[str]], int], argv: list[str]) -> int:
    """One benchmark through the CLI entry in this process; the inner ``-q`` must not silence this command."""
    from cellsight.cli import state

    saved = (state.VERBOSE, state.QUIET)
    try:
        return entry(argv)
    finally:
        state.VERBOSE, state.QUIET = saved


def _short(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"
