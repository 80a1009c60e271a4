"""Screw detection: circle candidates -> crops -> an ensemble of two small CNNs -> screw / artefact.

The HDD paper: ``cv2.HoughCircles`` candidates, crops classified by InceptionV3 + Xception with a weighted sum of
their outputs. Its detector's AP stays at 80 % because a screw that Hough misses is never classified. Ours adds two
candidate sources that do not need circle edges: OpenCV's blob detector on the CLAHE image (dark and bright round
blobs) and the peaks of a centre-heatmap network (``screw_centers.py``). It merges all of them by non-maximum
suppression and classifies every candidate. The final score mixes the classifier with the heatmap's value at the
candidate. The CNNs are ours: small enough to train on a CPU (``cellsight train screws``), shipped as ONNX.

Radii: with depth (or a known camera distance) the expected head radius in pixels comes from the head diameter in
mm and the intrinsics; without it (a plain photo) ``ScrewConfig.radius_px`` bounds the search.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cellsight.cells.disassembly.results import Screws
from cellsight.cells.disassembly.screw_centers import decode, get_center_model, sample
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import backproject_pixels
from cellsight.segment.metrics import circle_iou

CROP = 32          # classifier input, pixels (48 was tried: 97.7 % vs 98.4 % on validation)
CROP_SCALE = 2.4   # crop side = CROP_SCALE x the candidate diameter (context around the head)
MODEL_DIR = Path(__file__).resolve().parents[2] / "models" / "screws"
CLASSIFY_BATCH = 1024  # crops per classifier run (activations of ~0.13 MB per crop)


@dataclass(frozen=True)
class ScrewConfig:
    """Detector settings (pixels unless named otherwise)."""

    head_diameter_mm: tuple[float, float] = (3.5, 6.5)   # Torx pan heads on drives (issue: 4-6 mm, clamp 3.5)
    radius_px: tuple[float, float] = (4.0, 16.0)         # search range when no scale is known
    clahe_clip: float = 2.0
    blur_sigma: float = 1.0
    hough_param1: float = 90.0     # Canny high threshold
    hough_param2: float = 13.0     # accumulator threshold (low: recall first, the classifier decides)
    blobs: bool = True             # second candidate source
    centers: bool = True           # third: the centre-heatmap network's peaks (when models/screws has it)
    center_threshold: float = 0.1  # heatmap peaks above this are candidates
    center_weight: float | None = None  # final score = (1 - w) classifier + w heatmap; None = trained (metrics.json)
    nms_iou: float = 0.3
    scales: tuple[float, ...] = (0.6, 1.0, 1.6)          # radius hypotheses per candidate (see candidates())
    score_threshold: float = 0.5
    weights: tuple[float, float] | None = None   # ensemble weighted sum; None = the trained weights (metrics.json)
    model_dir: Path = field(default=MODEL_DIR)


def preprocess(rgb: np.ndarray, config: ScrewConfig) -> np.ndarray:
    """Grey -> CLAHE -> Gaussian blur (uint8)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    g = cv2.createCLAHE(clipLimit=config.clahe_clip, tileGridSize=(8, 8)).apply(g)
    return cv2.GaussianBlur(g, (0, 0), config.blur_sigma)


def radius_range(K: CameraIntrinsics | None, z_m: float | None, config: ScrewConfig,
                 px_per_mm: float | None = None) -> tuple[float, float]:
    """Expected head radius range in pixels: from the head size in mm at distance ``z_m`` when known, else at the
    pixel scale ``px_per_mm`` (e.g. from the drive's outline, ``localize.py``), else ``config.radius_px``.
    InputError when the scale puts every head below 2 px or beyond half the image (an implausible depth or
    distance)."""
    lo, hi = config.head_diameter_mm
    if K is not None and z_m is not None and np.isfinite(z_m) and z_m > 0:
        f = (K.fx + K.fy) / 2
        s = f / (z_m * 1000)
        r = max(2.0, 0.8 * lo / 2000 * f / z_m), 1.25 * hi / 2000 * f / z_m
    elif px_per_mm is not None and np.isfinite(px_per_mm) and px_per_mm > 0:
        s = px_per_mm
        r = max(2.0, 0.8 * lo / 2 * s), 1.25 * hi / 2 * s
    else:
        return config.radius_px
    if r[1] < r[0] or (K is not None and r[0] > max(K.width, K.height) / 2):
        raise InputError(f"the scale ({s:.3g} px per mm) gives screw heads of {r[0]:.2g}-{r[1]:.2g} px radius: "
                         "check the depth scale or --distance-m")
    return r


