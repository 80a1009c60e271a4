"""kill -9 of a real `cellsight serve` process with requests and a library-writing scan in flight: every answered
result survives the restart, the type library stays consistent, no staging folder is left."""

from __future__ import annotations

import pytest

pytest.importorskip("fastapi")


def test_kill9_loses_no_answered_result(tmp_path, rack_frame):
    from cellsight.bench.service import durability, upload_body

    body, ctype = upload_body(rack_frame)
    d = durability(tmp_path / "data", body, ctype, 0, scans=(b'{"seed": 3, "index": 4}', b'{"seed": 3, "index": 5}'),
                   posts=6, kill_after=2)
    assert d["answered_before_kill"] >= 3
    assert d["lost"] == 0 and d["stored_after_restart"] >= d["answered_before_kill"]
    assert d["library_integrity"] == "ok" and d["types_after_restart"] >= 1
    assert d["staging_left"] == 0
