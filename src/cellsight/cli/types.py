"""``cellsight types ...``: inspect and edit the tube-type library (SQLite)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from cellsight.cli.common import check_outputs, output_errors, say

app = typer.Typer(help="The tube-type library: list, show, name, merge, delete, check, backup, restore.",
                  no_args_is_help=True)
LIB = typer.Option(..., "--library", help="Type library file (SQLite).")
_MAX_ID = 2**63 - 1  # SQLite's INTEGER


def _id(help_text: str = "Type id."):
    return typer.Argument(..., min=1, max=_MAX_ID, help=help_text)


def _open(path: Path):
    from cellsight.recognize.library import TypeLibrary

    return TypeLibrary(path, create=False)


@app.command("list")
def list_types(library: Path = LIB, as_json: bool = typer.Option(False, "--json")) -> None:
    """Every type with its name, number of observations and spread."""
    with _open(library) as lib:
        ts = lib.types()
    if as_json:
        typer.echo(json.dumps([t.to_json() for t in ts], indent=1))
        return
    if not ts:
        say(f"{library}: no types yet")
    for t in ts:
        say(f"{t.id:4d}  {t.name or '(unnamed)':24s} {t.n_obs:5d} obs  spread {t.spread:.4f}  updated {t.updated_at}")


@app.command("show")
def show(type_id: int = _id(), library: Path = LIB) -> None:
    """One type as JSON (with its prototype)."""
    with _open(library) as lib:
        t = lib.get(type_id)
    typer.echo(json.dumps({**t.to_json(), "prototype": [round(float(x), 6) for x in t.prototype]}, indent=1))


@app.command("name")
def name(type_id: int = _id(), new_name: str = typer.Argument(...), library: Path = LIB) -> None:
    """Give a type a human name, e.g. "EDTA 13x75"."""
    with _open(library) as lib:
        t = lib.name(type_id, new_name)
    say(f"type {t.id} is now {t.name!r}")


@app.command("merge")
def merge(keep: int = _id("Type id to keep."), other: int = _id("Type id merged into KEEP."),
          library: Path = LIB) -> None:
    """Merge type OTHER into KEEP (their observations pool; OTHER is deleted)."""
    with _open(library) as lib:
        t = lib.merge(keep, other)
    say(f"merged {other} into {keep}: {t.n_obs} observations")


@app.command("delete")
def delete(type_id: int = _id(), library: Path = LIB) -> None:
    """Delete a type and its observations."""
    with _open(library) as lib:
        lib.delete(type_id)
    say(f"deleted type {type_id}")


@app.command("check")
def check(library: Path = LIB) -> None:
    """Check a library read-only: ours, of this schema, not damaged (PRAGMA quick_check); counts."""
    from cellsight.core.errors import InputError
    from cellsight.recognize.library import inspect_library

    if not library.is_file():
        raise InputError(f"{library}: no such type library")
    info = inspect_library(library)
    say(f"{library}: ok (schema {info['schema']}, {info['types']} types, {info['observations']} observations)")


@app.command("backup")
def backup(out: Path = typer.Argument(..., help="New backup file."), library: Path = LIB) -> None:
    """A consistent copy of the library (safe while scans write to it), checked before it is kept."""
    from cellsight.recognize.library import backup_library

    check_outputs({"backup": out}, [library])
    with output_errors(out):
        info = backup_library(library, out)
    say(f"backed up {library} to {out} ({info['types']} types, {info['observations']} observations)")


@app.command("restore")
def restore(backup_file: Path = typer.Argument(..., help="Backup made by `types backup`."), library: Path = LIB
            ) -> None:
    """Replace the library with a checked backup (a damaged or missing library file is replaced whole)."""
    from cellsight.recognize.library import restore_library

    check_outputs({"library": library}, [backup_file])
    with output_errors(library):
        info = restore_library(backup_file, library)
    say(f"restored {library} from {backup_file} ({info['types']} types, {info['observations']} observations)")