def hough_candidates(gray: np.ndarray, r: tuple[float, float], config: ScrewConfig) -> np.ndarray:
    """(N, 4) u, v, radius, rank score from ``cv2.HoughCircles`` over two radius bands (scales)."""
    out = []
    lo, hi = r
    mid = np.sqrt(lo * hi)
    for a, b in ((lo, mid), (mid, hi)):
        c = cv2.HoughCircles(gray, cv2.HOUGH_GRADIENT, dp=1, minDist=max(2.0 * a, 4.0), param1=config.hough_param1,
                             param2=config.hough_param2, minRadius=int(np.floor(a)), maxRadius=int(np.ceil(b)))
        if c is not None:
            c = c[0]
            rank = 1.0 - np.arange(len(c)) / max(len(c), 1)  # OpenCV sorts by accumulator votes
            out.append(np.column_stack([c, rank]))
    return np.concatenate(out) if out else np.zeros((0, 4))


def blob_candidates(gray: np.ndarray, r: tuple[float, float]) -> np.ndarray:
    """(N, 4) u, v, radius, score 0.5 from OpenCV's SimpleBlobDetector (dark and bright round blobs)."""
    out = []
    for color in (0, 255):
        p = cv2.SimpleBlobDetector_Params()
        p.filterByColor, p.blobColor = True, color
        p.filterByArea, p.minArea, p.maxArea = True, np.pi * (0.6 * r[0]) ** 2, np.pi * (1.3 * r[1]) ** 2
        # Loose enough for heads seen at 45 deg (ellipses of aspect ~0.7 and their shading).
        p.filterByCircularity, p.minCircularity = True, 0.5
        p.filterByInertia, p.minInertiaRatio = True, 0.3
        p.filterByConvexity, p.minConvexity = True, 0.7
        p.minThreshold, p.maxThreshold, p.thresholdStep = 20, 235, 15
        kps = cv2.SimpleBlobDetector_create(p).detect(gray)
        out += [(k.pt[0], k.pt[1], k.size / 2, 0.5) for k in kps]
    return np.array(out, float).reshape(-1, 4)


def nms(c: np.ndarray, iou: float, centre_inside: bool = False) -> np.ndarray:
    """Greedy NMS on (N, >=4) circles by their score column (3); returns the kept rows. With ``centre_inside`` a
    circle whose centre lies inside a better one is suppressed too (two heads cannot overlap like that; it is the
    same head at another scale)."""
    if len(c) == 0:
        return c
    order = np.argsort(-c[:, 3], kind="stable")
    c = c[order]
    ious = circle_iou(c[:, :3], c[:, :3])
    if centre_inside:
        d = np.linalg.norm(c[:, None, :2] - c[None, :, :2], axis=2)
        ious = np.where(d < np.maximum(c[:, None, 2], c[None, :, 2]), 1.0, ious)
    keep = np.ones(len(c), bool)
    for i in range(len(c)):
        if keep[i]:
            keep[i + 1:] &= ious[i, i + 1:] <= iou
    return c[keep]


