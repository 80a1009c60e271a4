"""``VisionService``: the cell behind the HTTP API and the robot socket. It turns a request (uploaded files or a
capture from the configured camera) into a stored result, runs the simulated active scan, and serves the type
library. Transport-free: ``app.py`` and ``robot.py`` only parse and answer."""

from __future__ import annotations

import shutil
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.errors import InputError, UsageError
from cellsight.core.files import write_atomic
from cellsight.core.frame import save_frame
from cellsight.core.rack import RackModel
from cellsight.service import handlers
from cellsight.service.capture import open_camera
from cellsight.service.store import FRAME_FILES, OVERLAY, NotFound, ResultStore
from cellsight.service.uploads import frame_from_upload


@dataclass
class ServiceConfig:
    data: Path = Path("cellsight_data")
    camera: str = "sim"
    arm: str = "sim"
    cell: Path | None = None
    library: Path | None = None
    rack: Path | None = None
    product: str | None = None
    handeye: Path | None = None
    token: str | None = None
    max_upload_mb: float = 64.0
    seed: int = 0


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise InputError("could not encode the overlay")
    return buf.tobytes()


class VisionService:
    def __init__(self, config: ServiceConfig):
        from cellsight.hw.cell import CellConfig

        self.config = config
        if config.arm not in ("sim", "xarm"):
            raise UsageError(f"--arm must be sim or xarm, got {config.arm!r}")
        self.cell_config = CellConfig.from_yaml(config.cell)
        self.T_robot_camera = self._handeye()  # a bad --handeye or --camera fails before anything is written
        self.camera = open_camera(config.camera, self.cell_config, config.seed)
        self.store = ResultStore(config.data)
        self.library_path = Path(config.library) if config.library else Path(config.data) / "types.sqlite"
        self.thumbnails = Path(config.data) / "thumbnails"
        self.thumbnails.mkdir(exist_ok=True)
        # Overlays are encoded (PNG is slow on noisy images: ~100 ms at 848x480) and written after the answer, one at
        # a time; GET overlay.png waits for a pending one. A crash can lose an overlay, never a result.
        self._overlays = ThreadPoolExecutor(1, thread_name_prefix="cellsight-overlay")
        self._pending: dict[str, Future] = {}
        self._library_lock = threading.Lock()  # analyze/rename/merge: one writer of the type library at a time
        self._scan_count = 0

    def _handeye(self) -> np.ndarray | None:
        from cellsight.calib.points import load_handeye

        path = self.config.handeye or (self.cell_config.raw.get("depalletize") or {}).get("handeye")
        return load_handeye(path) if path else None

    def close(self) -> None:
        self._overlays.shutdown(wait=True)
        if hasattr(self.camera, "close"):
            self.camera.close()
        self.store.close()

    # --- frame requests -------------------------------------------------------------------------------------------
    def run(self, kind: str, files: dict[str, bytes] | None = None, capture: bool = False) -> dict[str, Any]:
        """``kind`` (occupancy | plan | predicates | parts | screws) on uploaded ``files`` or a captured frame."""
        if kind not in handlers.HANDLERS:
            raise UsageError(f"unknown request {kind!r}")
        cell, fn = handlers.HANDLERS[kind]
        with self.store.staging() as (rid, folder):
            T = self.T_robot_camera
            if capture:
                got = self.camera.capture(cell)
                frame = got.frame
                save_frame(frame, folder)
                T = got.T_robot_camera if got.T_robot_camera is not None else T
            else:
                frame = frame_from_upload(files or {}, folder, need_depth=kind in ("occupancy", "plan", "predicates"))
            if kind == "occupancy":
                out = fn(frame, folder, handlers.rack_for(folder, self.config.rack))
            elif kind == "plan":
                out = fn(frame, folder, T, self.config.product)
            else:
                out = fn(frame, folder)
            doc = self.store.commit(rid, folder, out.doc, cell, kind, out.summary)
        self._write_overlay(rid, out.overlay)
        return doc

    def _write_overlay(self, rid: str, img: np.ndarray | None) -> None:
        if img is None:
            return
        path = self.store.results / rid / OVERLAY

        def write() -> None:
            try:
                write_atomic(path, _png(img))
            finally:
                self._pending.pop(rid, None)

        self._pending[rid] = self._overlays.submit(write)

    def overlay(self, rid: str) -> Path:
        """The overlay PNG of result ``rid`` (waiting for it when it is still being written)."""
        pending = self._pending.get(rid)
        if pending is not None:
            pending.result(timeout=60)
        return self.store.file(rid, OVERLAY)

    # --- the active scan ------------------------------------------------------------------------------------------
    def scan(self, seed: int | None = None, index: int | None = None) -> dict[str, Any]:
        """The simulated active scan (global view, planned local views) analysed with the type library."""
        from cellsight.cells.tuberack.analyze import analyze_scan
        from cellsight.hw.sim_scan import simulated_scan

        if self.config.camera != "sim" or self.config.arm != "sim":
            raise UsageError("the active scan runs in the simulated cell only so far (serve --camera sim --arm sim)")
        with self._library_lock:
            i = self._scan_count if index is None else index
            self._scan_count = max(self._scan_count, i + 1)
        seed = self.config.seed if seed is None else seed
        rack = RackModel.from_yaml(self.config.rack) if self.config.rack else RackModel.standard()
        with self.store.staging() as (rid, folder):
            scan_dir = folder / "scan"
            simulated_scan(scan_dir, seed, i, rack=rack)
            (scan_dir / "gt.json").unlink(missing_ok=True)  # the stored scan holds only what a real cell knows
            with self._library_lock:
                # opened only for a trustworthy result
                doc = analyze_scan(scan_dir, rack, self.library_path, scan_id=rid)
            for name in FRAME_FILES:
                if (scan_dir / "global" / name).is_file():
                    shutil.copyfile(scan_dir / "global" / name, folder / name)
            doc["seed"], doc["index"] = seed, i
            img = None
            if doc.get("status") == "ok":
                self._thumbnails(doc, scan_dir)
                img = self._scan_overlay(doc, scan_dir)
            stored = self.store.commit(rid, folder, doc, "tuberack", "scan", handlers.scan_summary(doc))
        self._write_overlay(rid, img)
        return stored

    def _caps_px(self, doc: dict[str, Any], scan_dir: Path) -> tuple[Any, list[tuple[dict, np.ndarray]]]:
        """The global frame and, per slot with a measured cap, its centre projected into that frame."""
        from cellsight.core.frame import load_frame
        from cellsight.core.geometry import project_points, transform_points

        g = load_frame(scan_dir / "global")
        T_cw = np.linalg.inv(g.T_world_camera if g.T_world_camera is not None else np.eye(4))
        out = []
        for s in doc["slots"]:
            if s.get("cap_center_world_m") is None:
                continue
            uv, _ = project_points(transform_points(T_cw, np.asarray([s["cap_center_world_m"]])), g.intrinsics)
            if np.isfinite(uv).all():
                out.append((s, uv[0]))
        return g, out

    def _scan_overlay(self, doc: dict[str, Any], scan_dir: Path) -> np.ndarray:
        g, caps = self._caps_px(doc, scan_dir)
        img = g.rgb.copy() if g.rgb is not None else np.zeros((*g.shape, 3), np.uint8)
        for s, (u, v) in caps:
            r = max(6, int(0.35 * (s.get("cap_diameter_mm") or 12)))
            cv2.circle(img, (int(u), int(v)), r, (40, 230, 60), 2, cv2.LINE_AA)
            label = str(s.get("type_id")) if s.get("type_id") is not None else "?"
            cv2.putText(img, label, (int(u) - 5, int(v) + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2)
        return img

    def _thumbnails(self, doc: dict[str, Any], scan_dir: Path) -> None:
        """A cap crop from the global view for every type that has none yet."""
        g, caps = self._caps_px(doc, scan_dir)
        if g.rgb is None:
            return
        h, w = g.shape
        for s, (u, v) in caps:
            tid = s.get("type_id")
            if tid is None or (self.thumbnails / f"{int(tid)}.png").exists():
                continue
            half = 28
            x0, y0 = int(max(0, u - half)), int(max(0, v - half))
            crop = g.rgb[y0:min(h, int(v + half)), x0:min(w, int(u + half))]
            if crop.size:
                crop = cv2.resize(crop, (96, 96), interpolation=cv2.INTER_CUBIC)
                write_atomic(self.thumbnails / f"{int(tid)}.png", _png(crop))

    # --- the type library -----------------------------------------------------------------------------------------
    def _library(self) -> Any:
        from cellsight.recognize.library import TypeLibrary

        if not self.library_path.is_file():
            raise NotFound("the type library is empty (no scan has been analysed yet)")
        return TypeLibrary(self.library_path, create=False)

    def types(self) -> list[dict[str, Any]]:
        if not self.library_path.is_file():
            return []
        with self._library_lock, self._library() as lib:
            return [{**t.to_json(), "n_observations": t.n_obs, "thumbnail": self.thumbnail(t.id) is not None}
                    for t in lib.types()]

    def rename(self, type_id: int, name: str) -> dict[str, Any]:
        name = " ".join(str(name).split())
        if not name or len(name) > 200:
            raise InputError("name must be 1-200 characters")
        with self._library_lock, self._library() as lib:
            _known(lib, type_id)
            return lib.name(type_id, name).to_json()

    def merge(self, keep: int, drop: int) -> dict[str, Any]:
        if keep == drop:
            raise InputError("keep and drop are the same type")
        with self._library_lock, self._library() as lib:
            _known(lib, keep), _known(lib, drop)
            t = lib.merge(keep, drop).to_json()
        (self.thumbnails / f"{int(drop)}.png").unlink(missing_ok=True)
        return t

    def thumbnail(self, type_id: int) -> Path | None:
        p = self.thumbnails / f"{int(type_id)}.png"
        return p if p.is_file() else None


def _known(lib: Any, type_id: int) -> None:
    if type_id not in {t.id for t in lib.types()}:
        raise NotFound(f"no type {type_id} in the library")
