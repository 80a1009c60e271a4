"""The ``cellsight`` command. Modules here only parse arguments, call the library and print."""

from __future__ import annotations

import logging
import sys

import click
import typer

from cellsight import __version__
from cellsight.cli import state
from cellsight.core.errors import CellsightError

try:  # typer >= 0.16 raises its own vendored copy of click's exceptions
    from typer._click import exceptions as _tclick
except ImportError:  # pragma: no cover - older typer uses click itself
    _tclick = click.exceptions

_EXIT = tuple({click.exceptions.Exit, typer.Exit, getattr(_tclick, "Exit", click.exceptions.Exit)})
_ABORT = tuple({click.exceptions.Abort, getattr(_tclick, "Abort", click.exceptions.Abort)})
_CLICK_ERR = tuple({click.ClickException, _tclick.ClickException})


app = typer.Typer(
    name="cellsight",
    help="Eyes for robot work cells: RGB-D frames in, robot-ready facts out.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"cellsight {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="More logging; tracebacks for internal errors."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only errors and the result."),
) -> None:
    state.VERBOSE, state.QUIET = verbose, quiet
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")


def _register() -> None:
    from cellsight.cli import bench, calibrate, depalletize, disassembly, export, info, sim, train, tuberack, types

    info.register(app)
    app.add_typer(sim.app, name="sim")
    app.add_typer(tuberack.app, name="tuberack")
    app.add_typer(calibrate.app, name="calibrate")
    app.add_typer(types.app, name="types")
    app.add_typer(disassembly.app, name="disassembly")
    app.add_typer(depalletize.app, name="depalletize")
    for cell in (disassembly, depalletize):
        cell.register_sim(sim.app)
        cell.register_bench(bench.app)
    from cellsight.cli import baseline  # optional YOLO11n-seg baseline (its own venv)

    baseline.register_bench(bench.app)
    app.add_typer(bench.app, name="bench")
    app.add_typer(train.app, name="train")
    from cellsight.cli import collect  # hardware: collect ..., record

    collect.register(app)
    app.add_typer(export.app, name="export")


_register()


def main(argv: list[str] | None = None) -> int:
    """Run the CLI and return its exit code: 0 ok, 1 internal error, 2 usage, 3 bad input."""
    try:
        rv = app(args=argv, prog_name="cellsight", standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except CellsightError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    except _EXIT as e:
        return int(getattr(e, "exit_code", 0) or 0)
    except _ABORT:
        print("aborted", file=sys.stderr)
        return 130
    except _CLICK_ERR as e:
        e.show()
        return int(e.exit_code)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # an unexpected exception is a bug: say so in one line unless --verbose
        if state.VERBOSE:
            raise
        print(f"internal error: {e.__class__.__name__}: {e} (rerun with --verbose for the traceback)", file=sys.stderr)
        return 1


def run() -> None:
    sys.exit(main())
