"""The persistent tube-type library (SQLite, WAL).

Each type keeps a prototype feature vector — the running mean of its observations, the tube-rack paper's "class
token" — and a spread (RMS distance of its observations to the prototype), plus an optional human name. Every
observation (scan id, slot, feature) is stored, so prototypes can be recomputed, merged and audited.

Safety: WAL journal, one transaction per logical change (``BEGIN IMMEDIATE``: a scan's new types and observations
land together or not at all), ``busy_timeout`` so two processes can share a library, foreign keys on. A process
killed mid-write loses at most the transaction in flight.
"""

from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellsight.core.errors import InputError, UsageError

SCHEMA_VERSION = "1"
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS types (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT,
    prototype BLOB NOT NULL,
    dim INTEGER NOT NULL,
    spread REAL NOT NULL,
    n_obs INTEGER NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS observations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    type_id INTEGER NOT NULL REFERENCES types(id) ON DELETE CASCADE,
    scan_id TEXT NOT NULL,
    row INTEGER NOT NULL,
    col INTEGER NOT NULL,
    feature BLOB NOT NULL,
    created_at TEXT NOT NULL,
    UNIQUE (scan_id, row, col)
);
CREATE INDEX IF NOT EXISTS obs_type ON observations(type_id);
"""


def _now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1000) % 1000:03d}Z"


@dataclass(frozen=True)
class TubeType:
    id: int
    name: str | None
    prototype: np.ndarray
    spread: float
    n_obs: int
    created_at: str
    updated_at: str

    def to_json(self) -> dict:
        return {"id": self.id, "name": self.name, "n_obs": self.n_obs, "spread": round(self.spread, 6),
                "dim": int(self.prototype.size), "created_at": self.created_at, "updated_at": self.updated_at}


@dataclass(frozen=True)
class Observation:
    """One recognised tube to store: its slot, feature vector, and the known type it matched (None = new)."""

    row: int
    col: int
    feature: np.ndarray
    type_id: int | None = None
    group: int = -1  # for new tubes: tubes of the same new type share a group number


class TypeLibrary:
    """``TypeLibrary(path)`` opens (and creates) a library; use as a context manager or call ``close()``."""

    def __init__(self, path: str | os.PathLike[str], create: bool = True, timeout_s: float = 30.0):
        p = Path(path)
        if not create and not p.is_file():
            raise InputError(f"{p}: no such type library")
        if p.exists() and p.is_dir():
            raise InputError(f"{p}: is a folder, expected a library file")
        p.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.conn = sqlite3.connect(str(p), timeout=timeout_s, isolation_level=None)
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA foreign_keys=ON")
            self.conn.execute(f"PRAGMA busy_timeout={int(timeout_s * 1000)}")
            self.conn.execute("PRAGMA synchronous=NORMAL")  # safe with WAL: a crash loses at most the last commit
            with self._tx():
                for stmt in _statements():  # executescript would COMMIT our transaction implicitly
                    self.conn.execute(stmt)
                self.conn.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)",
                                  (SCHEMA_VERSION,))
        except sqlite3.DatabaseError as e:
            raise InputError(f"{p}: not a cellsight type library ({e})") from None
        v = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if v is None or v[0] != SCHEMA_VERSION:
            raise InputError(f"{p}: library schema {v[0] if v else '?'} is not supported (expected {SCHEMA_VERSION})")
        self.path = p

    def close(self) -> None:
        self.conn.close()

    def check_features(self, version: str) -> None:
        """A library keeps the cap-feature version its prototypes were computed with (meta key ``features``); an
        empty library takes ``version``, a library of another version is refused (its prototypes would not compare).
        Libraries from before the key existed hold "cap-v1" features."""
        row = self.conn.execute("SELECT value FROM meta WHERE key='features'").fetchone()
        if row is None:
            has_types = self.conn.execute("SELECT 1 FROM types LIMIT 1").fetchone() is not None
            if has_types:
                row = ("cap-v1",)
            else:
                with self._tx() as c:
                    c.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('features', ?)", (version,))
                return
        if row[0] != version:
            raise InputError(f"{self.path}: its types were built with {row[0]} cap features and this cellsight "
                             f"computes {version}; start a new library (or re-run the scans into one)")

    def __enter__(self) -> TypeLibrary:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield self.conn
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        else:
            self.conn.execute("COMMIT")

    # ------------------------------------------------------------------ reading
    def _row(self, r: tuple) -> TubeType:
        proto = np.frombuffer(r[2], np.float32).copy()
        return TubeType(int(r[0]), r[1], proto, float(r[3]), int(r[4]), r[5], r[6])

    def types(self) -> list[TubeType]:
        rows = self.conn.execute("SELECT id, name, prototype, spread, n_obs, created_at, updated_at FROM types "
                                 "ORDER BY id").fetchall()
        return [self._row(r) for r in rows]

    def get(self, type_id: int) -> TubeType:
        r = self.conn.execute("SELECT id, name, prototype, spread, n_obs, created_at, updated_at FROM types "
                              "WHERE id=?", (int(type_id),)).fetchone()
        if r is None:
            raise UsageError(f"no type with id {type_id} in {self.path}")
        return self._row(r)

    def observations(self, type_id: int) -> np.ndarray:
        rows = self.conn.execute("SELECT feature FROM observations WHERE type_id=? ORDER BY id", (type_id,)).fetchall()
        return np.array([np.frombuffer(r[0], np.float32) for r in rows], np.float32)

    # ------------------------------------------------------------------ writing
    def _refresh(self, type_id: int) -> None:
        """Recompute a type's prototype (mean) and spread (RMS distance) from its stored observations."""
        F = self.observations(type_id)
        if len(F) == 0:
            self.conn.execute("DELETE FROM types WHERE id=?", (type_id,))
            return
        proto = F.mean(axis=0).astype(np.float32)
        spread = float(np.sqrt(np.mean(np.sum((F - proto) ** 2, axis=1))))
        self.conn.execute("UPDATE types SET prototype=?, dim=?, spread=?, n_obs=?, updated_at=? WHERE id=?",
                          (proto.tobytes(), proto.size, spread, len(F), _now(), type_id))

    def record_scan(self, scan_id: str, observations: Sequence[Observation]) -> dict[tuple[int, int], int]:
        """Store one scan in a single transaction: observations of known types update their prototypes; each group of
        new tubes becomes a new type. Returns {(row, col): type id}. Re-recording the same scan id replaces it."""
        dims = {np.asarray(o.feature).size for o in observations}
        if len(dims) > 1:
            raise InputError(f"features of one scan must share a length, got {sorted(dims)}")
        out: dict[tuple[int, int], int] = {}
        with self._tx() as c:
            old = [r[0] for r in c.execute("SELECT DISTINCT type_id FROM observations WHERE scan_id=?", (scan_id,))]
            c.execute("DELETE FROM observations WHERE scan_id=?", (scan_id,))
            new_ids: dict[int, int] = {}
            now = _now()
            touched = set(old)
            for o in observations:
                f = np.asarray(o.feature, np.float32).ravel()
                tid = o.type_id
                if tid is None:
                    key = o.group if o.group >= 0 else -(len(new_ids) + 1000)
                    if key not in new_ids:
                        cur = c.execute("INSERT INTO types(name, prototype, dim, spread, n_obs, created_at, updated_at)"
                                        " VALUES (NULL, ?, ?, 0, 0, ?, ?)", (f.tobytes(), f.size, now, now))
                        new_ids[key] = int(cur.lastrowid)
                    tid = new_ids[key]
                elif c.execute("SELECT 1 FROM types WHERE id=?", (tid,)).fetchone() is None:
                    raise InputError(f"observation at slot ({o.row}, {o.col}) names unknown type {tid}")
                c.execute("INSERT INTO observations(type_id, scan_id, row, col, feature, created_at) "
                          "VALUES (?, ?, ?, ?, ?, ?)", (tid, scan_id, o.row, o.col, f.tobytes(), now))
                out[(o.row, o.col)] = tid
                touched.add(tid)
            for tid in touched:
                self._refresh(tid)
        return out

    def name(self, type_id: int, name: str) -> TubeType:
        self.get(type_id)
        with self._tx() as c:
            c.execute("UPDATE types SET name=?, updated_at=? WHERE id=?", (name, _now(), type_id))
        return self.get(type_id)

    def merge(self, keep: int, other: int) -> TubeType:
        """Move every observation of ``other`` into ``keep`` and delete ``other``."""
        if keep == other:
            raise UsageError("cannot merge a type with itself")
        self.get(keep), self.get(other)
        with self._tx() as c:
            c.execute("UPDATE observations SET type_id=? WHERE type_id=?", (keep, other))
            c.execute("DELETE FROM types WHERE id=?", (other,))
            self._refresh(keep)
        return self.get(keep)

    def delete(self, type_id: int) -> None:
        self.get(type_id)
        with self._tx() as c:
            c.execute("DELETE FROM types WHERE id=?", (type_id,))


def _statements() -> list[str]:
    return [s.strip() for s in _SCHEMA.split(";") if s.strip()]
