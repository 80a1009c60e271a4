"""The product the cell picks, from ``product.yaml``: what a camshaft must measure in 3-D to be planned at all.

A candidate the segmenter proposes is planned only when its points fit this model (``verify.py``): a straight
cylinder of the body's radius, as long as the shaft at most, lying within the layer's tilt range. Every number is
metric and measured from depth, so the check does not depend on how the scene is lit or coloured.

product.yaml (millimetres and degrees; the shipped files are ``products/camshaft_{short,medium,long}.yaml``)::

    name: camshaft_medium
    kind: camshaft
    length_mm: [600, 700]        # one value, or the [min, max] a line runs
    diameter_mm: [42, 45]        # the body's section diameter (lobes, head and tail are excluded by the fit)
    lobes: 8                     # features, for documentation and the simulator; not used by the check
    head_diameter_mm: 64
    tolerances:
      radius_rel: 0.25           # fitted radius within [d_min / 2 * (1 - r), d_max / 2 * (1 + r)]
      length_mm: 40              # visible length at most length_max + this (sensor bleed at the ends)
      straightness_mm: 4.0       # band around the fitted cylinder that counts a point as on it
      min_inlier_share: 0.6      # share of the points in that band (lobes, head, tail and edge bleed are not)
      max_tilt_deg: 15           # the axis within this of the layer plane (stacked shafts lie flat)
      min_arc_share: 0.7         # visible chord across the shaft >= this share of the fitted radius... x 2
      min_points: 150            # 3-D points on the candidate
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml

from cellsight.core.errors import ConfigError, InputError
from cellsight.core.files import check_yaml_nesting

PRODUCTS_DIR = Path(__file__).resolve().parent / "products"
#: Bounds that no camshaft line exceeds: a product.yaml outside them is a typo (metres for millimetres, say).
MAX_LENGTH_MM, MAX_DIAMETER_MM = 3000.0, 300.0
#: A product.yaml is a dozen lines; anything past 1 MiB is not one.
MAX_PRODUCT_YAML_BYTES = 1 << 20


@dataclass(frozen=True)
class Tolerances:
    radius_rel: float = 0.25
    length_mm: float = 40.0
    straightness_mm: float = 4.0
    max_tilt_deg: float = 15.0
    min_arc_share: float = 0.7
    min_inlier_share: float = 0.6
    min_points: int = 150


@dataclass(frozen=True)
class ProductModel:
    """A camshaft product; lengths in millimetres as in product.yaml (``*_m`` properties give metres)."""

    name: str
    length_mm: tuple[float, float]
    diameter_mm: tuple[float, float]
    kind: str = "camshaft"
    lobes: int | None = None
    head_diameter_mm: float | None = None
    tolerances: Tolerances = field(default_factory=Tolerances)

    def __post_init__(self) -> None:
        for label, (lo, hi), top in (("length_mm", self.length_mm, MAX_LENGTH_MM),
                                     ("diameter_mm", self.diameter_mm, MAX_DIAMETER_MM)):
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi <= top):
                raise ConfigError(f"product {self.name}: {label} must be finite with 0 < min <= max <= {top:g} mm, "
                                  f"got [{lo:g}, {hi:g}]")
        if self.diameter_mm[1] >= self.length_mm[0]:
            raise ConfigError(f"product {self.name}: diameter {self.diameter_mm[1]:g} mm is not below the length "
                              f"{self.length_mm[0]:g} mm (a shaft is long and thin)")
        t = self.tolerances
        vals = (t.radius_rel, t.length_mm, t.straightness_mm, t.max_tilt_deg, t.min_arc_share, t.min_inlier_share,
                t.min_points)
        if not all(math.isfinite(v) and v >= 0 for v in vals) or t.radius_rel >= 1 or t.max_tilt_deg >= 90:
            raise ConfigError(f"product {self.name}: tolerances must be finite and >= 0 (radius_rel < 1, "
                              f"max_tilt_deg < 90)")

    @property
    def radius_range_m(self) -> tuple[float, float]:
        """Fitted radii accepted, metres."""
        r = self.tolerances.radius_rel
        return self.diameter_mm[0] / 2000 * (1 - r), self.diameter_mm[1] / 2000 * (1 + r)

    @property
    def nominal_radius_m(self) -> float:
        return (self.diameter_mm[0] + self.diameter_mm[1]) / 4000

    @property
    def nominal_length_m(self) -> float:
        return (self.length_mm[0] + self.length_mm[1]) / 2000

    @property
    def max_visible_length_m(self) -> float:
        return (self.length_mm[1] + self.tolerances.length_mm) / 1000

    @classmethod
    def from_dict(cls, d: Any, source: str = "product.yaml") -> ProductModel:
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: expected a mapping of product fields")
        try:
            tol = d.get("tolerances") or {}
            if not isinstance(tol, dict):
                raise ConfigError(f"{source}: tolerances must be a mapping")
            unknown = set(tol) - set(Tolerances.__dataclass_fields__)
            if unknown:
                raise ConfigError(f"{source}: unknown tolerance {sorted(map(str, unknown))[0]!r}")
            model = dict(
                name=str(d.get("name", Path(source).stem)),
                kind=str(d.get("kind", "camshaft")),
                length_mm=_range(d["length_mm"], "length_mm", source),
                diameter_mm=_range(d["diameter_mm"], "diameter_mm", source),
                lobes=None if d.get("lobes") is None else _int(d["lobes"], "lobes", source),
                head_diameter_mm=None if d.get("head_diameter_mm") is None else _num(d["head_diameter_mm"],
                                                                                      "head_diameter_mm", source),
                tolerances=Tolerances(**{k: (_int(v, k, source) if k == "min_points" else _num(v, k, source))
                                         for k, v in tol.items()}),
            )
        except KeyError as e:
            raise ConfigError(f"{source}: missing field {e.args[0]!r}") from None
        prefix = f"product {model['name']}: "
        try:
            return cls(**model)  # type: ignore[arg-type]
        except ConfigError as e:
            raise ConfigError(f"{source}: {str(e).removeprefix(prefix)}") from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> ProductModel:
        p = Path(path)
        try:
            if p.stat().st_size > MAX_PRODUCT_YAML_BYTES:
                raise ConfigError(f"{p}: {p.stat().st_size} bytes is too large for a product.yaml")
            text = p.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"{p}: cannot read product.yaml ({e.__class__.__name__})") from None
        check_yaml_nesting(text, str(p))
        try:
            d = yaml.safe_load(text)
        except (yaml.YAMLError, RecursionError) as e:
            raise ConfigError(f"{p}: not valid YAML ({e.__class__.__name__})") from None
        return cls.from_dict(d, str(p))

    @classmethod
    def shipped(cls, name: str) -> ProductModel:
        """``camshaft_short`` / ``camshaft_medium`` / ``camshaft_long`` (the simulator's three length classes) or
        ``camshaft_any``; read once per process (the planner asks for the default on every frame)."""
        return _shipped(name)


@lru_cache(maxsize=8)
def _shipped(name: str) -> ProductModel:
    p = PRODUCTS_DIR / f"{name}.yaml"
    if not p.is_file():
        names = ", ".join(sorted(q.stem for q in PRODUCTS_DIR.glob("*.yaml")))
        raise ConfigError(f"no shipped product {name!r}; choose one of {names} or give a product.yaml")
    return ProductModel.from_yaml(p)


def load_product(spec: str | Path | None) -> ProductModel:
    """A product.yaml path, a shipped product name, or None for ``camshaft_any`` (every simulated length)."""
    if spec is None:
        return ProductModel.shipped("camshaft_any")
    p = Path(spec)
    return ProductModel.from_yaml(p) if p.suffix in (".yaml", ".yml") or p.exists() else ProductModel.shipped(str(spec))


def _num(v: Any, name: str, source: str) -> float:
    try:
        f = float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan
    except OverflowError:  # an integer beyond float range (YAML integers are unbounded)
        f = math.inf
    if not math.isfinite(f):
        raise ConfigError(f"{source}: {name} must be a finite number, got {_shown(v)}")
    return f


def _shown(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _int(v: Any, name: str, source: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or abs(v) > 2**53:  # beyond 2**53: not a count, nor a float
        raise ConfigError(f"{source}: {name} must be an integer, got {_shown(v)}")
    return int(v)


def _range(v: Any, name: str, source: str) -> tuple[float, float]:
    if isinstance(v, list | tuple):
        if len(v) != 2:
            raise ConfigError(f"{source}: {name} must be one number or [min, max], got {len(v)} values")
        return _num(v[0], name, source), _num(v[1], name, source)
    x = _num(v, name, source)
    return x, x