def candidates(gray: np.ndarray, r: tuple[float, float], config: ScrewConfig, sources: str = "all",
               expand: bool = False) -> np.ndarray:
    """Merged edge / blob candidates (N, 4): ``sources`` "hough" or "all" (Hough + blobs). With ``expand`` every
    candidate is also tried at ``config.scales`` times its radius (within the range): Hough often locks onto the
    drive recess inside a head, right centre but wrong size; the classifier then picks the scale."""
    c = hough_candidates(gray, r, config)
    if sources == "all" and config.blobs:
        c = np.concatenate([c, blob_candidates(gray, r)])
    c = nms(c, config.nms_iou)
    if expand and len(c):
        c = np.concatenate([np.column_stack([c[:, :2], c[:, 2] * s, c[:, 3]]) for s in config.scales])
        c = c[(c[:, 2] >= 0.8 * r[0]) & (c[:, 2] <= 1.2 * r[1])]
    return c


def crops(rgb: np.ndarray, cands: np.ndarray) -> np.ndarray:
    """(N, 3, CROP, CROP) float32 in [0, 1]: square windows of side CROP_SCALE x 2 r around each candidate,
    resampled (affine warp; pixels outside the image are reflected)."""
    out = np.zeros((len(cands), 3, CROP, CROP), np.float32)
    for i, (u, v, r, *_) in enumerate(cands):
        s = CROP / (CROP_SCALE * 2 * max(r, 1.0))
        M = np.array([[s, 0, CROP / 2 - s * u], [0, s, CROP / 2 - s * v]], np.float32)
        w = cv2.warpAffine(rgb, M, (CROP, CROP), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT)
        out[i] = w.transpose(2, 0, 1) / 255.0
    return out


def normalise_crops(x: np.ndarray) -> np.ndarray:
    """Per-crop contrast normalisation (zero mean, unit spread over all channels): a black screw on a dark board
    keeps its drive recess and rim highlight visible to the classifier. The ONNX models take this as input."""
    m = x.mean(axis=(1, 2, 3), keepdims=True)
    s = x.std(axis=(1, 2, 3), keepdims=True)
    return ((x - m) / (s + 0.02)).astype(np.float32)


class ScrewClassifier:
    """The shipped ensemble: two ONNX CNNs whose screw probabilities are combined by a weighted sum;
    ``center_weight`` is the heatmap's share of the final score (both chosen on validation by training)."""

    def __init__(self, model_dir: Path = MODEL_DIR, weights: tuple[float, float] | None = None):
        import json

        from cellsight.models.runtime import OnnxModel

        self.models = [OnnxModel(Path(model_dir) / f"screw_cnn_{k}.onnx") for k in ("a", "b")]
        metrics = Path(model_dir) / "metrics.json"
        m = json.loads(metrics.read_text()) if metrics.is_file() else {}
        if weights is None:  # the weights chosen on validation by `cellsight train screws`
            weights = m.get("ensemble_weights", (0.5, 0.5))
        w = np.asarray(weights, float)
        self.weights = w / w.sum()
        self.center_weight = float(m.get("center_weight", 0.5))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if len(x) == 0:
            return np.zeros(0, np.float32)
        if len(x) > CLASSIFY_BATCH:  # bounded memory on images with thousands of candidates (noise, textures)
            return np.concatenate([self(x[i:i + CLASSIFY_BATCH]) for i in range(0, len(x), CLASSIFY_BATCH)])
        x = normalise_crops(x)
        probs = [1 / (1 + np.exp(-m.run(x).reshape(-1))) for m in self.models]
        return (self.weights[0] * probs[0] + self.weights[1] * probs[1]).astype(np.float32)


def get_classifier(config: ScrewConfig) -> ScrewClassifier:
    """The ensemble of ``config.model_dir`` with ``config.weights``, loaded once per process."""
    from cellsight.models.runtime import cached_model

    key = (str(Path(config.model_dir).resolve()), config.weights)
    return cached_model("screw-classifier", key, lambda: ScrewClassifier(config.model_dir, config.weights))


def center_output(rgb: np.ndarray, r: tuple[float, float], config: ScrewConfig) -> tuple[np.ndarray, float] | None:
    """The heatmap network's raw output and input scale, or None when it is switched off or not installed."""
    if not config.centers:
        return None
    model = get_center_model(config.model_dir)
    return model(rgb, r) if model is not None else None


