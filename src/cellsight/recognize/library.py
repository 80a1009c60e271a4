"""The persistent tube-type library (SQLite, WAL).

Each type keeps a prototype feature vector — the running mean of its observations, the tube-rack paper's "class
token" — and a spread (RMS distance of its observations to the prototype), plus an optional human name. Every
observation (scan id, slot, feature) is stored, so prototypes can be recomputed, merged and audited.

Safety: WAL journal, one transaction per logical change (``BEGIN IMMEDIATE``: a scan's new types and observations
land together or not at all), ``busy_timeout`` so two processes can share a library, foreign keys on. A process
killed mid-write loses at most the transaction in flight.

Integrity: a library carries SQLite's ``application_id`` (``APPLICATION_ID``, "CSLT") and a schema version in its
``meta`` table. An existing file is inspected read-only before anything is written: a foreign SQLite file, a newer
schema or a damaged file (``PRAGMA quick_check``) is refused and left exactly as it was. ``backup`` / ``restore`` /
``check`` (``cellsight types backup|restore|check``) use SQLite's online backup, so a copy is consistent even while
another process writes.
"""

from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellsight.core.errors import InputError, UsageError

SCHEMA_VERSION = "1"
#: SQLite ``PRAGMA application_id`` of our libraries: "CSLT" as a big-endian 32-bit integer.
APPLICATION_ID = 0x43534C54
_OUR_TABLES = {"meta", "types", "observations", "sqlite_sequence"}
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
        existing = p.is_file() and p.stat().st_size > 0
        # read-only: a foreign, newer or damaged file is refused untouched
        info = inspect_library(p) if existing else {}
        # a current library is opened without writing (a no-op schema transaction still bumps the file's change
        # counter): a file that is refused later, on reading a damaged row, is left byte for byte as it was
        current = info.get("schema") == SCHEMA_VERSION and info.get("application_id") == APPLICATION_ID
        p.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.conn = sqlite3.connect(str(p), timeout=timeout_s, isolation_level=None)
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA foreign_keys=ON")
            self.conn.execute(f"PRAGMA busy_timeout={int(timeout_s * 1000)}")
            self.conn.execute("PRAGMA synchronous=NORMAL")  # safe with WAL: a crash loses at most the last commit
            if not current:
                self._create_schema()
        except sqlite3.DatabaseError as e:
            raise InputError(f"{p}: not a cellsight type library ({_line(e)})") from None
        v = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if v is None or v[0] != SCHEMA_VERSION:
            raise InputError(f"{p}: library schema {v[0] if v else '?'} is not supported (expected {SCHEMA_VERSION})")
        self.path = p

    def _create_schema(self) -> None:
        with self._tx():
            for stmt in _statements():  # executescript would COMMIT our transaction implicitly
                self.conn.execute(stmt)
            self.conn.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (SCHEMA_VERSION,))
            self.conn.execute(f"PRAGMA application_id={APPLICATION_ID}")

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
        blob = r[2]
        if not isinstance(blob, bytes) or len(blob) == 0 or len(blob) % 4:
            raise InputError(f"{self.path}: type {r[0]}'s prototype is damaged ({type(blob).__name__} of "
                             f"{len(blob) if isinstance(blob, bytes) else '?'} bytes); {RECOVER}")
        proto = np.frombuffer(blob, np.float32).copy()
        if not (r[1] is None or isinstance(r[1], str)):
            raise InputError(f"{self.path}: type {r[0]}'s name is damaged ({type(r[1]).__name__}); {RECOVER}")
        try:
            return TubeType(int(r[0]), r[1], proto, float(r[3]), int(r[4]), r[5], r[6])
        except (TypeError, ValueError, OverflowError):  # a column of the wrong type ('many' observations)
            raise InputError(f"{self.path}: type {str(r[0])[:20]}'s record is damaged (spread {str(r[3])[:20]!r}, "
                             f"n_obs {str(r[4])[:20]!r}); {RECOVER}") from None

    def _fetch(self, sql: str, args: tuple = ()) -> list[tuple]:
        """Rows of a query; InputError when SQLite finds the file damaged (a bad page, text that is not UTF-8)."""
        try:
            return self.conn.execute(sql, args).fetchall()
        except (sqlite3.DatabaseError, ValueError) as e:  # ValueError: text that is not UTF-8
            raise InputError(f"{self.path}: the library is damaged ({_line(e)}); {RECOVER}") from None

    def types(self) -> list[TubeType]:
        rows = self._fetch("SELECT id, name, prototype, spread, n_obs, created_at, updated_at FROM types ORDER BY id")
        return [self._row(r) for r in rows]

    def get(self, type_id: int) -> TubeType:
        rows = self._fetch("SELECT id, name, prototype, spread, n_obs, created_at, updated_at FROM types WHERE id=?",
                           (int(type_id),))
        if not rows:
            raise UsageError(f"no type with id {type_id} in {self.path}")
        return self._row(rows[0])

    def observations(self, type_id: int) -> np.ndarray:
        rows = self._fetch("SELECT feature FROM observations WHERE type_id=? ORDER BY id", (type_id,))
        if any(not isinstance(r[0], bytes) or len(r[0]) % 4 for r in rows):
            raise InputError(f"{self.path}: an observation of type {type_id} is damaged; {RECOVER}")
        if len({len(r[0]) for r in rows}) > 1:
            raise InputError(f"{self.path}: observations of type {type_id} differ in length; {RECOVER}")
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
        with self._tx() as c:
            return self._record(c, scan_id, observations)

    def match_and_record(self, scan_id: str, match: Callable[[list[TubeType]], Sequence[Observation]]
                         ) -> tuple[dict[tuple[int, int], int], set[int]]:
        """``match(known types) -> observations`` and ``record_scan`` in one write transaction: concurrent writers
        (two scans analysed at once, by threads or processes) are serialised, and each matches against the types the
        others committed, so two scans of the same types give the same ids as one after the other. Returns
        ({(row, col): type id}, the ids this scan created)."""
        with self._tx() as c:
            before = {t.id for t in self.types()}
            out = self._record(c, scan_id, match(self.types()))
        return out, set(out.values()) - before

    def _record(self, c: sqlite3.Connection, scan_id: str, observations: Sequence[Observation]
                ) -> dict[tuple[int, int], int]:
        dims = {np.asarray(o.feature).size for o in observations}
        if len(dims) > 1:
            raise InputError(f"features of one scan must share a length, got {sorted(dims)}")
        out: dict[tuple[int, int], int] = {}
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


