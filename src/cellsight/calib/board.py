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
from cellsight.core.errors import ConfigError, InputError, NoDataError
from cellsight.core.transforms import make_transform


@dataclass(frozen=True)
class CharucoSpec:
    squares_x: int = 7
    squares_y: int = 5
    square_length_m: float = 0.04
    marker_length_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise ConfigError("board: squares_x and squares_y must be >= 2")
        if not 0 < self.marker_length_m < self.square_length_m:
            raise ConfigError("board: need 0 < marker_length_m < square_length_m")
        if not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(f"board: unknown ArUco dictionary {self.dictionary!r}")

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> CharucoSpec:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: no such board file")
        try:
            d = yaml.safe_load(p.read_text()) or {}
            return cls(int(d["squares_x"]), int(d["squares_y"]), float(d["square_length_m"]),
                       float(d["marker_length_m"]), str(d.get("dictionary", "DICT_5X5_100")))
        except KeyError as e:
            raise ConfigError(f"{p}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError, yaml.YAMLError) as e:
            raise ConfigError(f"{p}: invalid board ({e.__class__.__name__})") from None

    def to_yaml(self, path: str | os.PathLike[str]) -> Path:
        p = Path(path)
        p.write_text(yaml.safe_dump(asdict(self), sort_keys=False))
        return p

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
