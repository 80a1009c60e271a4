"""The vision server's result store: one folder per result under ``DATA/results/<id>/`` (``result.json``, the input
frame's ``rgb.png`` / ``depth.png`` / ``camera.json``, ``overlay.png``) and a SQLite index (``DATA/index.sqlite``).

A result is written into a hidden temp folder and renamed into place in one step, then indexed: a crash (kill -9)
leaves either no folder or a whole one. On open, the index is reconciled with the folders (a whole folder that missed
its index row is added, a row without its folder dropped, temp folders removed), so nothing stored is ever lost.
Ids are 32 random hex digits, checked against that pattern before any path is made from one."""

from __future__ import annotations

import json
import os
import re
import shutil
import sqlite3
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cellsight.core.errors import InputError

ID_PATTERN = re.compile(r"^[0-9a-f]{32}$")
#: The files a result folder may hold (``GET /v1/results/{id}/frame/{name}`` serves the first three).
FRAME_FILES = ("rgb.png", "depth.png", "camera.json")
OVERLAY = "overlay.png"
RESULT = "result.json"
CELLS = ("tuberack", "depalletize", "disassembly")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS results (
    id TEXT PRIMARY KEY, cell TEXT NOT NULL, kind TEXT NOT NULL, status TEXT NOT NULL,
    created TEXT NOT NULL, summary TEXT NOT NULL DEFAULT '');
CREATE INDEX IF NOT EXISTS results_cell_created ON results (cell, created);
"""


class NotFound(InputError):
    """An id that is not (or not validly) a stored result: HTTP 404."""


@dataclass(frozen=True)
class ResultRow:
    id: str
    cell: str
    kind: str
    status: str
    created: str
    summary: str

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "cell": self.cell, "kind": self.kind, "status": self.status,
                "created": self.created, "summary": self.summary}


def check_id(result_id: str) -> str:
    """``result_id`` if it has the shape of our ids; NotFound otherwise (never a path)."""
    if not isinstance(result_id, str) or not ID_PATTERN.match(result_id):
        raise NotFound(f"no result {result_id!r}")
    return result_id


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="microseconds")


class ResultStore:
    """Results on disk under ``root`` with a SQLite index; safe to use from many threads of one process."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.results = self.root / "results"
        try:
            self.results.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"{self.root}: cannot create the data folder ({e.strerror})") from None
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.root / "index.sqlite", check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        self.reconcile()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def reconcile(self) -> dict[str, int]:
        """Make the index match the folders: temp folders removed, folders without a row indexed, rows without a
        folder dropped. Returns the counts."""
        counts = {"removed_temp": 0, "indexed": 0, "dropped": 0}
        for p in self.results.iterdir():
            if p.name.startswith("."):
                shutil.rmtree(p, ignore_errors=True)
                counts["removed_temp"] += 1
        with self._lock:
            known = {r[0] for r in self._db.execute("SELECT id FROM results")}
            on_disk = {p.name for p in self.results.iterdir() if ID_PATTERN.match(p.name) and (p / RESULT).is_file()}
            for rid in sorted(on_disk - known):
                doc = json.loads((self.results / rid / RESULT).read_text())
                self._insert(doc)
                counts["indexed"] += 1
            for rid in known - on_disk:
                self._db.execute("DELETE FROM results WHERE id = ?", (rid,))
                counts["dropped"] += 1
        return counts

    def _insert(self, doc: dict[str, Any]) -> None:
        self._db.execute("INSERT OR REPLACE INTO results VALUES (?, ?, ?, ?, ?, ?)",
                         (doc["id"], doc["cell"], doc["kind"], str(doc.get("status", "ok")), doc["created"],
                          str(doc.get("summary", ""))))

    @contextmanager
    def staging(self) -> Iterator[tuple[str, Path]]:
        """(new id, its hidden temp folder) to fill and then ``commit``; the folder is removed unless committed."""
        rid = uuid.uuid4().hex
        tmp = self.results / f".tmp-{rid}"
        tmp.mkdir()
        try:
            yield rid, tmp
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def commit(self, rid: str, folder: Path, doc: dict[str, Any], cell: str, kind: str,
               summary: str) -> dict[str, Any]:
        """Write ``doc`` (plus id, cell, kind, created, summary) into the staging ``folder``, move the folder into
        place in one rename and index it; returns the stored document."""
        doc = {**doc, "id": check_id(rid), "cell": cell, "kind": kind, "created": _now(), "summary": summary}
        tmp_json = folder / f".{RESULT}.tmp"
        with tmp_json.open("w") as f:
            json.dump(doc, f)
            f.flush()
            os.fsync(f.fileno())
        tmp_json.rename(folder / RESULT)
        folder.rename(self.results / rid)
        with self._lock:
            self._insert(doc)
        return doc

    def list(self, cell: str | None = None, limit: int = 50) -> list[ResultRow]:
        sql, args = "SELECT * FROM results", []
        if cell is not None:
            sql += " WHERE cell = ?"
            args.append(cell)
        sql += " ORDER BY created DESC, id DESC LIMIT ?"
        args.append(int(limit))
        with self._lock:
            return [ResultRow(*r) for r in self._db.execute(sql, args)]

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM results").fetchone()[0])

    def get(self, result_id: str) -> dict[str, Any]:
        path = self.results / check_id(result_id) / RESULT
        if not path.is_file():
            raise NotFound(f"no result {result_id!r}")
        return json.loads(path.read_text())

    def file(self, result_id: str, name: str) -> Path:
        """The stored file ``name`` (one of FRAME_FILES or the overlay) of a result; NotFound otherwise."""
        if name not in (*FRAME_FILES, OVERLAY, RESULT):
            raise NotFound(f"no file {name!r} (one of {', '.join((*FRAME_FILES, OVERLAY))})")
        path = self.results / check_id(result_id) / name
        if not path.is_file():
            raise NotFound(f"result {result_id!r} has no {name}")
        return path
