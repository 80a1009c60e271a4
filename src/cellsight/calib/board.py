"""ChArUco calibration boards: geometry from a small YAML, image generation, detection and pose (cv2.aruco).

board.yaml::

    squares_x: 7            # squares along the board's x (image columns)
    squares_y: 5
    square_length_m: 0.04
    marker_length_m: 0.03
    dictionary: DICT_5X5_100

Board frame (OpenCV's): origin at the outer corner of the first square (top-left of the generated image), x along
the columns, y along the rows, z into the board.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import ConfigError, InputError, NoDataError, read_float, read_int
from cellsight.core.files import check_yaml_nesting, write_atomic
from cellsight.core.transforms import make_transform

#: Squares along a board side: printed ChArUco boards have 5-15; 100 bounds the generated image and the detector.
MAX_SQUARES = 100
#: Square size (m): a board is held by a robot or lies in its cell, between a stamp and a table.
SQUARE_RANGE_M = (1e-3, 1.0)


@dataclass(frozen=True)
class CharucoSpec:
    squares_x: int = 7
    squares_y: int = 5
    square_length_m: float = 0.04
    marker_length_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        for f in ("squares_x", "squares_y"):
            read_int(getattr(self, f), f, "board", 2, MAX_SQUARES)
        read_float(self.square_length_m, "square_length_m", "board", *SQUARE_RANGE_M, unit=" m")
        read_float(self.marker_length_m, "marker_length_m", "board", 0.0, unit=" m")
        if not 0 < self.marker_length_m < self.square_length_m:
            raise ConfigError("board: need 0 < marker_length_m < square_length_m")
        if not (isinstance(self.dictionary, str) and self.dictionary.startswith("DICT_")
                and isinstance(getattr(cv2.aruco, self.dictionary, None), int)):
            raise ConfigError(f"board: unknown ArUco dictionary {self.dictionary!r}")
        markers = self.squares_x * self.squares_y // 2
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        if markers > size:
            raise ConfigError(f"board: a {self.squares_x}x{self.squares_y} board needs {markers} markers but "
                              f"{self.dictionary} has {size}")

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> CharucoSpec:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: no such board file")
        if p.stat().st_size > 1 << 20:
            raise ConfigError(f"{p}: {p.stat().st_size} bytes is too large for a board.yaml")
        try:
            text = p.read_bytes().decode("utf-8-sig")
            check_yaml_nesting(text, str(p))
            d = yaml.safe_load(text) or {}
        except UnicodeDecodeError:
            raise ConfigError(f"{p}: not a text file (board.yaml must be UTF-8 YAML)") from None
        except (yaml.YAMLError, RecursionError) as e:
            raise ConfigError(f"{p}: invalid board ({e.__class__.__name__})") from None
        if not isinstance(d, dict):
            raise ConfigError(f"{p}: expected a mapping of board fields")
        missing = [k for k in ("squares_x", "squares_y", "square_length_m", "marker_length_m") if k not in d]
        if missing:
            raise ConfigError(f"{p}: missing field(s) {', '.join(missing)}")
        src = str(p)
        fields = (read_int(d["squares_x"], "squares_x", src, 2, MAX_SQUARES),
                  read_int(d["squares_y"], "squares_y", src, 2, MAX_SQUARES),
                  read_float(d["square_length_m"], "square_length_m", src, *SQUARE_RANGE_M, unit=" m"),
                  read_float(d["marker_length_m"], "marker_length_m", src, 0.0, unit=" m"))
        dictionary = d.get("dictionary", "DICT_5X5_100")
        try:
            return cls(*fields, dictionary)  # type: ignore[arg-type]
        except ConfigError as e:
            raise ConfigError(f"{p}: {str(e).removeprefix('board: ')}") from None

    def to_yaml(self, path: str | os.PathLike[str]) -> Path:
        p = Path(path)
        return write_atomic(p, yaml.safe_dump(asdict(self), sort_keys=False))

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.squares_x * self.square_length_m, self.squares_y * self.square_length_m)

    def board(self) -> Any:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length_m, self.marker_length_m, d)

    def image(self, px_per_square: int = 200) -> np.ndarray:
        """(H, W, 3) uint8 RGB print of the board, no margin."""
        g = self.board().generateImage((self.squares_x * px_per_square, self.squares_y * px_per_square), marginSize=0)
        return cv2.cvtColor(g, cv2.COLOR_GRAY2RGB)

    def T_body_board(self) -> np.ndarray:
        """Board frame in the frame of a body whose z = 0 plane carries the print centred (see sim image textures:
        columns along +x, rows along -y): origin at (-w/2, +h/2), x = +x, y = -y, z = -z."""
        w, h = self.size_m
        return make_transform(np.diag([1.0, -1.0, -1.0]), [-w / 2, h / 2, 0.0])


def detect_board_pose(rgb: np.ndarray, K: CameraIntrinsics, spec: CharucoSpec, min_corners: int = 6
                      ) -> tuple[np.ndarray, int, float]:
    """(T_camera_board, corners used, RMS reprojection error px) from one image; NoDataError if not found."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    board = spec.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if corners is None or len(corners) < min_corners:
        raise NoDataError(f"ChArUco board not found ({0 if corners is None else len(corners)} corners)")
    obj, img = board.matchImagePoints(corners, ids)
    dist = np.zeros(5) if K.distortion is None else np.asarray(K.distortion)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K.matrix, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise NoDataError("board pose could not be solved")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K.matrix, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()), len(corners), rms