def all_candidates(rgb: np.ndarray, r: tuple[float, float], config: ScrewConfig, sources: str = "all",
                   expand: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Every source's candidates (N, 4) and the heatmap's value at each (N,), None without the network.

    With the network (``sources`` "all"): its peaks, at their predicted radius, plus the Hough and blob candidates
    that no peak explains (centre outside every peak's radius: the peak has the better centre and size)."""
    c = candidates(preprocess(rgb, config), r, config, sources, expand)
    heat = center_output(rgb, r, config) if sources == "all" else None
    if heat is None:
        return c, None
    peaks = decode(heat[0], heat[1], rgb.shape[:2], config.center_threshold)
    if len(peaks) and len(c):
        d = np.linalg.norm(c[:, None, :2] - peaks[None, :, :2], axis=2)
        c = c[~(d < peaks[None, :, 2]).any(1)]
    hm = np.concatenate([peaks[:, 3], sample(heat[0], heat[1], c[:, :2]) if len(c) else np.zeros(0)])
    return np.concatenate([peaks, c]), hm.astype(np.float32)


def detect_screws(rgb: np.ndarray, K: CameraIntrinsics | None = None, depth_m: np.ndarray | None = None,
                  z_m: float | None = None, config: ScrewConfig | None = None, sources: str = "all",
                  classify: bool = True, px_per_mm: float | None = None) -> Screws:
    """Screws in an RGB image. ``depth_m`` (registered) or ``z_m`` (camera distance) give the scale; with
    depth each screw also gets its 3-D centre and head diameter. ``sources`` "hough" | "all"; ``classify=False``
    returns the raw candidates scored by their source (the paper's Hough-only baseline). Without depth or a
    distance, ``px_per_mm`` (the drive outline's scale) sets the head-size range."""
    config = config or ScrewConfig()
    if depth_m is not None and z_m is None:
        ok = np.isfinite(depth_m) & (depth_m > 0)
        z_m = float(np.median(depth_m[ok])) if ok.any() else None
    r = radius_range(K, z_m, config, px_per_mm)
    c, hm = all_candidates(rgb, r, config, sources, expand=classify)
    if classify:
        clf = get_classifier(config)
        score = clf(crops(rgb, c))
        if hm is not None and len(c):
            w = clf.center_weight if config.center_weight is None else config.center_weight
            score = ((1 - w) * score + w * hm).astype(np.float32)
        keep = score >= config.score_threshold
        c = nms(np.column_stack([c[keep, :3], score[keep]]), config.nms_iou, centre_inside=True)
        score = c[:, 3].astype(np.float32)
    else:
        score = c[:, 3].astype(np.float32) if len(c) else np.zeros(0, np.float32)
    det = Screws.from_circles(c[:, :2], c[:, 2], score)
    if depth_m is not None and K is not None and len(det):
        det = lift_screws(det, depth_m, K)
    return det


def lift_screws(det: Screws, depth_m: np.ndarray, K: CameraIntrinsics) -> Screws:
    """``det`` with 3-D centres (the registered depth at each centre's nearest pixel, back-projected; NaN where
    there is none) and head diameters in mm at that depth."""
    iu = np.clip(np.round(det.centers_px[:, 0]).astype(int), 0, K.width - 1)
    iv = np.clip(np.round(det.centers_px[:, 1]).astype(int), 0, K.height - 1)
    z = depth_m[iv, iu].astype(float)
    return det.with_3d(backproject_pixels(det.centers_px, z, K), 2 * det.radii_px * z / ((K.fx + K.fy) / 2) * 1000)


def work_distance_m(frame: RGBDFrame) -> float | None:
    """Distance from the camera to the work surface (world z = 0, our convention) along its optical axis."""
    T = frame.T_world_camera
    if T is None:
        return None
    axis_z = T[2, 2]  # world-z component of the optical axis
    return float(-T[2, 3] / axis_z) if axis_z < -1e-6 else None

