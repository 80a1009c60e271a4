"""Image textures (H, W, 3) uint8 sRGB for the randomised hard-drive look (``hdd_appearance``): table backgrounds,
drive labels with text blocks and barcodes, mirror platters with a room baked in, brushed and scratched lids, cast
bases, clamps and screw heads of several drive types. Each is drawn from the generator it is given and is laid on
a body with ``Material.image`` (centred on the body's origin, projected along its z axis).

The renderer has no reflections, so a platter's "reflection of the room" is baked into its albedo: a large bright /
dark gradient, a lamp or window highlight and the dark band of the arm mirrored in it.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

#: Background families of the randomised look and those only the shifted (held-out) look uses.
TRAIN_BACKGROUNDS = ("wood", "cloth", "mat", "metal", "laminate")
SHIFTED_BACKGROUNDS = ("terrazzo", "tiles")
BACKGROUNDS = TRAIN_BACKGROUNDS + SHIFTED_BACKGROUNDS
SCREW_DRIVES = ("torx", "phillips", "hex")
PAINTS = ((40, 80, 190), (200, 40, 40), (230, 200, 40), (60, 160, 80), (235, 235, 235))


def noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    """Smooth noise in about [0, 1] of ``shape`` (H, W): ``cells`` (rows, cols) random values, bicubic upsampled."""
    small = rng.random((max(2, cells[0]), max(2, cells[1]))).astype(np.float32)
    return np.clip(cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), 0, 1)


def _u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img, 0, 255).astype(np.uint8)


def _jitter(rng: np.random.Generator, rgb: tuple[int, int, int], amount: float) -> np.ndarray:
    return np.clip(np.asarray(rgb, np.float32) * (1 + rng.uniform(-amount, amount, 3)), 0, 255)


def _scratches(rng: np.random.Generator, img: np.ndarray, n: int, px_per_mm: float, bright: bool = True) -> None:
    h, w = img.shape[:2]
    for _ in range(n):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        a, length = rng.uniform(0, np.pi), rng.uniform(3, 40) * px_per_mm
        p2 = (int(x + length * math.cos(a)), int(y + length * math.sin(a)))
        c = float(rng.uniform(1.15, 1.5) if bright and rng.random() < 0.6 else rng.uniform(0.5, 0.8))
        col = tuple(float(v) for v in np.clip(img[int(y), int(x)] * c, 0, 255))
        cv2.line(img, (int(x), int(y)), p2, col, 1, cv2.LINE_AA)


def dirt(rng: np.random.Generator, img: np.ndarray, strength: float) -> np.ndarray:
    """Darkened smudges and specks (``strength`` 0-1: how dark the worst smudge gets)."""
    h, w = img.shape[:2]
    smudge = np.clip((noise(rng, (h, w), (6, 8)) - 0.55) * 3, 0, 1) * noise(rng, (h, w), (40, 50))
    specks = (rng.random((h, w)) > 0.997).astype(np.float32)
    shade = 1 - strength * np.clip(smudge + cv2.GaussianBlur(specks, (0, 0), 1.0) * 4, 0, 1)
    return img * shade[..., None]


def background(family: str, rng: np.random.Generator, n: int = 1024, size_mm: float = 600.0) -> np.ndarray:
    """A square table-top texture of ``family`` (BACKGROUNDS), ``n`` px over ``size_mm``."""
    ppm = n / size_mm
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    a = rng.uniform(0, np.pi)
    u, v = xx * math.cos(a) + yy * math.sin(a), -xx * math.sin(a) + yy * math.cos(a)
    if family == "wood":
        base = _jitter(rng, [(205, 165, 115), (170, 125, 80), (105, 68, 42), (218, 185, 145)][rng.integers(4)], 0.1)
        warp = noise(rng, (n, n), (4, 12)) * rng.uniform(20, 60) * ppm
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (v + warp) / (rng.uniform(3, 10) * ppm))
        grain = noise(rng, (n, n), (int(n / 3), 6))
        t = 0.78 + 0.14 * rings + 0.12 * grain
        if rng.random() < 0.5:  # plank seams
            t *= np.where(np.mod(v, rng.uniform(80, 150) * ppm) < 1.5, 0.45, 1.0)
        img = base * t[..., None]
    elif family == "cloth":
        base = _jitter(rng, [(30, 30, 34), (25, 30, 55), (45, 40, 38), (20, 45, 30), (70, 70, 74)][rng.integers(5)],
                       0.15)
        weave = 0.5 + 0.25 * (np.sin(2 * np.pi * u / (rng.uniform(1.2, 2.5) * ppm))
                              + np.sin(2 * np.pi * v / (rng.uniform(1.2, 2.5) * ppm)))
        folds = noise(rng, (n, n), (5, 7))
        img = base * (0.65 + 0.45 * folds + 0.1 * weave + 0.15 * noise(rng, (n, n), (n // 2, n // 2)))[..., None]
    elif family == "mat":
        base = _jitter(rng, [(40, 110, 80), (40, 70, 130), (70, 72, 76), (28, 28, 30), (150, 60, 50)][rng.integers(5)],
                       0.1)
        img = base * (0.92 + 0.12 * noise(rng, (n, n), (n // 4, n // 4)))[..., None]
        if rng.random() < 0.6:  # a cutting mat's grid: thin lines every 10 mm, thicker every 50 mm
            for step, width in ((10.0, 0.4), (50.0, 1.0)):
                on = (np.mod(u, step * ppm) < width * ppm) | (np.mod(v, step * ppm) < width * ppm)
                img = np.where(on[..., None], np.minimum(img * 1.6 + 40, 255), img)
    elif family == "metal":
        base = _jitter(rng, (165, 167, 170), 0.2)
        img = base * (0.8 + 0.25 * noise(rng, (n, n), (n // 2, 4)) + 0.1 * noise(rng, (n, n), (6, 6)))[..., None]
        _scratches(rng, img, int(rng.integers(10, 60)), ppm)
    elif family == "laminate":  # the classic look's family: a plain colour with sparse flecks
        base = np.asarray(rng.integers(60, 200, 3), np.float32)
        fleck = noise(rng, (n, n), (n // 2, n // 2)) > 0.8
        img = base * np.where(fleck, 1.15, 0.92 + 0.06 * noise(rng, (n, n), (n // 8, n // 8)))[..., None]
    elif family == "terrazzo":
        img = _terrazzo(rng, n, ppm)
    elif family == "tiles":
        img = _tiles(rng, n, ppm, u, v)
    else:
        raise ValueError(f"unknown background {family!r}; known: {', '.join(BACKGROUNDS)}")
    return _u8(dirt(rng, img, float(rng.uniform(0.0, 0.3))))


def _terrazzo(rng: np.random.Generator, n: int, ppm: float) -> np.ndarray:
    light = rng.random() < 0.6
    img = np.empty((n, n, 3), np.float32)
    img[:] = _jitter(rng, (215, 210, 200) if light else (70, 70, 75), 0.08)
    chips = ((150, 40, 35), (30, 30, 30), (240, 240, 235), (70, 120, 80), (190, 150, 90))
    for _ in range(int(rng.integers(800, 2000))):
        c = tuple(float(x) for x in _jitter(rng, chips[rng.integers(len(chips))], 0.15))
        ax = (int(rng.uniform(1, 6) * ppm), int(rng.uniform(1, 4) * ppm))
        cv2.ellipse(img, (int(rng.uniform(0, n)), int(rng.uniform(0, n))), ax, float(rng.uniform(0, 180)), 0, 360,
                    c, -1, cv2.LINE_AA)
    return img


def _tiles(rng: np.random.Generator, n: int, ppm: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    size, grout = rng.uniform(40, 100) * ppm, rng.uniform(2, 4) * ppm
    base = _jitter(rng, [(235, 232, 225), (190, 95, 60), (60, 100, 160), (110, 150, 120)][rng.integers(4)], 0.05)
    iu, iv = np.floor(u / size).astype(np.int64), np.floor(v / size).astype(np.int64)
    per_tile = 0.9 + 0.15 * ((iu * 73856093 ^ iv * 19349663) % 1000 / 1000.0)
    line = (np.mod(u, size) < grout) | (np.mod(v, size) < grout)
    img = base * per_tile[..., None].astype(np.float32)
    return np.where(line[..., None], np.float32(rng.uniform(90, 200)), img)


def label(rng: np.random.Generator, size_mm: tuple[float, float] = (70.0, 45.0), ppm: float = 8.0) -> np.ndarray:
    """A drive label: a background colour, a logo block, rows of text-like word blocks, 1-2 barcodes and often a
    2-D code, in an ink that contrasts with the background."""
    w, h = int(size_mm[0] * ppm), int(size_mm[1] * ppm)
    bgs = ((238, 238, 232), (200, 202, 206), (245, 215, 60), (40, 70, 150), (25, 25, 28), (230, 230, 236))
    bg = _jitter(rng, bgs[rng.integers(len(bgs))], 0.05)
    ink = (20.0, 20.0, 22.0) if bg.mean() > 120 else (235.0, 235.0, 235.0)
    img = np.empty((h, w, 3), np.float32)
    img[:] = bg
    x0 = int(rng.uniform(2, 6) * ppm)
    cv2.rectangle(img, (x0, x0), (x0 + int(rng.uniform(12, 28) * ppm), x0 + int(rng.uniform(4, 8) * ppm)), ink, -1)
    y = x0 + int(10 * ppm)
    while y < h - 3 * ppm:
        x, th = x0, int(rng.uniform(0.8, 2.0) * ppm)
        while x < w * rng.uniform(0.45, 0.95):
            ww = int(rng.uniform(2, 10) * ppm)
            cv2.rectangle(img, (x, y), (x + ww, y + th), ink, -1)
            x += ww + int(rng.uniform(0.8, 1.5) * ppm)
        y += th + int(rng.uniform(1.0, 2.5) * ppm)
    for _ in range(int(rng.integers(1, 3))):  # barcodes: bars and spaces of 1-4 modules
        bx, by = int(rng.uniform(0.3, 0.6) * w), int(rng.uniform(0.1, 0.7) * h)
        bh, mod = int(rng.uniform(5, 10) * ppm), max(1, int(rng.uniform(0.2, 0.45) * ppm))
        x = bx
        while x < min(w - 2, bx + rng.uniform(20, 35) * ppm):
            bw = mod * int(rng.integers(1, 5))
            if rng.random() < 0.5:
                img[by:by + bh, x:x + bw] = ink
            x += bw
    if rng.random() < 0.6:  # a 2-D code
        k, m = int(rng.integers(14, 22)), max(1, int(rng.uniform(0.4, 0.6) * ppm))
        cx, cy = int(w - (k * m) - 3 * ppm), int(h - (k * m) - 3 * ppm)
        cells = np.kron(rng.random((k, k)) < 0.5, np.ones((m, m), bool))
        img[cy:cy + k * m, cx:cx + k * m][cells] = ink
    return _u8(dirt(rng, img, float(rng.uniform(0, 0.25))))


def platter(rng: np.random.Generator, radius_mm: float, ppm: float = 6.0) -> np.ndarray:
    """A mirror platter's albedo with the room baked in: a large gradient, a lamp highlight, the arm's dark band."""
    n = int(2 * radius_mm * ppm)
    yy, xx = (np.mgrid[0:n, 0:n].astype(np.float32) - n / 2) / (n / 2)
    a = rng.uniform(0, 2 * np.pi)
    t = xx * math.cos(a) + yy * math.sin(a)
    lo, hi = rng.uniform(0.08, 0.35), rng.uniform(0.7, 1.0)
    edge = rng.uniform(2, 8)
    lum = lo + (hi - lo) / (1 + np.exp(-edge * (t - rng.uniform(-0.5, 0.5))))
    bx, by, br = rng.uniform(-0.7, 0.7), rng.uniform(-0.7, 0.7), rng.uniform(0.1, 0.4)
    lum += rng.uniform(0.2, 0.6) * np.exp(-((xx - bx) ** 2 + (yy - by) ** 2) / br**2)
    arm_a, arm_w = rng.uniform(0, 2 * np.pi), rng.uniform(0.08, 0.2)
    d = np.abs(-xx * math.sin(arm_a) + yy * math.cos(arm_a))
    along = xx * math.cos(arm_a) + yy * math.sin(arm_a)
    lum = np.where((d < arm_w) & (along > rng.uniform(-0.3, 0.3)), lum * rng.uniform(0.15, 0.5), lum)
    lum *= 0.85 + 0.3 * noise(rng, (n, n), (5, 5))
    tint = 1 + rng.uniform(-0.08, 0.08, 3)
    return _u8(np.clip(lum, 0, 1)[..., None] * 235 * tint)


def brushed(rng: np.random.Generator, rgb: tuple[int, int, int] | np.ndarray, size_mm: tuple[float, float],
            ppm: float, streaks: float, dirt_strength: float, scratches: int, holes: int = 0) -> np.ndarray:
    """Brushed (along x) metal of colour ``rgb`` with scratches, dirt and ``holes`` empty screw holes painted on."""
    w, h = int(size_mm[0] * ppm), int(size_mm[1] * ppm)
    t = 1 - streaks + streaks * (0.6 * noise(rng, (h, w), (int(h / 1.5), 3)) + 0.4 * noise(rng, (h, w), (h // 4, 12)))
    img = np.asarray(rgb, np.float32) * t[..., None] * (1 + 0.5 * streaks)
    _scratches(rng, img, scratches, ppm)
    for _ in range(holes):  # an empty threaded hole: dark bore with a bright chamfer
        c, r = (int(rng.uniform(0.05, 0.95) * w), int(rng.uniform(0.05, 0.95) * h)), rng.uniform(1.0, 1.8) * ppm
        cv2.circle(img, c, int(r * 1.35), tuple(float(v) for v in np.minimum(np.asarray(rgb) * 1.3, 255)), -1,
                   cv2.LINE_AA)
        cv2.circle(img, c, int(r), (14.0, 14.0, 16.0), -1, cv2.LINE_AA)
    return _u8(dirt(rng, img, dirt_strength))


def cast(rng: np.random.Generator, rgb: np.ndarray, size_mm: tuple[float, float], ppm: float,
         rings_at: tuple[float, float] | None, dirt_strength: float) -> np.ndarray:
    """Cast aluminium: mottled, with concentric machining marks around ``rings_at`` (mm from the centre)."""
    w, h = int(size_mm[0] * ppm), int(size_mm[1] * ppm)
    t = 0.85 + 0.2 * noise(rng, (h, w), (h // 3, w // 3)) + 0.1 * noise(rng, (h, w), (8, 10))
    if rings_at is not None:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r = np.hypot(xx - (w / 2 + rings_at[0] * ppm), yy - (h / 2 - rings_at[1] * ppm))
        t += rng.uniform(0.02, 0.08) * np.sin(2 * np.pi * r / (rng.uniform(0.4, 1.2) * ppm))
    img = rgb * t[..., None]
    _scratches(rng, img, int(rng.integers(0, 25)), ppm)
    return _u8(dirt(rng, img, dirt_strength))


def ring(rng: np.random.Generator, rgb: np.ndarray, radius_mm: float, ppm: float = 10.0,
         holes: int = 0, hole_r_mm: float = 10.0) -> np.ndarray:
    """A turned part seen from above (clamp, hub): concentric tool marks, optional small holes on a circle."""
    n = int(2 * radius_mm * ppm)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) - n / 2
    r = np.hypot(xx, yy)
    img = rgb * (0.9 + 0.08 * np.sin(2 * np.pi * r / (rng.uniform(0.3, 0.8) * ppm)))[..., None]
    ph = rng.uniform(0, 2 * np.pi)
    for k in range(holes):
        a = ph + 2 * np.pi * k / max(holes, 1)
        c = (int(n / 2 + hole_r_mm * ppm * math.cos(a)), int(n / 2 + hole_r_mm * ppm * math.sin(a)))
        cv2.circle(img, c, int(rng.uniform(0.6, 0.9) * ppm), (16.0, 16.0, 18.0), -1, cv2.LINE_AA)
    return _u8(img)


def screw_head(rng: np.random.Generator, rgb: np.ndarray, drive: str, paint: tuple[int, int, int] | None,
               n: int = 64) -> np.ndarray:
    """A screw head seen from above (the image spans the head's diameter): a domed shading, the drive recess
    (``SCREW_DRIVES``) and, with ``paint``, a blob of thread-lock paint."""
    yy, xx = (np.mgrid[0:n, 0:n].astype(np.float32) - (n - 1) / 2) / (n / 2)
    r = np.hypot(xx, yy)
    img = rgb * (0.75 + 0.45 * np.exp(-((r - rng.uniform(0.45, 0.7)) ** 2) / 0.03))[..., None]
    s = rng.uniform(0.55, 0.75) * n / 2
    c = (n / 2, n / 2)
    a0 = rng.uniform(0, np.pi)
    dark = (10.0, 10.0, 12.0)
    if drive == "torx":
        ang = a0 + np.arange(12) * np.pi / 6
        rad = np.where(np.arange(12) % 2 == 0, s, 0.62 * s)
        pts = np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)], 1).astype(np.int32)
        cv2.fillPoly(img, [pts], dark, cv2.LINE_AA)
    elif drive == "phillips":
        for a in (a0, a0 + np.pi / 2):
            d = np.array([math.cos(a), math.sin(a)]) * s
            cv2.line(img, (int(c[0] - d[0]), int(c[1] - d[1])), (int(c[0] + d[0]), int(c[1] + d[1])), dark,
                     max(2, int(s * 0.35)), cv2.LINE_AA)
    elif drive == "hex":
        ang = a0 + np.arange(6) * np.pi / 3
        pts = np.stack([c[0] + 0.8 * s * np.cos(ang), c[1] + 0.8 * s * np.sin(ang)], 1).astype(np.int32)
        cv2.fillPoly(img, [pts], dark, cv2.LINE_AA)
    else:
        raise ValueError(f"unknown screw drive {drive!r}; known: {', '.join(SCREW_DRIVES)}")
    if paint is not None:
        pc = (int(c[0] + rng.uniform(-0.4, 0.4) * n / 2), int(c[1] + rng.uniform(-0.4, 0.4) * n / 2))
        cv2.circle(img, pc, int(rng.uniform(0.25, 0.6) * n / 2), tuple(float(v) for v in paint), -1, cv2.LINE_AA)
    return _u8(img)