def _line(e: object, limit: int = 200) -> str:
    """``e`` as one line of at most ``limit`` characters (SQLite's messages may span lines)."""
    s = " ".join(str(e).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


RECOVER = "restore a backup (`cellsight types restore BACKUP --library FILE`) or start a new library"


def inspect_library(path: Path) -> dict[str, object]:
    """Read-only look at an existing file: refuses (InputError) a file that is not SQLite, a foreign SQLite file, a
    library of a newer schema, or a damaged one; returns {"schema", "types", "observations"} for ours. Legacy
    libraries (from before the application id) are recognised by their tables and schema key."""
    # With no -wal / -journal beside the file nothing has it open (the last connection removes its -wal) and there is
    # nothing to recover: read it as immutable, so that a read-only look at a WAL-mode file does not leave a -shm and
    # an empty -wal behind (a read-only connection cannot remove them).
    busy = any(path.with_name(path.name + s).exists() for s in ("-wal", "-journal"))
    uri = f"{path.resolve().as_uri()}?mode=ro{'' if busy else '&immutable=1'}"
    try:
        conn = sqlite3.connect(uri, uri=True, timeout=30.0)
    except sqlite3.Error as e:
        raise InputError(f"{path}: cannot open ({_line(e)})") from None
    try:
        try:
            app_id = conn.execute("PRAGMA application_id").fetchone()[0]
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except (sqlite3.DatabaseError, ValueError) as e:  # ValueError: a table name that is not UTF-8
            raise InputError(f"{path}: not a cellsight type library ({_line(e)})") from None
        if app_id not in (0, APPLICATION_ID) or (app_id == 0 and tables and not tables <= _OUR_TABLES):
            extra = sorted(tables - _OUR_TABLES)[:3]
            raise InputError(f"{path}: not a cellsight type library (another application's SQLite file"
                             f"{', tables ' + ', '.join(extra) if extra else ''}); it was left unchanged")
        if not tables:
            return {"schema": None, "types": 0, "observations": 0, "application_id": app_id}
        try:
            check = [r[0] for r in conn.execute("PRAGMA quick_check")]
            v = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            n_types = conn.execute("SELECT COUNT(*) FROM types").fetchone()[0]
            n_obs = conn.execute("SELECT COUNT(*) FROM observations").fetchone()[0]
        except (sqlite3.DatabaseError, ValueError) as e:
            raise InputError(f"{path}: the library is damaged ({_line(e)}); {RECOVER}") from None
        if check != ["ok"]:  # quick_check's rows are multi-line ("*** in database main ***\nPage 3: ...")
            raise InputError(f"{path}: the library is damaged ({_line(' '.join(map(str, check[:3])))}); {RECOVER}")
        if v is None:
            raise InputError(f"{path}: not a cellsight type library (no schema version); it was left unchanged")
        if v[0] != SCHEMA_VERSION:
            newer = isinstance(v[0], str) and v[0].isdigit() and int(v[0]) > int(SCHEMA_VERSION)
            raise InputError(f"{path}: library schema {v[0]} is {'newer than this cellsight' if newer else 'unknown'}"
                             f" (expected {SCHEMA_VERSION}); it was left unchanged")
        return {"schema": v[0], "types": int(n_types), "observations": int(n_obs), "application_id": app_id}
    finally:
        conn.close()


def backup_library(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> dict[str, object]:
    """Consistent copy of library ``src`` to ``dst`` (SQLite online backup into a temp file beside ``dst``, checked,
    then renamed over it). ``dst`` must not be ``src``. Returns the copy's ``inspect_library`` summary."""
    s, d = Path(src), Path(dst)
    if not s.is_file():
        raise InputError(f"{s}: no such type library")
    if d.exists() and (d.is_dir() or d.resolve() == s.resolve()):
        raise UsageError(f"{d}: the backup must be a new file, not {'a folder' if d.is_dir() else 'the library'}")
    inspect_library(s)
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = d.with_name(f".{d.name}.{os.getpid()}.tmp")
    try:
        with closing(sqlite3.connect(f"{s.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)) as a, \
                closing(sqlite3.connect(str(tmp))) as b:
            a.backup(b)
            b.execute("PRAGMA journal_mode=DELETE")  # a backup is one self-contained file
        info = inspect_library(tmp)
        os.replace(tmp, d)
    finally:
        for f in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
            f.unlink(missing_ok=True)
    return info


def restore_library(backup: str | os.PathLike[str], library: str | os.PathLike[str]) -> dict[str, object]:
    """Replace ``library`` with the checked backup ``backup`` in one transaction (SQLite online backup into the
    library: readers see the old or the new content, never a mix). A damaged or foreign library file is replaced
    whole. Returns the restored summary."""
    b, lib = Path(backup), Path(library)
    if not b.is_file():
        raise InputError(f"{b}: no such backup")
    if lib.exists() and lib.resolve() == b.resolve():
        raise UsageError("the backup and the library are the same file")
    info = inspect_library(b)
    try:
        healthy = lib.is_file() and lib.stat().st_size > 0 and inspect_library(lib) is not None
    except InputError:
        healthy = False
    if healthy:
        with closing(sqlite3.connect(f"{b.resolve().as_uri()}?mode=ro", uri=True)) as src, \
                closing(sqlite3.connect(str(lib), timeout=30.0)) as dst:
            src.backup(dst)
        return info
    backup_library(b, lib.with_name(lib.name + ".restoring"))  # a checked copy beside it, then swapped in
    for suffix in ("-wal", "-shm"):
        Path(str(lib) + suffix).unlink(missing_ok=True)
    os.replace(lib.with_name(lib.name + ".restoring"), lib)
    return info


def _statements() -> list[str]:
    return [s.strip() for s in _SCHEMA.split(";") if s.strip()]
