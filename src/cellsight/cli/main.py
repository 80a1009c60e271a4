"""The ``cellsight`` command. Modules here only parse arguments, call the library and print."""

from __future__ import annotations

import logging
import os
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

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
_NO_ARGS_HELP = tuple(c for c in (getattr(_tclick, "NoArgsIsHelpError", None),
                                  getattr(click.exceptions, "NoArgsIsHelpError", None)) if c is not None)


class _Interrupted(BaseException):
    """Ctrl-C, carried past typer (which turns KeyboardInterrupt into a silent exit 130) to ``main``."""


class _PipeClosed(BaseException):
    """stdout's reader went away (``cellsight ... | head``): not an error of ours."""


class _Group(typer.core.TyperGroup):
    def invoke(self, ctx: Any) -> Any:
        # Every handler in the command has seen the KeyboardInterrupt by now; only its reporting changes.
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            raise _Interrupted() from None
        except BrokenPipeError:
            raise _PipeClosed() from None


app = typer.Typer(
    name="cellsight",
    help="Eyes for robot work cells: RGB-D frames in, robot-ready facts out.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    cls=_Group,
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
    from cellsight.cli import bench_all  # `bench all --quick`: every quick benchmark, one headline table

    bench_all.register(bench.app, lambda argv: main(argv))  # each benchmark through this module's entry, in-process
    from cellsight.cli import bench_durability

    bench_durability.register(bench.app)
    app.add_typer(bench.app, name="bench")
    app.add_typer(train.app, name="train")
    from cellsight.cli import collect  # hardware: collect ..., record

    collect.register(app)
    app.add_typer(export.app, name="export")
    from cellsight.cli import serve  # the vision server (service extra)

    serve.register(app)
    serve.register_bench(bench.app)
    from cellsight.cli import importer  # `import rosbag` (extra `ros`, imported when run)

    app.add_typer(importer.app, name="import")


try:
    _register()
except KeyboardInterrupt:  # Ctrl-C while the command modules import: the same one line as during a command
    print("interrupted", file=sys.stderr)
    sys.exit(130)


def _caused_by_interrupt(e: BaseException) -> bool:
    seen: set[int] = set()
    x: BaseException | None = e
    while x is not None and id(x) not in seen:
        if isinstance(x, KeyboardInterrupt):
            return True
        seen.add(id(x))
        x = x.__cause__ or x.__context__
    return False


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _show_warning(message: Any, category: type[Warning], filename: str, lineno: int, file: Any = None,
                  line: str | None = None) -> None:
    logging.getLogger("cellsight.warnings").debug("%s: %s (%s:%d)", category.__name__, message, filename, lineno)


@contextmanager
def _quiet_libraries() -> Iterator[None]:
    """Library warnings (numpy RuntimeWarning, PIL DecompressionBombWarning, ...) and OpenCV's log lines would
    print before, and bury, our one-line error: they become DEBUG log records (shown with --verbose)."""
    import cv2

    level = cv2.utils.logging.getLogLevel()
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            yield
        finally:
            cv2.utils.logging.setLogLevel(level)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI and return its exit code: 0 ok, 1 internal error, 2 usage, 3 bad input, 130 interrupted
    (Ctrl-C), 141 stdout closed early. Every error is one line on stderr, --quiet or not."""
    try:
        with _quiet_libraries():
            rv = app(args=argv, prog_name="cellsight", standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except CellsightError as e:
        print(f"error: {_one_line(e) or e.__class__.__name__}", file=sys.stderr)
        return e.exit_code
    except _EXIT as e:
        return int(getattr(e, "exit_code", 0) or 0)
    except (_Interrupted, KeyboardInterrupt):
        print("interrupted", file=sys.stderr)
        return 130
    except _PipeClosed:
        try:  # the interpreter's final flush of stdout would fail again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):
            pass
        return 141
    except _ABORT as e:
        print("interrupted" if isinstance(e.__context__, KeyboardInterrupt) else "aborted", file=sys.stderr)
        return 130
    except _NO_ARGS_HELP as e:  # a group called without a command: its help, as click shows it
        e.show()
        return int(e.exit_code)
    except _CLICK_ERR as e:  # usage errors: one line, like ours, with where to look
        ctx = getattr(e, "ctx", None)
        hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        print(f"error: {_one_line(e.format_message())}{hint}", file=sys.stderr)
        return int(e.exit_code)
    except Exception as e:  # an unexpected exception is a bug: say so in one line unless --verbose
        if _caused_by_interrupt(e):  # Ctrl-C inside an extension module's import (open3d: "ImportError")
            print("interrupted", file=sys.stderr)
            return 130
        if state.VERBOSE:
            raise
        print(f"internal error: {e.__class__.__name__}: {_one_line(e)} (rerun with --verbose for the traceback)",
              file=sys.stderr)
        return 1


def run() -> None:
    code = main()
    if code == 130:
        # Interrupted: every handler has run (temp files removed, journals closed). Worker threads of the renderer's
        # pool may still be inside a compiled kernel; finalising the interpreter around them can turn the exit status
        # into 1, so leave at once with the documented 130.
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(130)
    sys.exit(code)
