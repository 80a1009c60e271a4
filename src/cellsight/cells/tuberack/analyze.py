"""``analyze_scan``: occupancy from the global view, caps from the local views (or the global view when a scan has
none), features, open-set recognition against the type library, and one library transaction per scan."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.cells.tuberack.cap_result import Cap, Caps
from cellsight.cells.tuberack.caps import CapConfig, extract_caps
from cellsight.cells.tuberack.features import (
    FEATURE_VERSION,
    cap_features,
    clipped_fraction,
    plate_colour,
    register_scan,
    view_gains,
)
from cellsight.cells.tuberack.occupancy import empty_result
from cellsight.cells.tuberack.pipeline import estimate_occupancy
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame, load_frame
from cellsight.core.geometry import project_points, transform_points
from cellsight.core.rack import RackModel
from cellsight.core.transforms import invert
from cellsight.recognize.library import Observation, TypeLibrary
from cellsight.recognize.openset import OpenSetConfig, assign
from cellsight.recognize.register import RegisterConfig


@dataclass(frozen=True)
class AnalyzeConfig:
    method: str = "auto"
    caps: CapConfig = field(default_factory=CapConfig)
    views_per_slot: int = 3  # local views each cap is measured in (the least occluded, least clipped one is kept)
    openset: OpenSetConfig = field(default_factory=OpenSetConfig)
    # The scan's colour cast against the library, removed before matching when enabled and significant
    # (``recognize.register.RegisterConfig``: off by default; result["colour_correction"] says what was applied).
    register: RegisterConfig = field(default_factory=RegisterConfig)


def load_scan(path: str | os.PathLike[str]) -> tuple[RGBDFrame, list[tuple[str, RGBDFrame]]]:
    """A scan folder (global/ + local/<name>/) or a single frame folder: (global frame, [(name, local frame)])."""
    p = Path(path)
    if (p / "global").is_dir():
        local = p / "local"
        views = [(d.name, load_frame(d)) for d in sorted(local.iterdir())] if local.is_dir() else []
        return load_frame(p / "global"), views
    return load_frame(p), []


def _ranked_views(slots: list[tuple[int, int]], views: list[tuple[str, RGBDFrame]], rack: RackModel,
                  T_world_rack: np.ndarray, k: int) -> dict[tuple[int, int], list[str]]:
    """For each slot, up to ``k`` local views that see its axis inside the image, closest to the centre first."""
    out: dict[tuple[int, int], list[str]] = {}
    for r, c in slots:
        p_w = transform_points(T_world_rack, rack.slot_centers()[r, c][None])
        scored = []
        for name, f in views:
            if f.T_world_camera is None:
                continue
            uv, z = project_points(transform_points(invert(f.T_world_camera), p_w), f.intrinsics)
            u, v = uv[0]
            K = f.intrinsics
            if z[0] > 0 and 0 <= u < K.width and 0 <= v < K.height:
                scored.append((float(np.hypot(u - K.cx, v - K.cy)), name))
        if scored:
            out[(r, c)] = [name for _, name in sorted(scored)[:k]]
    return out


def measure_caps(g: RGBDFrame, views: list[tuple[str, RGBDFrame]], rack: RackModel, T_world_rack: np.ndarray,
                 slots: list[tuple[int, int]], config: AnalyzeConfig = AnalyzeConfig(),
                 check: list[tuple[int, int]] = ()) -> dict[tuple[int, int], tuple[Cap, np.ndarray]]:
    """Cap and feature vector of each slot. A slot is measured in each of its ``config.views_per_slot`` best local
    views and the best extraction is kept (a taller neighbour can hide part of a cap in one view and not in the
    next): the least occluded one for the geometry, the least occluded and least clipped one for the colour. Slots
    no local view sees are measured in the global view. Colours are corrected per view by the rack plate
    (``features.view_gains``). For the colour, a view where the cap is clipped (a bright
    yellow under a strong lamp has lost its hue) counts for less: the score is the cap's points x (1 - 0.9 x clipped
    fraction). The geometry (diameter, height, relief; the returned Cap) comes from the view with the most cap
    points, which can be another: a least-clipped view that saw a yellow cap half hidden measured it 2.5 mm small.
    ``check``: empty slots the global view could not see into; a local view that finds a cap there adds it (see
    ``extract_caps``)."""
    ranked = _ranked_views(slots, views, rack, T_world_rack, config.views_per_slot) if views else {}
    ranked_check = _ranked_views(list(check), views, rack, T_world_rack, config.views_per_slot) if views else {}
    frames = dict(views)
    jobs: dict[str, tuple[list[tuple[int, int]], list[tuple[int, int]]]] = {}
    for i, rk in enumerate((ranked, ranked_check)):
        for slot, names in rk.items():
            for name in names:
                jobs.setdefault(name, ([], []))[i].append(slot)
    remaining = [s for s in slots if s not in ranked]
    if remaining:  # no local view for these slots: measure them in the global view
        g_posed = g if g.T_world_camera is not None else RGBDFrame(g.intrinsics, g.rgb, g.depth_m, np.eye(4))
        frames["<global>"] = g_posed
        jobs["<global>"] = (remaining, [])
    gains = view_gains({name: plate_colour(frames[name], rack, T_world_rack) for name in jobs})
    extracted: dict[str, Caps] = {}
    best: dict[tuple[int, int], tuple[float, str, int]] = {}  # slot -> (colour score, view, cap index in it)
    whole: dict[tuple[int, int], tuple[int, str, int]] = {}  # slot -> (cap points, view, cap index in it)
    for name, (sl, chk) in jobs.items():
        rgb = frames[name].rgb
        caps = extracted[name] = extract_caps(frames[name], rack, T_world_rack, sl, config.caps, check=chk,
                                              occupied=slots)
        for i, (key, n) in enumerate(zip(caps.slots, caps.n_points.tolist())):
            score = n * (1.0 - 0.9 * clipped_fraction(rgb, caps.masks[i])) if rgb is not None else n
            if key not in best or score > best[key][0]:
                best[key] = (score, name, i)
            if key not in whole or n > whole[key][0]:
                whole[key] = (n, name, i)
    out = {}
    for key, (_, name, i) in best.items():
        rgb = frames[name].rgb
        if rgb is None:
            raise InputError("type recognition needs rgb.png in the views")
        _, g_name, g_i = whole[key]
        geometry = extracted[g_name][[g_i]]
        out[key] = (extracted[g_name][g_i], cap_features(rgb, extracted[name][[i]], gains[name], geometry)[0])
    return out


def _record_types(library: TypeLibrary, keys: list[tuple[int, int]], F: np.ndarray, scan_id: str,
                  config: AnalyzeConfig
                  ) -> tuple[dict[tuple[int, int], int | None], set[int], dict[int, str | None], np.ndarray]:
    """Open-set assignment of the features ``F`` (one row per slot in ``keys``) against the library, inside the one
    transaction that records them (concurrent scans are serialised and see each other's types): (type id per
    slot, ids of the types this scan created, names of all types, the colour correction applied: log(R / G),
    log(B / G), log lightness added, zeros when none; ``features.scan_cast``)."""
    library.check_features(FEATURE_VERSION)
    cast = np.zeros(3)  # set by ``match``: the colour correction applied to this scan (zeros: none)
    ids: dict[tuple[int, int], int | None] = {k: None for k in keys}
    new_ids: set[int] = set()

    def match(types: list[Any]) -> list[Observation]:
        known = [t for t in types if t.prototype.size == F.shape[1]]
        P = np.array([t.prototype for t in known]).reshape(len(known), F.shape[1])
        # The scan's tubes are recorded in the library's colour frame, the cast they came with removed.
        spreads = np.array([t.spread for t in known])
        Fr, cast[:] = register_scan(F, P, spreads, config.register, config.openset)
        j, groups = assign(Fr, P, spreads, config.openset)
        return [Observation(k[0], k[1], Fr[i], type_id=known[j[i]].id if j[i] >= 0 else None, group=int(groups[i]))
                for i, k in enumerate(keys)]

    if keys:
        recorded, new_ids = library.match_and_record(scan_id, match)
        ids = dict(recorded)
    return ids, new_ids, {t.id: t.name for t in library.types()}, cast


def _untrusted(result: dict[str, Any], occ: Any, rack: RackModel) -> bool:
    """Is the occupancy unfit to build on? A non-ok status, or an ok one without a rack pose (the whole-frame
    model on an RGB-only frame): caps and types need the pose, so that result becomes ``no_rack`` here."""
    if occ.status != "ok":
        return True
    if occ.pose is None or occ.pose.T_camera_rack is None:
        result.update(empty_result(rack, "no_rack", f"the {occ.method} method gave no rack pose; cap measurements "
                                   "and tube types need one (a frame with depth)").to_json(), method=occ.method)
        return True
    return False


def analyze_scan(path: str | os.PathLike[str], rack: RackModel,
                 library: TypeLibrary | str | os.PathLike[str] | None = None,
                 scan_id: str | None = None, config: AnalyzeConfig = AnalyzeConfig()) -> dict[str, Any]:
    """Occupancy + cap measurements + tube types for a scan; updates ``library`` (one transaction) when given.

    ``library``: an open ``TypeLibrary`` or the path of one. Either is touched only after the scan has given a
    trustworthy result (``status`` ok with a rack pose) and every cap has been measured: a path is opened (and
    created when missing) only then, so a failed scan neither creates nor changes a library."""
    t0 = time.perf_counter()
    g, views = load_scan(path)
    occ = estimate_occupancy(g, rack, config.method)
    result = occ.to_json()
    if _untrusted(result, occ, rack):
        return result
    T_world_cam = g.T_world_camera if g.T_world_camera is not None else np.eye(4)
    T_world_rack = T_world_cam @ occ.pose.T_camera_rack
    slots = [(s.row, s.col) for s in occ.slots if s.occupied]
    check = [] if occ.unobserved is None or not views else [(int(r), int(c))
                                                           for r, c in zip(*np.nonzero(occ.unobserved))]
    t1 = time.perf_counter()
    caps = measure_caps(g, views, rack, T_world_rack, slots, config, check)
    t2 = time.perf_counter()
    for r, c in check:  # a local view found a tube the global view could not see
        if (r, c) in caps:
            s = result["slots"][r * rack.cols + c]
            s.update(occupied=True, confidence=0.9, found_in_local_view=True)
            result["occupancy"][r][c] = 1
    keys = sorted(caps)
    F = np.array([caps[k][1] for k in keys], np.float32).reshape(len(keys), -1)
    ids: dict[tuple[int, int], int | None] = {k: None for k in keys}
    new_ids: set[int] = set()
    names: dict[int, str | None] = {}
    cast = np.zeros(3)
    if library is not None:
        sid = scan_id or str(Path(path).resolve())
        if isinstance(library, TypeLibrary):
            ids, new_ids, names, cast = _record_types(library, keys, F, sid, config)
        else:
            with TypeLibrary(library) as lib:
                ids, new_ids, names, cast = _record_types(lib, keys, F, sid, config)
    for s in result["slots"]:
        k = (s["row"], s["col"])
        if k in caps:
            cap = caps[k][0]
            s["cap_diameter_mm"] = round(cap.diameter_mm, 2)
            s["cap_height_above_rack_mm"] = round(cap.height_above_rack_mm, 2)
            s["cap_center_world_m"] = np.round(cap.center_world_m, 5).tolist()
            s["type_id"] = ids.get(k)
            s["type_name"] = names.get(ids.get(k)) if ids.get(k) is not None else None
            s["new_type"] = ids.get(k) in new_ids
    result["timing_ms"]["caps"] = round(1000 * (t2 - t1), 2)
    result["timing_ms"]["total"] = round(1000 * (time.perf_counter() - t0), 2)
    result["local_views"] = len(views)
    result["caps_found"] = len(caps)
    if library is not None:  # the scan's colour cast against the library that was removed before matching
        result["colour_correction"] = {"applied": bool(cast.any()),
                                       "log_rg_bg_lightness": [round(float(x), 4) for x in cast]}
    return result
