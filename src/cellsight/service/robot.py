"""The robot socket (``serve --robot-port``): newline-delimited JSON over TCP for controllers that cannot speak HTTP.

One request per line, one answer per line, on a connection kept open as long as the client likes::

    {"cmd": "ping"}                           -> {"ok": true, "version": "..."}
    {"cmd": "detect", "cell": "depalletize"}  -> {"ok": true, "id", "grasp_robot_m": [x, y, z], "angle_deg",
                                                  "remaining"}   (the next pick, robot frame, metres)
    {"cmd": "tuberack"}                       -> {"ok": true, "id", "rows", "cols", "occupancy",
                                                  "types": [[type id or null per slot] per row]}

Anything else, a line that is not JSON, or a failed request -> {"ok": false, "error": "<one line>"}; the connection
stays open. Each answered request is stored like an HTTP one (its ``id`` works on ``/v1/results/{id}``)."""

from __future__ import annotations

import json
import logging
import socketserver
import threading
from typing import Any

from cellsight import __version__
from cellsight.core.errors import CellsightError

MAX_LINE = 1 << 16
log = logging.getLogger("cellsight.service.robot")


def _detect(svc: Any, req: dict[str, Any]) -> dict[str, Any]:
    cell = req.get("cell", "depalletize")
    if cell != "depalletize":
        return {"ok": False, "error": f"detect supports cell depalletize, got {cell!r} (use cmd tuberack for racks)"}
    doc = svc.run("plan", capture=True)
    if not doc["pick_order"]:
        return {"ok": False, "id": doc["id"], "error": f"nothing to pick ({doc.get('status')})", "remaining": 0}
    inst = {d["id"]: d for d in doc["instances"]}[doc["pick_order"][0]]
    if inst.get("grasp_robot_m") is None:
        return {"ok": False, "id": doc["id"], "error": "no hand-eye transform: serve --handeye T.json (or cell.yaml "
                "depalletize.handeye)", "remaining": len(doc["pick_order"])}
    return {"ok": True, "id": doc["id"], "grasp_robot_m": inst["grasp_robot_m"], "angle_deg": inst["angle_deg"],
            "remaining": len(doc["pick_order"]) - 1}


def _tuberack(svc: Any, req: dict[str, Any]) -> dict[str, Any]:
    doc = svc.scan() if svc.config.camera == "sim" and svc.config.arm == "sim" else svc.run("occupancy", capture=True)
    if doc.get("status") != "ok":
        return {"ok": False, "id": doc["id"], "error": f"{doc.get('status')}: {doc.get('message', '')}"}
    types = [[None] * doc["cols"] for _ in range(doc["rows"])]
    for s in doc["slots"]:
        types[s["row"]][s["col"]] = s.get("type_id")
    return {"ok": True, "id": doc["id"], "rows": doc["rows"], "cols": doc["cols"], "occupancy": doc["occupancy"],
            "types": types}


COMMANDS = {"ping": lambda svc, req: {"ok": True, "version": __version__}, "detect": _detect, "tuberack": _tuberack}


def answer(svc: Any, line: bytes) -> dict[str, Any]:
    """The answer to one request line."""
    try:
        req = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        return {"ok": False, "error": "not a JSON line"}
    if not isinstance(req, dict) or req.get("cmd") not in COMMANDS:
        return {"ok": False, "error": f"cmd must be one of {', '.join(COMMANDS)}"}
    try:
        return COMMANDS[req["cmd"]](svc, req)
    except CellsightError as e:
        return {"ok": False, "error": " ".join(str(e).split())}
    except Exception as e:  # a bug: say so, keep serving
        log.exception("robot socket request failed")
        return {"ok": False, "error": f"internal error: {e.__class__.__name__}"}


class _Handler(socketserver.StreamRequestHandler):
    def handle(self) -> None:
        svc = self.server.service  # type: ignore[attr-defined]
        while True:
            try:
                line = self.rfile.readline(MAX_LINE + 1)
            except OSError:
                return
            if not line:
                return
            if len(line) > MAX_LINE and not line.endswith(b"\n"):
                reply = {"ok": False, "error": f"line longer than {MAX_LINE} bytes"}
                rest = line
                while rest and not rest.endswith(b"\n"):  # drop the rest of it, a bounded chunk at a time
                    rest = self.rfile.readline(MAX_LINE)
            elif not line.strip():
                continue
            else:
                reply = answer(svc, line)
            try:
                self.wfile.write((json.dumps(reply) + "\n").encode())
                self.wfile.flush()
            except OSError:
                return


class RobotServer(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, host: str, port: int, service: Any):
        super().__init__((host, port), _Handler)
        self.service = service
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self.server_address[1])

    def start(self) -> RobotServer:
        self._thread = threading.Thread(target=self.serve_forever, name="cellsight-robot-socket", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self.shutdown()
        self.server_close()
