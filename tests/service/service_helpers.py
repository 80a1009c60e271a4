"""Helpers of the service tests: a real uvicorn server on 127.0.0.1 (ephemeral port) in a thread over a VisionService,
and small HTTP clients (urllib, multipart uploads)."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("fastapi")
uvicorn = pytest.importorskip("uvicorn")


@dataclass
class Running:
    url: str
    service: Any
    server: Any
    thread: threading.Thread

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)


def start_server(config: Any) -> Running:
    from cellsight.service.app import create_app
    from cellsight.service.vision import VisionService

    svc = VisionService(config)
    server = uvicorn.Server(uvicorn.Config(create_app(config, svc), host="127.0.0.1", port=0, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.time() + 30
    while not (server.started and server.servers):
        if time.time() > deadline or not t.is_alive():
            raise RuntimeError("server did not start")
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    return Running(f"http://127.0.0.1:{port}", svc, server, t)


def request(url: str, method: str = "GET", body: bytes | None = None, headers: dict[str, str] | None = None,
            timeout: float = 120) -> tuple[int, bytes, dict[str, str]]:
    req = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def get_json(url: str, **kw: Any) -> tuple[int, Any]:
    code, body, _ = request(url, **kw)
    return code, json.loads(body)


def multipart(files: dict[str, tuple[str, bytes]]) -> tuple[bytes, str]:
    """A multipart/form-data body of ``files`` {field: (filename, bytes)} and its content type."""
    boundary = "cellsight-test-boundary-7d1f"
    out = b""
    for name, (fname, data) in files.items():
        out += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{fname}\"\r\n"
                f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return out, f"multipart/form-data; boundary={boundary}"


def frame_files(folder: Path) -> dict[str, tuple[str, bytes]]:
    """The upload of a frame folder: rgb, depth, camera."""
    files = {"camera": ("camera.json", (folder / "camera.json").read_bytes())}
    for field, name in (("rgb", "rgb.png"), ("depth", "depth.png")):
        if (folder / name).is_file():
            files[field] = (name, (folder / name).read_bytes())
    return files


def post_frame(url: str, folder: Path, **extra: tuple[str, bytes]) -> tuple[int, Any]:
    body, ctype = multipart({**frame_files(folder), **extra})
    return get_json(url, method="POST", body=body, headers={"Content-Type": ctype})
