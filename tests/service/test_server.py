"""The vision server over a real uvicorn on 127.0.0.1: every endpoint, bad uploads, concurrency, restarts, ids that
are never paths, the bearer token."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
from service_helpers import frame_files, get_json, multipart, post_frame, request, start_server

from cellsight.cli.main import main
from cellsight.service.vision import ServiceConfig

JSON = {"Content-Type": "application/json"}


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


def test_healthz_and_openapi(server):
    assert get_json(server.url + "/healthz") == (200, {"status": "ok", "version": "0.1.0"})
    code, spec = get_json(server.url + "/openapi.json")
    assert code == 200
    for path in ("/v1/tuberack/occupancy", "/v1/depalletize/plan", "/v1/disassembly/predicates",
                 "/v1/disassembly/parts", "/v1/disassembly/screws", "/v1/tuberack/scan", "/v1/results",
                 "/v1/results/{result_id}", "/v1/results/{result_id}/overlay.png",
                 "/v1/results/{result_id}/frame/{name}", "/v1/types", "/v1/types/{type_id}", "/v1/types/merge",
                 "/v1/types/{type_id}/thumbnail.png"):
        assert path in spec["paths"], path
    assert request(server.url + "/docs")[0] == 200


def test_occupancy_upload_is_the_cli_json(server, rack_frame, tmp_path):
    code, doc = post_frame(server.url + "/v1/tuberack/occupancy", rack_frame)
    assert code == 200 and doc["status"] == "ok"
    assert main(["-q", "tuberack", "occupancy", str(rack_frame), "--out", str(tmp_path / "occ.json")]) == 0
    cli = json.loads((tmp_path / "occ.json").read_text())
    assert doc["occupancy"] == cli["occupancy"] and doc["rack"] == cli["rack"]
    assert [s["occupied"] for s in doc["slots"]] == [s["occupied"] for s in cli["slots"]]
    gt = json.loads((rack_frame.parent / "gt.json").read_text())
    assert np.array_equal(np.array(doc["occupancy"]), np.array(gt["occupancy"]))
    # stored: the JSON, the overlay and the input frame, byte for byte
    rid = doc["id"]
    assert get_json(f"{server.url}/v1/results/{rid}") == (200, doc)
    code, body, headers = request(f"{server.url}/v1/results/{rid}/overlay.png")
    assert code == 200 and headers["content-type"] == "image/png" and body.startswith(b"\x89PNG")
    for name in ("rgb.png", "depth.png", "camera.json"):
        code, body, _ = request(f"{server.url}/v1/results/{rid}/frame/{name}")
        assert code == 200 and body == (rack_frame / name).read_bytes()
    code, listing = get_json(server.url + "/v1/results?cell=tuberack&limit=5")
    assert listing["results"][0]["id"] == rid and listing["results"][0]["kind"] == "occupancy"
    assert get_json(server.url + "/v1/results?cell=depalletize")[1] == {"results": []}


def test_capture_endpoints_every_cell(server):
    for path, kind, key in (("/v1/depalletize/plan", "plan", "pick_order"),
                            ("/v1/disassembly/predicates", "predicates", "gaps"),
                            ("/v1/disassembly/parts", "parts", "parts"),
                            ("/v1/disassembly/screws", "screws", "screws"),
                            ("/v1/tuberack/occupancy", "occupancy", "occupancy")):
        code, doc = get_json(server.url + path, method="POST", body=b'{"capture": true}', headers=JSON)
        assert code == 200, (path, doc)
        assert doc["kind"] == kind and key in doc and len(doc["id"]) == 32
    code, plan = get_json(server.url + "/v1/results?cell=depalletize")
    assert [r["kind"] for r in plan["results"]] == ["plan"]
    doc = server.service.store.get(plan["results"][0]["id"])
    assert doc["pick_order"] and all(i["grasp_robot_m"] is not None for i in doc["instances"])


def test_scan_fills_the_library_rename_merge_thumbnail(server):
    code, doc = get_json(server.url + "/v1/tuberack/scan", method="POST", body=b'{"seed": 5, "index": 1}',
                         headers=JSON)
    assert code == 200 and doc["status"] == "ok" and doc["kind"] == "scan"
    ids = sorted({s["type_id"] for s in doc["slots"] if s.get("type_id") is not None})
    code, types = get_json(server.url + "/v1/types")
    assert [t["id"] for t in types["types"]] == ids and all(t["thumbnail"] for t in types["types"])
    code, body, _ = request(f"{server.url}/v1/types/{ids[0]}/thumbnail.png")
    assert code == 200 and cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR).shape == (96, 96, 3)
    code, t = get_json(f"{server.url}/v1/types/{ids[0]}", method="PATCH", body=b'{"name": "EDTA 4 ml"}',
                       headers=JSON)
    assert code == 200 and t["name"] == "EDTA 4 ml"
    assert get_json(f"{server.url}/v1/types/999", method="PATCH", body=b'{"name": "x"}', headers=JSON)[0] == 404
    assert get_json(f"{server.url}/v1/types/{ids[0]}", method="PATCH", body=b'{"nom": "x"}', headers=JSON)[0] == 422
    if len(ids) > 1:
        n = sum(t["n_obs"] for t in types["types"][:2])
        body = json.dumps({"keep": ids[0], "drop": ids[1]}).encode()
        code, t = get_json(server.url + "/v1/types/merge", method="POST", body=body, headers=JSON)
        assert code == 200 and t["n_obs"] == n
        assert ids[1] not in [t["id"] for t in get_json(server.url + "/v1/types")[1]["types"]]
        assert request(f"{server.url}/v1/types/{ids[1]}/thumbnail.png")[0] == 404
    assert get_json(server.url + "/v1/types/merge", method="POST", body=b'{"keep": 1, "drop": 1}',
                    headers=JSON)[0] == 400


def _bad_uploads(frame: Path) -> list[tuple[str, dict, int]]:
    rgb, depth = (frame / "rgb.png").read_bytes(), (frame / "depth.png").read_bytes()
    cam = (frame / "camera.json").read_bytes()
    d16 = cv2.imread(str(frame / "depth.png"), cv2.IMREAD_UNCHANGED)
    return [
        ("corrupt", {"rgb": ("rgb.png", rgb[:200]), "depth": ("depth.png", depth), "camera": ("c.json", cam)}, 400),
        ("8-bit", {"depth": ("d.png", _png((d16 >> 8).astype(np.uint8))), "camera": ("c.json", cam)}, 400),
        ("size", {"rgb": ("rgb.png", _png(np.zeros((100, 120, 3), np.uint8))), "depth": ("d.png", depth),
                  "camera": ("c.json", cam)}, 400),
        ("no camera", {"rgb": ("rgb.png", rgb), "depth": ("depth.png", depth)}, 400),
        ("no depth", {"rgb": ("rgb.png", rgb), "camera": ("c.json", cam)}, 400),
        ("camera not json", {"depth": ("depth.png", depth), "camera": ("c.json", b"{fx: 1")}, 400),
        ("unknown field", {"depth": ("depth.png", depth), "camera": ("c.json", cam), "evil": ("x", b"1")}, 400),
        ("text as rgb", {"rgb": ("rgb.png", b"hello"), "depth": ("depth.png", depth), "camera": ("c.json", cam)},
         400),
    ]


def test_bad_uploads_are_4xx_with_one_line_and_the_server_lives(server, rack_frame):
    for name, files, want in _bad_uploads(rack_frame):
        body, ctype = multipart(files)
        code, doc = get_json(server.url + "/v1/tuberack/occupancy", method="POST", body=body,
                             headers={"Content-Type": ctype})
        assert code == want, (name, doc)
        assert set(doc) == {"error"} and "\n" not in doc["error"] and str(server.service.store.root) not in doc[
            "error"], (name, doc)
    for body, ctype in ((b"{not json", "application/json"), (b'{"capture": 1}', "application/json"),
                        (b"raw", "text/plain"), (b"--x\r\nbroken", "multipart/form-data; boundary=x")):
        code, doc = get_json(server.url + "/v1/depalletize/plan", method="POST", body=body,
                             headers={"Content-Type": ctype})
        assert code == 400 and "error" in doc, (body, doc)
    assert server.service.store.count() == 0  # nothing stored for a bad request
    assert not [p for p in server.service.store.results.iterdir()]  # and no staging folder left
    assert post_frame(server.url + "/v1/tuberack/occupancy", rack_frame)[0] == 200


def test_upload_limit_413(tmp_path, rack_frame):
    run = start_server(ServiceConfig(data=tmp_path / "d", max_upload_mb=0.05))
    try:
        code, doc = post_frame(run.url + "/v1/tuberack/occupancy", rack_frame)
        assert code == 413 and "max-upload-mb" in doc["error"]
    finally:
        run.stop()


def test_upload_limit_413_when_streamed_without_length(tmp_path, rack_frame):
    """A chunked upload (no Content-Length) over the limit is read to its end and answered 413, not cut off."""
    body, ctype = multipart(frame_files(rack_frame))
    run = start_server(ServiceConfig(data=tmp_path / "d", max_upload_mb=0.05))
    try:
        chunks = (body[i:i + 4096] for i in range(0, len(body), 4096))
        code, raw, _ = request(run.url + "/v1/tuberack/occupancy", method="POST", body=chunks,
                               headers={"Content-Type": ctype, "Transfer-Encoding": "chunked"})
        assert code == 413 and "max-upload-mb" in json.loads(raw)["error"]
        assert run.service.store.count() == 0
    finally:
        run.stop()


def test_ids_are_never_paths(server, rack_frame):
    code, doc = post_frame(server.url + "/v1/tuberack/occupancy", rack_frame)
    rid = doc["id"]
    (server.service.store.root / "secret.txt").write_text("x")
    for url in ("/v1/results/..%2F..%2Fsecret.txt", "/v1/results/..", f"/v1/results/{rid}/frame/..%2Fresult.json",
                f"/v1/results/{rid}/frame/result.json", f"/v1/results/{rid}/frame/%2Fetc%2Fpasswd",
                "/v1/results/" + "0" * 32, "/static/..%2F..%2Fstore.py", "/v1/types/..%2F1/thumbnail.png"):
        code, body, _ = request(server.url + url)
        assert code in (404, 422), (url, code)
        assert b"secret" not in body and b"import" not in body


def test_twenty_concurrent_requests_all_answered(server, rack_frame):
    with ThreadPoolExecutor(20) as ex:
        got = list(ex.map(lambda _: post_frame(server.url + "/v1/tuberack/occupancy", rack_frame), range(20)))
    assert [c for c, _ in got] == [200] * 20
    assert len({d["id"] for _, d in got}) == 20 and server.service.store.count() == 20
    assert len({json.dumps(d["occupancy"]) for _, d in got}) == 1


def test_restart_keeps_results(tmp_path, rack_frame):
    cfg = ServiceConfig(data=tmp_path / "d")
    run = start_server(cfg)
    code, doc = post_frame(run.url + "/v1/tuberack/occupancy", rack_frame)
    run.stop()
    run.service.close()
    # a crash mid-write leaves a staging folder; a lost index row leaves an unindexed folder
    (cfg.data / "results" / ".tmp-deadbeef").mkdir()
    import sqlite3

    con = sqlite3.connect(cfg.data / "index.sqlite")
    con.execute("DELETE FROM results")
    con.commit()
    con.close()
    run = start_server(cfg)
    try:
        assert get_json(f"{run.url}/v1/results/{doc['id']}") == (200, doc)
        assert [r["id"] for r in get_json(run.url + "/v1/results")[1]["results"]] == [doc["id"]]
        assert not (cfg.data / "results" / ".tmp-deadbeef").exists()
    finally:
        run.stop()


def test_token(tmp_path):
    run = start_server(ServiceConfig(data=tmp_path / "d", token="s3cret"))
    try:
        assert request(run.url + "/healthz")[0] == 200
        code, body, headers = request(run.url + "/v1/results")
        assert code == 401 and "token" in json.loads(body)["error"]
        assert request(run.url + "/v1/results", headers={"Authorization": "Bearer wrong"})[0] == 401
        assert request(run.url + "/v1/results", headers={"Authorization": "Bearer s3cret"})[0] == 200
    finally:
        run.stop()


def test_non_local_bind_needs_a_token(capsys, tmp_path):
    assert main(["serve", "--host", "0.0.0.0", "--data", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--token" in err
    assert not (tmp_path / "d").exists()


def test_robot_socket(tmp_path):
    import socket

    from cellsight.service.robot import RobotServer

    run = start_server(ServiceConfig(data=tmp_path / "d", seed=2))
    robot = RobotServer("127.0.0.1", 0, run.service).start()
    try:
        with socket.create_connection(("127.0.0.1", robot.port), timeout=120) as s:
            f = s.makefile("rwb")

            def ask(line: bytes) -> dict:
                f.write(line + b"\n")
                f.flush()
                return json.loads(f.readline())

            assert ask(b'{"cmd": "ping"}') == {"ok": True, "version": "0.1.0"}
            assert ask(b"not json") == {"ok": False, "error": "not a JSON line"}
            assert ask(b'{"cmd": "launch"}')["ok"] is False
            pick = ask(b'{"cmd": "detect", "cell": "depalletize"}')
            assert pick["ok"] is True and set(pick) >= {"id", "grasp_robot_m", "angle_deg", "remaining"}
            plan = run.service.store.get(pick["id"])
            first = {d["id"]: d for d in plan["instances"]}[plan["pick_order"][0]]
            assert pick["grasp_robot_m"] == first["grasp_robot_m"]
            assert pick["remaining"] == len(plan["pick_order"]) - 1
            rack = ask(b'{"cmd": "tuberack"}')
            assert rack["ok"] is True and len(rack["types"]) == rack["rows"] == len(rack["occupancy"])
    finally:
        robot.stop()
        run.stop()


def test_store_ids_checked():
    from cellsight.service.store import NotFound, check_id

    assert check_id("a" * 32) == "a" * 32
    for bad in ("../x", "A" * 32, "a" * 31, "", "a" * 32 + "/", None):
        with pytest.raises(NotFound):
            check_id(bad)  # type: ignore[arg-type]


def test_folder_camera_captures_its_frames_in_turn(tmp_path, rack_frame):
    run = start_server(ServiceConfig(data=tmp_path / "d", camera=f"folder:{rack_frame.parent}"))
    try:
        code, doc = get_json(run.url + "/v1/tuberack/occupancy", method="POST", body=b'{"capture": true}',
                             headers=JSON)
        assert code == 200 and doc["status"] == "ok"
        gt = json.loads((rack_frame.parent / "gt.json").read_text())
        assert np.array_equal(np.array(doc["occupancy"]), np.array(gt["occupancy"]))
        depth = request(f"{run.url}/v1/results/{doc['id']}/frame/depth.png")[1]
        assert depth == (rack_frame / "depth.png").read_bytes()
    finally:
        run.stop()
    assert main(["serve", "--camera", "folder:/nonexistent", "--data", str(tmp_path / "e")]) == 2
    assert not (tmp_path / "e").exists()
