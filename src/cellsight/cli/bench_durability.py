"""``cellsight bench durability``: kill -9 at seeded random points of ``collect rearrange`` and ``tuberack
analyze``; then nothing committed may be lost and nothing half-written visible (``bench/durability.py``)."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import say


def register(bench_app: typer.Typer) -> None:
    @bench_app.command("durability")
    def durability(
        out: Path = typer.Option(Path("bench_out/durability"), "--out", help="A new folder: the runs, summary.json."),
        command: list[str] = typer.Option(["collect", "analyze"], "--command",
                                          help="collect | analyze (repeat for both; default both)."),
        kills: int = typer.Option(20, "--kills", min=1, help="kill -9 points per command."),
        steps: int = typer.Option(4, "--steps", min=1, help="collect: moves per run."),
        scans: int = typer.Option(3, "--scans", min=1, help="analyze: scans growing one library."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seeds the kill points and the simulated cell."),
    ) -> None:
        """kill -9 at random points of collect rearrange / tuberack analyze: whole files, the same result after
        the rerun."""
        from cellsight.bench.durability import run

        s = run(out, command, kills, seed, steps, scans, log=say)
        for c in command:
            r = s[c]
            say(f"{c}: {r['killed']} of {kills} runs killed mid-run; half-written {r['half_written']}, different "
                f"after the rerun {r['different_after_rerun']}, temp files left {r['temp_files_left']}")
        say(f"summary in {out / 'summary.json'} ({s['wall_s']:.0f} s)")
