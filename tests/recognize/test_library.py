"""Type library: prototypes as running means, transactions, crash and concurrency safety, CLI."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap
from contextlib import closing

import numpy as np
import pytest

from cellsight.cli.main import main
from cellsight.core.errors import InputError, UsageError
from cellsight.recognize.library import Observation, TypeLibrary


def _scan(lib, scan_id, known=None, new_groups=0, seed=0, dim=6):
    rng = np.random.default_rng(seed)
    obs, k = [], 0
    for tid, centre in (known or {}).items():
        obs.append(Observation(k // 10, k % 10, centre + rng.normal(0, 0.01, dim), type_id=tid))
        k += 1
    for g in range(new_groups):
        c = rng.normal(size=dim)
        for _ in range(2):
            obs.append(Observation(k // 10, k % 10, c + rng.normal(0, 0.01, dim), group=g))
            k += 1
    return lib.record_scan(scan_id, obs), obs


def test_new_groups_become_types_and_prototypes_are_running_means(tmp_path):
    with TypeLibrary(tmp_path / "lib.sqlite") as lib:
        ids, obs = _scan(lib, "scan-1", new_groups=2)
        assert len(lib.types()) == 2 and len(set(ids.values())) == 2
        t = lib.get(ids[(0, 0)])
        F = np.array([o.feature for o in obs[:2]], np.float32)
        assert t.n_obs == 2 and np.allclose(t.prototype, F.mean(0), atol=1e-6)
        assert np.isclose(t.spread, np.sqrt(np.mean(np.sum((F - F.mean(0)) ** 2, 1))), atol=1e-6)
        # A later scan of a known type moves its prototype (the paper's class-token update).
        before = t.prototype.copy()
        f3 = before + 0.3
        lib.record_scan("scan-2", [Observation(2, 2, f3, type_id=t.id)])
        after = lib.get(t.id)
        assert after.n_obs == 3 and np.allclose(after.prototype, (2 * before + f3) / 3, atol=1e-5)
        assert after.updated_at >= t.updated_at


def test_rerecording_a_scan_replaces_it(tmp_path):
    with TypeLibrary(tmp_path / "lib.sqlite") as lib:
        ids, _ = _scan(lib, "s", new_groups=1)
        tid = ids[(0, 0)]
        lib.record_scan("s2", [Observation(0, 0, np.ones(6), type_id=tid)])
        lib.record_scan("s2", [Observation(0, 0, np.ones(6), type_id=tid)])
        assert lib.get(tid).n_obs == 3  # 2 from "s" + 1 from "s2", not 4


def test_name_merge_delete(tmp_path):
    with TypeLibrary(tmp_path / "lib.sqlite") as lib:
        ids, _ = _scan(lib, "s", new_groups=3)
        a, b, c = sorted(set(ids.values()))
        assert lib.name(a, "EDTA 13x75").name == "EDTA 13x75"
        m = lib.merge(a, b)
        assert m.n_obs == 4 and {t.id for t in lib.types()} == {a, c}
        lib.delete(c)
        assert [t.id for t in lib.types()] == [a]
        assert lib.conn.execute("SELECT COUNT(*) FROM observations WHERE type_id=?", (c,)).fetchone()[0] == 0
        with pytest.raises(UsageError):
            lib.merge(a, a)
        with pytest.raises(UsageError):
            lib.get(999)
        with pytest.raises(InputError):
            lib.record_scan("x", [Observation(0, 0, np.ones(6), type_id=999)])
        with pytest.raises(InputError):
            lib.record_scan("y", [Observation(0, 0, np.ones(6)), Observation(0, 1, np.ones(5))])
        assert [t.id for t in lib.types()] == [a]  # the failed scans changed nothing


def test_bad_files_are_clear_errors(tmp_path):
    (tmp_path / "junk.sqlite").write_bytes(b"this is not a database at all" * 10)
    with pytest.raises(InputError, match="not a cellsight type library"):
        TypeLibrary(tmp_path / "junk.sqlite")
    with pytest.raises(InputError, match="no such type library"):
        TypeLibrary(tmp_path / "missing.sqlite", create=False)
    (tmp_path / "dir.sqlite").mkdir()
    with pytest.raises(InputError):
        TypeLibrary(tmp_path / "dir.sqlite")


def _run(code: str, path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code).replace("LIB", repr(str(path)))],
                          capture_output=True, text=True, timeout=120)


def test_a_process_killed_mid_scan_loses_only_that_scan(tmp_path):
    path = tmp_path / "lib.sqlite"
    with TypeLibrary(path) as lib:
        ids, _ = _scan(lib, "before", new_groups=2)
    r = _run("""
        import os, numpy as np
        from cellsight.recognize import library as L
        lib = L.TypeLibrary(LIB)
        orig = L.TypeLibrary._refresh
        def crash(self, tid):
            orig(self, tid)
            os._exit(9)  # killed after the new type and its observations were written, before COMMIT
        L.TypeLibrary._refresh = crash
        lib.record_scan("killed", [L.Observation(3, 3, np.ones(6), group=0), L.Observation(3, 4, np.ones(6), group=0)])
    """, path)
    assert r.returncode == 9, r.stderr
    with TypeLibrary(path) as lib:
        assert lib.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert sorted(t.id for t in lib.types()) == sorted(set(ids.values()))  # no lost, no half-written type
        assert lib.conn.execute("SELECT COUNT(*) FROM observations WHERE scan_id='killed'").fetchone()[0] == 0
        assert sum(t.n_obs for t in lib.types()) == 4


def test_two_processes_share_a_library(tmp_path):
    path = tmp_path / "lib.sqlite"
    TypeLibrary(path).close()
    code = """
        import sys, numpy as np
        from cellsight.recognize.library import TypeLibrary, Observation
        lib = TypeLibrary(LIB)
        for i in range(15):
            lib.record_scan(f"{sys.argv[1]}-{i}", [Observation(0, 0, np.full(6, i, np.float32), group=0)])
    """
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(code).replace("LIB", repr(str(path))), w],
                              stderr=subprocess.PIPE, text=True) for w in ("a", "b")]
    for p in procs:
        assert p.wait(timeout=120) == 0, p.stderr.read()
    with TypeLibrary(path) as lib:
        assert len(lib.types()) == 30 and sum(t.n_obs for t in lib.types()) == 30
    assert sqlite3.connect(str(path)).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_cli(tmp_path, capsys):
    path = tmp_path / "lib.sqlite"
    with TypeLibrary(path) as lib:
        ids, _ = _scan(lib, "s", new_groups=2)
    a, b = sorted(set(ids.values()))
    assert main(["types", "list", "--library", str(path), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 2
    assert main(["types", "name", str(a), "EDTA 13x75", "--library", str(path)]) == 0
    assert main(["types", "show", str(a), "--library", str(path)]) == 0
    assert json.loads(capsys.readouterr().out.split("\n", 1)[1])["name"] == "EDTA 13x75"
    assert main(["types", "merge", str(a), str(b), "--library", str(path)]) == 0
    assert main(["types", "delete", str(a), "--library", str(path)]) == 0
    capsys.readouterr()
    assert main(["types", "show", str(a), "--library", str(path)]) == 2
    assert main(["types", "list", "--library", str(tmp_path / "none.sqlite")]) == 3
    err = capsys.readouterr().err
    assert err.count("error:") == 2 and "Traceback" not in err


def test_a_library_keeps_its_feature_version(tmp_path):
    with TypeLibrary(tmp_path / "lib.sqlite") as lib:
        lib.check_features("cap-v2")  # an empty library takes the version
        _scan(lib, "scan-1", new_groups=1)
        lib.check_features("cap-v2")
        with pytest.raises(InputError, match="cap-v2 cap features .* computes cap-v9"):
            lib.check_features("cap-v9")
    with TypeLibrary(tmp_path / "old.sqlite") as lib:  # a library from before the key: its types are cap-v1
        _scan(lib, "scan-1", new_groups=1)
        with pytest.raises(InputError, match="cap-v1"):
            lib.check_features("cap-v2")
        assert len(lib.types()) == 1  # refused, not changed


def _sha(path):
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_foreign_sqlite_file_is_refused_and_left_unchanged(tmp_path):
    foreign = tmp_path / "other.sqlite"
    with sqlite3.connect(foreign) as c:
        c.execute("CREATE TABLE invoices (id INTEGER PRIMARY KEY, total REAL)")
        c.execute("INSERT INTO invoices(total) VALUES (12.5)")
    before = _sha(foreign)
    for create in (True, False):
        with pytest.raises(InputError, match="another application's SQLite file, tables invoices"):
            TypeLibrary(foreign, create=create)
    assert _sha(foreign) == before
    other_app = tmp_path / "app.sqlite"
    with sqlite3.connect(other_app) as c:
        c.execute("PRAGMA application_id=1234")
        c.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
    with pytest.raises(InputError, match="another application"):
        TypeLibrary(other_app)


def test_a_newer_schema_is_refused_unchanged(tmp_path):
    path = tmp_path / "lib.sqlite"
    with TypeLibrary(path) as lib:
        _scan(lib, "s", new_groups=1)
    with sqlite3.connect(path) as c:
        c.execute("UPDATE meta SET value='7' WHERE key='schema_version'")
    before = _sha(path)
    with pytest.raises(InputError, match="schema 7 is newer than this cellsight"):
        TypeLibrary(path)
    assert _sha(path) == before


def test_libraries_carry_our_application_id_and_legacy_ones_open(tmp_path):
    path = tmp_path / "lib.sqlite"
    TypeLibrary(path).close()
    with sqlite3.connect(path) as c:
        assert c.execute("PRAGMA application_id").fetchone()[0] == 0x43534C54
        c.execute("PRAGMA application_id=0")  # as libraries made before the id existed
    with TypeLibrary(path) as lib:
        assert lib.types() == []


def test_damaged_library_gives_a_recovery_message(tmp_path):
    path = tmp_path / "lib.sqlite"
    with TypeLibrary(path) as lib:
        ids, _ = _scan(lib, "s", new_groups=1)
    with closing(sqlite3.connect(path)) as c:  # a blob cut to a length no float32 vector has
        c.execute("UPDATE types SET prototype=X'0102030405'")
        c.commit()
    with TypeLibrary(path) as lib, pytest.raises(InputError, match="prototype is damaged.*types restore"):
        lib.types()
    with closing(sqlite3.connect(path)) as c:  # the last close checkpoints the WAL into the file
        root = c.execute("SELECT rootpage FROM sqlite_master WHERE name='types'").fetchone()[0]
        page = c.execute("PRAGMA page_size").fetchone()[0]
    raw = bytearray(path.read_bytes())
    raw[(root - 1) * page:(root - 1) * page + 8] = b"\xff" * 8  # trash the types table's page header
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="damaged|not a cellsight type library"):
        TypeLibrary(path)


def test_backup_check_restore(tmp_path, capsys):
    path, bak = tmp_path / "lib.sqlite", tmp_path / "bak.sqlite"
    with TypeLibrary(path) as lib:
        _scan(lib, "s", new_groups=2)
    assert main(["types", "backup", str(bak), "--library", str(path)]) == 0
    assert main(["types", "check", "--library", str(bak)]) == 0
    assert "2 types, 4 observations" in capsys.readouterr().out
    with TypeLibrary(path) as lib:  # a later scan, then damage: restore brings back the backup's content
        _scan(lib, "s2", new_groups=1, seed=5)
    path.write_bytes(b"garbage" * 100)
    for f in (tmp_path / "lib.sqlite-wal", tmp_path / "lib.sqlite-shm"):
        f.unlink(missing_ok=True)
    assert main(["types", "check", "--library", str(path)]) == 3
    assert main(["types", "restore", str(bak), "--library", str(path)]) == 0
    with TypeLibrary(path) as lib:
        assert len(lib.types()) == 2
    with TypeLibrary(path) as lib:  # restore over a healthy library replaces its content too
        _scan(lib, "s3", new_groups=1, seed=9)
    assert main(["types", "restore", str(bak), "--library", str(path)]) == 0
    with TypeLibrary(path) as lib:
        assert len(lib.types()) == 2
    capsys.readouterr()
    assert main(["types", "backup", str(path), "--library", str(path)]) == 2
    assert main(["types", "restore", str(tmp_path / "none.sqlite"), "--library", str(path)]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error:") == 2
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temp file left


def test_concurrent_scans_match_inside_the_write_transaction(tmp_path):
    """Two writers at once: the second matches against the first one's committed types (it waits for the write
    lock before matching), so two scans of the same three types make three types, as one after the other."""
    import threading

    path = tmp_path / "lib.sqlite"
    TypeLibrary(path).close()
    rng = np.random.default_rng(4)
    centres = rng.normal(size=(3, 6)).astype(np.float32)
    matching = threading.Event()
    results = {}

    def scan(name, slow):
        def match(types):
            if slow:
                matching.set()
                threading.Event().wait(0.4)  # the other writer tries to start meanwhile
            known = {tuple(np.round(t.prototype, 1)): t.id for t in types}
            return [Observation(0, k, c, type_id=known.get(tuple(np.round(c, 1))), group=k)
                    for k, c in enumerate(centres)]

        with TypeLibrary(path) as lib:
            results[name] = lib.match_and_record(name, match)

    a = threading.Thread(target=scan, args=("a", True))
    a.start()
    assert matching.wait(10)
    scan("b", False)
    a.join(30)
    with TypeLibrary(path) as lib:
        assert len(lib.types()) == 3 and all(t.n_obs == 2 for t in lib.types())
    assert results["a"][0] == results["b"][0] and len(results["a"][1]) == 3 and results["b"][1] == set()
